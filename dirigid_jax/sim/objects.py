"""The simulated objects: a soft rope and a cloth in real units, with their material figures.

Rope (:class:`RopeSpec`): a MuJoCo 1-D ``flexcomp`` with ``<elasticity>`` -- a discrete elastic
rod with bending and torsion -- and inextensible edges (an edge equality constraint). Defaults
describe a soft cotton-like rope of 1 cm diameter: Young's modulus 5e5 Pa (bending stiffness
EI = E pi r^4 / 4 = 2.5e-4 N m^2), linear density 0.061 kg/m (760 kg/m^3), friction 1.0 against
a table and 0.5 against smooth poles and boxes (MuJoCo uses the larger of the two coefficients in
a contact, so the rope's own is 0.3 and each surface sets its pair's friction). Its rest shape carries a
small seeded lateral deviation from the straight line (``deviation`` m, a few smooth modes), as
every real rope does, so that an axial push buckles it deterministically.

Cloth (:class:`ClothSpec`): a MuJoCo 2-D ``flexcomp`` with an elastic membrane
(``elastic2d="stretch"``, E = 2e6 Pa, 1 mm thick, Poisson 0): nearly inextensible in its plane,
free to bend and fold. The bending term (``elastic2d="both"``) is available; the option table in
``docs/ground_truth.md`` records why stretch-only is the default.

Both objects collide through vertex spheres of ``radius``: the model-facing obstacles are the
contact surfaces offset by that radius (:func:`dirigid_jax.sim.geoms.inflate`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dirigid_jax import _checks, geometry

__all__ = ["ClothSpec", "ObjectSpec", "RopeSpec"]


@dataclass(frozen=True)
class RopeSpec:
    """A rope of ``num_points`` nodes ``spacing`` apart, from ``start`` along ``direction``."""

    num_points: int = 29
    spacing: float = 0.02  # m
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    radius: float = 0.005  # m, 1 cm diameter
    young: float = 5e5  # Pa
    linear_density: float = 0.061  # kg/m
    friction: float = 0.3  # the rope's own; a contact takes the larger of the two surfaces'
    damping: float = 0.0  # rod (Rayleigh) damping of the elasticity, s
    drag: float = 1.0  # air drag per unit mass, 1/s
    deviation: float = 0.001  # m, amplitude of the seeded rest-shape deviation
    seed: int = 0
    edge_solref: float = 0.005  # s, time constant of the edge (inextensibility) constraint (2 dt)
    edge_solimp: float = 0.995  # impedance of the edge constraint (0.999 made taut ropes chatter)
    # Sagitta (m) of a gentle vertical arc in the rest shape (0: straight). A rope held at both
    # ends in the air needs slack: an inextensible rope pinned at its full length apart could
    # only hang by stretching.
    sag: float = 0.0
    physics_dt: float = 0.0025  # s (4 physics steps per control step)

    kind = "rope"

    @property
    def length(self) -> float:
        return self.spacing * (self.num_points - 1)

    @property
    def mass(self) -> float:
        return self.linear_density * self.length

    def straight_positions(self) -> np.ndarray:
        return geometry.rope_rest_positions(
            self.num_points, self.spacing, start=self.start, direction=self.direction
        )

    def _arc(self) -> np.ndarray:
        """The rope along a vertical circular arc of sagitta ``sag``, arc-length parametrised,
        its two ends where the straight rope's ends would be moved toward each other."""
        p = self.straight_positions()
        if self.sag <= 0:
            return p
        length = self.length
        radius = length**2 / (8.0 * self.sag) + self.sag / 2.0
        s = np.arange(self.num_points) * self.spacing - length / 2.0
        phi = s / radius
        d = np.asarray(self.direction, dtype=float)
        d = d / np.linalg.norm(d)
        mid = 0.5 * (p[0] + p[-1])
        along = radius * np.sin(phi)
        down = radius * (np.cos(phi) - np.cos(phi[0]))  # 0 at the ends, the sagitta midway
        return mid[None, :] + along[:, None] * d[None, :] - down[:, None] * np.array([0, 0, 1.0])

    def rest_positions(self) -> np.ndarray:
        """(P, 3) rest shape: the rope (straight, or the arc of ``sag``) plus the seeded lateral
        deviation."""
        p = self._arc()
        if self.deviation <= 0:
            return p
        d = np.asarray(self.direction, dtype=float)
        d = d / np.linalg.norm(d)
        lateral = np.cross([0.0, 0.0, 1.0], d)
        if np.linalg.norm(lateral) < 1e-9:  # a vertical rope: deviate along x
            lateral = np.array([1.0, 0.0, 0.0])
        lateral = lateral / np.linalg.norm(lateral)
        rng = np.random.default_rng(self.seed)
        s = np.linspace(0.0, 1.0, self.num_points)
        modes = np.zeros(self.num_points)
        for k in range(4):
            modes = modes + rng.normal() * np.sin((k + 1) * np.pi * s) / (k + 1)
        modes = self.deviation * modes / max(float(np.abs(modes).max()), 1e-12)
        return p + modes[:, None] * lateral[None, :]

    def rest_distances(self) -> np.ndarray:
        """Geodesic rest distances: arc length along the rope (its inextensible edges)."""
        s = np.arange(self.num_points) * self.spacing
        return np.abs(s[:, None] - s[None, :])

    def edges(self) -> np.ndarray:
        return geometry.rope_edges(self.num_points)


@dataclass(frozen=True)
class ClothSpec:
    """A cloth of ``count = (nx, ny)`` vertices over ``size = (sx, sy)`` m in the plane z = z0.

    Vertex ``(ix, iy)`` has index ``ix * ny + iy`` and rest position ``origin + (ix sx/(nx-1),
    iy sy/(ny-1), 0)``.
    """

    count: tuple[int, int] = (30, 50)
    size: tuple[float, float] = (0.3, 0.5)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.004  # m, collision radius of a vertex
    young: float = 2e6  # Pa (E t = 2000 N/m)
    thickness: float = 0.001  # m
    elastic2d: str = "stretch"  # "stretch" (membrane) or "both" (membrane + bending)
    mass: float = 0.1  # kg
    friction: float = 0.3  # the cloth's own (see RopeSpec.friction)
    damping: float = 0.0
    drag: float = 3.0  # air drag per unit mass, 1/s
    hang_from_y_min: bool = False  # start folded down from the y = y_min edge (else flat)
    # Simulation options (the option table in docs/ground_truth.md compares alternatives).
    edge_equality: bool = False  # inextensible edges as equality constraints (else elastic only)
    physics_dt: float = 0.01  # s
    # Newton: CG stops unconverged at its iteration cap in contact (every step on the table and
    # the cylinders, most steps against the pole); Newton converges in a few iterations.
    solver: str = "Newton"
    iterations: int = 60  # solver iterations (flex metric solve and constraints)
    # Contact: with MuJoCo's default impedance (0.9 0.95 0.001) and friction as soft as the
    # normal (impratio 1), the cloth draped over the two cylinders never comes to rest under
    # Newton (a stick-slip cycle at up to 18 mm/s); stiffer friction (impratio 3) and a
    # stiffer contact (dmin 0.95, dmax 0.99; MuJoCo averages it with the obstacle's default
    # in each contact) settle it in 6 s. docs/ground_truth.md, "Options compared".
    contact_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)  # dmin, dmax, width m
    impratio: float = 3.0  # MuJoCo's ratio of frictional to normal constraint impedance

    kind = "cloth"

    def __post_init__(self) -> None:
        # The solver settings go into MuJoCo's XML, which would clamp or reject bad values
        # without naming the field; check them here.
        if self.solver not in ("CG", "Newton"):
            raise ValueError(
                f"ClothSpec.solver: expected 'CG' or 'Newton' (PGS does not support flex "
                f"under the discrete integrator), got {self.solver!r}"
            )
        _checks.setting("ClothSpec.impratio", self.impratio, 0.0, strict=True)
        imp = tuple(self.contact_solimp)
        if len(imp) != 3:
            raise ValueError(
                f"ClothSpec.contact_solimp: expected (dmin, dmax, width), got {self.contact_solimp!r}"
            )
        dmin = _checks.setting("ClothSpec.contact_solimp[0] (dmin)", imp[0], 0.0, strict=True)
        dmax = _checks.setting("ClothSpec.contact_solimp[1] (dmax)", imp[1], dmin, below=1.0)
        width = _checks.setting("ClothSpec.contact_solimp[2] (width)", imp[2], 0.0, strict=True)
        object.__setattr__(self, "contact_solimp", (dmin, dmax, width))

    def rest_positions(self) -> np.ndarray:
        nx, ny = self.count
        return geometry.cloth_rest_positions(nx, ny, self.size[0], self.size[1], origin=self.origin)

    def rest_distances(self) -> np.ndarray:
        return geometry.euclidean_rest_distances(self.rest_positions())

    def edges(self) -> np.ndarray:
        return geometry.cloth_edges(*self.count)

    def initial_positions(self) -> np.ndarray:
        """Where the settling starts: the rest shape, or folded down isometrically from the
        y = y_min edge (a hanging start skips most of the free fall)."""
        rest = self.rest_positions()
        if not self.hang_from_y_min:
            return rest
        out = rest.copy()
        y0 = rest[:, 1].min()
        out[:, 1] = y0
        out[:, 2] = rest[:, 2] - (rest[:, 1] - y0)
        return out

    def with_resolution(self, scale: float) -> ClothSpec:
        nx, ny = self.count
        return dataclasses.replace(
            self, count=(max(2, round(nx * scale)), max(2, round(ny * scale)))
        )


ObjectSpec = RopeSpec | ClothSpec
