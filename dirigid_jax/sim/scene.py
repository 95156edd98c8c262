"""A MuJoCo scene of a rope or cloth held by grippers: build, settle, observe, step, health.

Constructs (chosen by measurement on MuJoCo 4.0.1; ``docs/ground_truth.md`` has the figures):

* **Rope**: a 1-D ``flexcomp`` with ``<elasticity>`` (a discrete elastic rod: bending and
  torsion), inextensible edges (edge equality, solref 5 ms, solimp 0.995),
  ``integrator="discrete"``, Newton, 2.5 ms physics steps. Each gripper **clamps** the rope's last two nodes: they are re-pointed into
  the gripper body (``<pin>`` removes their DOFs and the twist joint of the clamped edge), so the
  grasp transmits force *and* torque. Where it lies on a table throughout (rope-accuracy) it
  touches the table through one sphere per node (``SceneConfig.vertex_contact``): the capsules'
  contact geometry on a face, without the duplicate contact of every interior node.
* **Cloth**: a 2-D ``flexcomp`` with an elastic membrane, ``integrator="discrete"``, Newton
  with pyramidal friction cones (CG stops unconverged at its iteration cap in contact), stiffer
  contacts on obstacles (impratio 3, solimp 0.95 0.99: under MuJoCo's default the draped cloth
  never comes to rest; the table cloth keeps the default), 10 ms physics steps. Each gripper holds every vertex within the grasp radius rigidly: those vertices are
  **prescribed** -- their slide DOFs are set to the gripper's pose and twist before
  every physics step (they are 1000x heavier and gravity-compensated, so within a step they do
  not move either). MuJoCo rejects elastic flex vertices on mocap bodies; this keeps the flex's
  vertex bodies simple and the grasp exact.
* **Grippers** are free-joint bodies driven kinematically (pose and velocity written every
  physics step from the integrated commanded twist), or the hands of two iiwa-style arms that
  track the same reference poses by differential IK (:mod:`dirigid_jax.sim.arms`).
* **Settled starts**: :meth:`Scene.reset` returns a state at rest, reached once by simulating
  with the grippers still and cached on disk by a hash of the model (``DIRIGID_CACHE``).
* **One instant per observation**: after the last physics step of a control step the gripper
  states are set to their reference and kinematics, flex and collision are recomputed, so
  points, gripper poses and contacts all belong to the same time.
* **Health** in every observation: stretch ratio (Eq. 11), grasp error, gripper penetration into
  obstacles, MuJoCo warnings, tear events (stretch ratio above the scene's ``tear_ratio``), and
  impossible commands (a gripper inside an obstacle) flagged rather than silently run.

The scene is the boundary between MuJoCo and the JAX model: :meth:`Scene.object_state` converts
an observation to a :class:`dirigid_jax.ObjectState`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dirigid_jax import geometry
from dirigid_jax import obstacles as ob
from dirigid_jax.geometry import StretchingPairs, stretch_ratio_core
from dirigid_jax.models import DeformableObject, ObjectState
from dirigid_jax.sim.arms import ArmIK, add_iiwa, arm_names
from dirigid_jax.sim.geoms import add_obstacle_geom, inflate
from dirigid_jax.sim.objects import ClothSpec, ObjectSpec, RopeSpec

__all__ = [
    "CONTROL_DT",
    "GRIPPER_RADIUS",
    "MAX_ANGULAR_SPEED",
    "MAX_LINEAR_SPEED",
    "Health",
    "Observation",
    "Scene",
    "SceneConfig",
    "cache_dir",
]

CONTROL_DT = 0.01  # s
HELD_MASS_FACTOR = 1000.0  # prescribed cloth vertices are this much heavier
GRIPPER_RADIUS = 0.012  # m, the gripper's own size (for penetration checks)
# Free (kinematic) grippers are heavy: within a physics step the constraint solve would otherwise
# move a light gripper instead of the rope (measured: the clamped edge stretched 5.6 % hanging
# with 10 kg, 0.2 % with 1000 kg).
GRIPPER_MASS = 1000.0  # kg
GRIPPER_INERTIA = 10.0  # kg m^2
# Speeds a step accepts: 5x the controllers' bound (0.2 m/s), far above any sane command.
MAX_LINEAR_SPEED = 1.0  # m/s
MAX_ANGULAR_SPEED = 10.0  # rad/s
SETTLE_SPEED = 2e-3  # m/s: settled when every point is slower than this ...
SETTLE_HOLD = 0.2  # s: ... for this long
SETTLE_MAX = 20.0  # s
SETTLE_DRAG_FACTOR = 10.0  # the air drag is this much stronger while settling
# Collision bit of the obstacles in ``SceneConfig.vertex_contact`` and of the object's vertex
# spheres that touch them (everything else keeps MuJoCo's default bit 1).
VERTEX_CONTACT_BIT = 2
SIM_VERSION = "3"  # bump when the construction changes (invalidates cached settled states)


def cache_dir() -> Path:
    """Where settled states are cached: ``$DIRIGID_CACHE`` or ``~/.cache/dirigid_jax``."""
    env = os.environ.get("DIRIGID_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "dirigid_jax"


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines a scene (see :mod:`dirigid_jax.sim.scenes` for the six)."""

    name: str
    obj: ObjectSpec
    gripper_pos: tuple[tuple[float, float, float], ...]  # initial gripper centres (G, 3)
    obstacles: tuple[Any, ...]  # contact surfaces as primitives
    gamma_s: float
    s_s: float = 0.4
    grasp_radius: float = 0.03  # cloth: every vertex within this of a gripper centre is held
    tear_ratio: float | None = None  # stretch ratio flagged as a tear (default 1.2 gamma_s)
    arms: bool = False
    arm_bases: tuple[tuple[tuple[float, float, float], float], ...] = ()  # (pos, yaw) per arm
    arm_tool_yaw: tuple[float, ...] = ()  # gripper mounting angle per arm (default 0)
    pedestal_bottom: float = 0.0
    floor: float | None = None  # z of a ground plane, if any
    # Friction coefficient of each obstacle's surface (default 0.5, a smooth pole or box; tables
    # 1.0). MuJoCo uses the larger of the two coefficients in a contact, so the object's own
    # coefficient is kept low and each surface sets its pair's friction.
    frictions: tuple[float, ...] = ()
    # Indices of obstacles (boxes with an upward top face, or planes) that the object touches
    # through one sphere per vertex instead of its flex elements. On a face the two are the
    # same contact geometry -- the deepest point of a capsule or triangle of radius r on a flat
    # face is one of its vertex spheres -- but the elements report each vertex once per element
    # that shares it (2x for the rope, up to 6x for the cloth); for the rope on its table those
    # duplicate rows cost a third of a moving step and added a per-step vibration
    # (docs/ground_truth.md). Exact while every vertex lies over the face; a point past its edge
    # is reported as the health warning ``vertex_contact_off_face``.
    vertex_contact: tuple[int, ...] = ()


@dataclass
class Health:
    """How physical the last step was. Flags never stop a run; experiments record them."""

    stretch_ratio: float  # Eq. 11 over all pairs
    grasp_error: float  # m, largest distance of a held point from where its gripper holds it
    gripper_penetration: np.ndarray  # (G,) m, depth of the gripper centre in an obstacle (> 0: in)
    # New MuJoCo warnings this step, and the scene's own: ``vertex_contact_off_face`` (points past
    # the edge of a face touched through vertex spheres, SceneConfig.vertex_contact).
    warnings: dict[str, int] = field(default_factory=dict)
    tear: bool = False  # stretch ratio above the scene's tear ratio
    impossible: bool = False  # a gripper was driven into an obstacle
    clipped: bool = False  # the command was clipped (arm joint limits, or speed limits)
    ik_error: float = 0.0  # m, hand pose error of the arms' IK (0 for free grippers)

    def flags(self) -> list[str]:
        out = [f"warning:{k}" for k in self.warnings]
        for name in ("tear", "impossible", "clipped"):
            if getattr(self, name):
                out.append(name)
        return out


@dataclass
class Contacts:
    """The contacts of one instant: geom index pairs (-1: the object) and signed distances."""

    geoms: np.ndarray  # (C, 2) int
    dist: np.ndarray  # (C,) m (negative: penetrating)
    names: list[str] = field(repr=False, default_factory=list)

    def __len__(self) -> int:
        return len(self.dist)

    def pairs(self) -> list[tuple[str, str, float]]:
        """(geom, geom, distance) with names ("flex" for the object)."""

        def name(i: int) -> str:
            return self.names[i] if 0 <= i < len(self.names) else "flex"

        return [
            (name(int(a)), name(int(b)), float(c))
            for (a, b), c in zip(self.geoms, self.dist, strict=True)
        ]


@dataclass
class Observation:
    """One instant of the scene: the object, the grippers and their realised twists."""

    points: np.ndarray  # (P, 3)
    gripper_pos: np.ndarray  # (G, 3)
    gripper_rot: np.ndarray  # (G, 3, 3)
    twist: np.ndarray  # (G, 6) realised over the last step: [v world, omega gripper frame]
    time: float
    contacts: Contacts
    health: Health


_WARNING_NAMES = {int(v): k for k, v in mujoco.mjtWarning.__members__.items()}


def _look_down() -> np.ndarray:
    """Gripper orientation used by every scene: tool z axis pointing down."""
    return np.diag([1.0, -1.0, -1.0])


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, dtype=float).ravel())
    return q


def _mat(quat: np.ndarray) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, quat)
    return r.reshape(3, 3)


def _exp_rot(omega_body: np.ndarray, h: float, rot: np.ndarray) -> np.ndarray:
    """rot * exp(h [omega]_x): integrate a body-frame angular velocity exactly."""
    q = _quat(rot)
    mujoco.mju_quatIntegrate(q, np.asarray(omega_body, dtype=float), h)
    mujoco.mju_normalize4(q)
    return _mat(q)


def _log_rot(rot: np.ndarray) -> np.ndarray:
    """The axis-angle vector of a rotation matrix."""
    q = _quat(rot)
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


class Scene:
    """A built MuJoCo scene. Use :func:`dirigid_jax.sim.make_scene` to get one by name."""

    def __init__(self, config: SceneConfig) -> None:
        self.config = config
        self.name = config.name
        self.spec_object = config.obj
        self.gamma_s = config.gamma_s
        self.s_s = config.s_s
        self.tear_ratio = config.tear_ratio or 1.2 * config.gamma_s
        self.dt = CONTROL_DT
        self.arms = bool(config.arms)
        self.is_rope = isinstance(config.obj, RopeSpec)
        self.physics_dt = float(config.obj.physics_dt)
        self.substeps = round(CONTROL_DT / self.physics_dt)
        self.obstacles = tuple(ob.as_primitives(config.obstacles))
        self.model_obstacles = tuple(inflate(p, config.obj.radius) for p in self.obstacles)
        self._obstacles_np = _numpy_primitives(self.obstacles)
        self._vertex_contact = _check_vertex_contact(config.vertex_contact, self.obstacles)
        self.rest_positions = config.obj.rest_positions()
        self.rest_distances = config.obj.rest_distances()
        self.edges = config.obj.edges()
        self.num_points = len(self.rest_positions)
        gp = np.asarray(config.gripper_pos, dtype=float).reshape(-1, 3)
        self.num_grippers = len(gp)
        self._initial_gripper_pos = gp
        self._initial_gripper_rot = np.stack([_look_down()] * self.num_grippers)
        self.grasp = self._grasp_sets(gp)
        self._held = [np.flatnonzero(self.grasp[g]) for g in range(self.num_grippers)]
        # Offsets of the held points in their gripper's frame (fixed by the rigid grasp).
        init = self._initial_points()
        self._held_offsets = [
            (init[h] - gp[g]) @ self._initial_gripper_rot[g] for g, h in enumerate(self._held)
        ]
        # The same, flattened over the grippers (the grasp error of every step in one pass).
        self._held_all = np.concatenate(self._held)
        self._held_owner = np.concatenate([np.full(len(h), g) for g, h in enumerate(self._held)])
        self._held_offsets_all = np.concatenate(self._held_offsets)
        self._build()
        self._gamma_fn = jax.jit(stretch_ratio_core)
        self._rest_j = jnp.asarray(self.rest_distances)
        self._state0 = self._settled_state()
        self.reset()

    # -- construction ------------------------------------------------------------------------

    def _initial_points(self) -> np.ndarray:
        o = self.spec_object
        return o.initial_positions() if isinstance(o, ClothSpec) else o.rest_positions()

    def _grasp_sets(self, gp: np.ndarray) -> np.ndarray:
        num_p = self.num_points
        if self.is_rope:
            # Each gripper clamps the two nodes at its end of the rope.
            grasp = np.zeros((self.num_grippers, num_p), dtype=bool)
            ends = [(0, 1), (num_p - 1, num_p - 2)]
            for g in range(self.num_grippers):
                d0 = np.linalg.norm(self.rest_positions[0] - gp[g])
                d1 = np.linalg.norm(self.rest_positions[-1] - gp[g])
                grasp[g, list(ends[0] if d0 <= d1 else ends[1])] = True
            return grasp
        return geometry.grasp_from_radius(self._initial_points(), gp, self.config.grasp_radius)

    def _object_xml(self) -> str:
        o = self.spec_object
        ph = self.physics_dt
        if isinstance(o, RopeSpec):
            n = o.num_points
            pins = " ".join(map(str, np.flatnonzero(self.grasp.any(axis=0))))
            return f"""
<mujoco model="{self.name}">
  <compiler angle="radian"/>
  <option timestep="{ph}" integrator="discrete" solver="Newton" cone="pyramidal"/>
  <size memory="64M"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <flexcomp name="obj" type="grid" count="{n} 1 1" spacing="{o.spacing} {o.spacing} {o.spacing}"
              pos="0 0 0" radius="{o.radius}" dim="1" mass="{o.mass}" rgba="0.2 0.4 0.9 1">
      <elasticity young="{o.young}" poisson="0" damping="{o.damping}"/>
      <edge equality="true" solref="{o.edge_solref} 1" solimp="{o.edge_solimp} {o.edge_solimp} 0.001"/>
      <contact condim="3" solref="0.005 1" friction="{o.friction}" selfcollide="none"/>
      <pin id="{pins}"/>
    </flexcomp>
  </worldbody>
</mujoco>"""
        nx, ny = o.count
        sx, sy = o.size[0] / (nx - 1), o.size[1] / (ny - 1)
        edge = '<edge equality="true" solref="0.004 1"/>' if o.edge_equality else ""
        imp = " ".join(map(repr, o.contact_solimp))  # floats: ClothSpec checked them
        elastic = (
            f"""<elasticity young="{o.young}" poisson="0" thickness="{o.thickness}"
                  elastic2d="{o.elastic2d}" damping="{o.damping}"/>"""
            if o.elastic2d != "none"
            else ""
        )
        return f"""
<mujoco model="{self.name}">
  <compiler angle="radian"/>
  <option timestep="{ph}" integrator="discrete" solver="{o.solver}" cone="pyramidal"
          iterations="{o.iterations}" tolerance="1e-10"
          impratio="{o.impratio}"/>
  <size memory="512M"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <flexcomp name="obj" type="grid" count="{nx} {ny} 1" spacing="{sx} {sy} {sx}"
              pos="0 0 0" radius="{o.radius}" dim="2" mass="{o.mass}" rgba="0.2 0.4 0.9 1">
      {elastic}
      {edge}
      <contact condim="3" solref="0.005 1" solimp="{imp}" friction="{o.friction}"
               selfcollide="none"/>
    </flexcomp>
  </worldbody>
</mujoco>"""

    def _build(self) -> None:
        spec = mujoco.MjSpec.from_string(self._object_xml())
        flex = spec.flexes[0]
        vb = list(flex.vertbody)
        vert = np.array(flex.vert, dtype=float).reshape(-1, 3)
        rest = self.rest_positions
        # Vertex bodies sit at the rest shape (the elastic rest state is measured there at
        # compile time); the initial shape is set through their slide DOFs at reset.
        for i, b in enumerate(vb):
            if b != "world":
                spec.body(b).pos = rest[i]
        if self.config.floor is not None:
            floor = spec.worldbody.add_geom()
            floor.name = "floor"
            floor.type = mujoco.mjtGeom.mjGEOM_PLANE
            floor.size = [0.0, 0.0, 0.05]
            floor.pos = [0.0, 0.0, self.config.floor]
            floor.rgba = [0.85, 0.85, 0.85, 1.0]
        frictions = self.config.frictions or (0.5,) * len(self.obstacles)
        for k, (prim, mu) in enumerate(zip(self.obstacles, frictions, strict=True)):
            g = add_obstacle_geom(spec.worldbody, prim, f"obstacle{k}", friction=mu)
            if k in self._vertex_contact:
                g.contype = g.conaffinity = VERTEX_CONTACT_BIT
        self._gripper_bodies: list[str] = []
        self._ik: ArmIK | None = None
        if self.arms:
            self._add_arms(spec)
        else:
            for g in range(self.num_grippers):
                b = spec.worldbody.add_body()
                b.name = f"gripper{g}"
                b.pos = self._initial_gripper_pos[g]
                b.quat = _quat(self._initial_gripper_rot[g])
                b.gravcomp = 1.0
                # Kinematic: its state is written every physics step. Heavy, so that within a
                # step the constraint and contact solves do not move it either.
                b.explicitinertial = True
                b.mass = GRIPPER_MASS
                b.inertia = [GRIPPER_INERTIA] * 3
                j = b.add_joint()
                j.type = mujoco.mjtJoint.mjJNT_FREE
                j.name = f"gripper{g}_free"
                self._gripper_bodies.append(b.name)
        for name in self._gripper_bodies:
            marker = spec.body(name).add_geom()
            marker.type = mujoco.mjtGeom.mjGEOM_SPHERE
            marker.size = [GRIPPER_RADIUS, 0, 0]
            marker.rgba = [0.9, 0.1, 0.1, 1]
            marker.contype = 0
            marker.conaffinity = 0
            marker.mass = 0.0 if not self.arms else 0.05
        if self.is_rope:
            # Clamp: re-point the held (pinned) nodes into their gripper body.
            for g, held in enumerate(self._held):
                for k, vi in enumerate(held.tolist()):
                    vb[vi] = self._gripper_bodies[g]
                    vert[vi] = self._held_offsets[g][k]
            flex.vertbody = vb
            flex.vert = vert.ravel()
        if self._vertex_contact:
            _add_vertex_spheres(spec, flex, vb, vert)
        self.mjspec = spec
        with warnings.catch_warnings():
            # MuJoCo 4.0.1 warns that an elastic cloth "has no equality constraints or passive
            # forces" although its elasticity is a passive force (a known false warning).
            warnings.filterwarnings("ignore", message=".*is not rigid and has no equality")
            self.model = spec.compile()
        m = self.model
        ev = m.flex_edge.reshape(-1, 2)
        lengths = np.linalg.norm(rest[ev[:, 0]] - rest[ev[:, 1]], axis=1)
        if isinstance(self.spec_object, RopeSpec):
            lengths = np.full(len(ev), self.spec_object.spacing)
        m.flexedge_length0[:] = lengths
        self.data = mujoco.MjData(m)
        self._vertex_bodies = np.asarray(m.flex_vertbodyid)
        free = [
            i
            for i, b in enumerate(self._vertex_bodies)
            if m.body_dofnum[b] == 3 and m.body_mocapid[b] < 0 and not self._is_gripper_body(b)
        ]
        self._free_vertices = np.asarray(free, dtype=int)
        self._vertex_dof = np.full(self.num_points, -1)
        self._vertex_qpos = np.full(self.num_points, -1)
        for i in free:
            b = self._vertex_bodies[i]
            self._vertex_dof[i] = m.body_dofadr[b]
            self._vertex_qpos[i] = m.jnt_qposadr[m.body_jntadr[b]]
        self._drag_dofs = np.concatenate(
            [self._vertex_dof[i] + np.arange(3) for i in free if not self._held_mask()[i]]
            or [np.zeros(0, dtype=int)]
        )
        self._drag = self.spec_object.drag * self.spec_object.mass / self.num_points
        if not self.is_rope:
            for vi in np.flatnonzero(self._held_mask()).tolist():
                b = int(self._vertex_bodies[vi])
                m.body_mass[b] *= HELD_MASS_FACTOR
                m.body_inertia[b] *= HELD_MASS_FACTOR
                m.body_gravcomp[b] = 1.0
            mujoco.mj_setConst(m, self.data)
        self._gripper_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in self._gripper_bodies]
        )
        if not self.arms:
            jids = [
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"gripper{g}_free")
                for g in range(self.num_grippers)
            ]
            self._grip_qadr = np.array([m.jnt_qposadr[j] for j in jids])
            self._grip_dadr = np.array([m.jnt_dofadr[j] for j in jids])
        self._geom_names = [
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or f"geom{i}" for i in range(m.ngeom)
        ]
        # The vertex spheres are the object: contacts report them as -1, like the flex.
        self._object_geom = np.zeros(m.ngeom + 1, dtype=bool)
        for i, n in enumerate(self._geom_names):
            self._object_geom[i] = n.startswith("vertex_sphere")
        self._vc_np = tuple(self._obstacles_np[k] for k in self._vertex_contact)
        # An element reaches an edge from a vertex up to its rest length plus the radius away.
        self._vc_reach = float(lengths.max()) + float(self.spec_object.radius)
        self._model_hash = _model_hash(m, self, SIM_VERSION)

    def _held_mask(self) -> np.ndarray:
        return np.asarray(self.grasp.any(axis=0))

    def _is_gripper_body(self, b: int) -> bool:
        name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, int(b)) or ""
        return name in self._gripper_bodies

    def _add_arms(self, spec: mujoco.MjSpec) -> None:
        cfg = self.config
        if len(cfg.arm_bases) != self.num_grippers:
            raise ValueError(
                f"arm_bases: expected one (position, yaw) per gripper ({self.num_grippers}), "
                f"got {len(cfg.arm_bases)}"
            )
        tool_yaw = cfg.arm_tool_yaw or (0.0,) * len(cfg.arm_bases)
        bases = [
            (pos, yaw, cfg.pedestal_bottom, ty)
            for (pos, yaw), ty in zip(cfg.arm_bases, tool_yaw, strict=True)
        ]
        # 1) Where the arms must start: IK from a generic elbow-up posture.
        generic = [np.array([0.0, 0.5, 0.0, -1.5, 0.0, 1.0, 0.0]) for _ in bases]
        targets = list(zip(self._initial_gripper_pos, self._initial_gripper_rot, strict=True))
        home = ArmIK(bases, self.obstacles).reach(targets, generic)
        # 2) Bake that posture into the links: joint value 0 is the start, so the model's
        # reference configuration (where MuJoCo measures the rope's rest state) holds the hands
        # at the initial gripper poses.
        self._ik = ArmIK(bases, self.obstacles, home=home)
        self._home_q = [np.zeros(7) for _ in bases]
        for g, (pos, yaw, bottom, ty) in enumerate(bases):
            prefix = f"arm{g}_"
            add_iiwa(spec, prefix, pos, yaw, bottom, home=home[g], tool_yaw=ty)
            self._gripper_bodies.append(arm_names(prefix)[1])

    # -- settled starts ----------------------------------------------------------------------

    def _cache_path(self) -> Path:
        return cache_dir() / "settled" / f"{self.name}-{self._model_hash}.npz"

    def _settled_state(self) -> dict[str, Any]:
        path = self._cache_path()
        if path.exists():
            try:
                with np.load(path) as z:
                    return {"physics": z["physics"], "q_cmd": list(z["q_cmd"]), "time": 0.0}
            except (OSError, KeyError, ValueError):
                pass  # a damaged cache entry: settle again
        self._reset_raw()
        hold = 0.0
        t = 0.0
        prev = self._points()
        drag = self._drag
        # Settle under strong air drag (quick to rest), then under the scene's own drag until
        # every point has stayed slower than SETTLE_SPEED for SETTLE_HOLD.
        self._drag = drag * SETTLE_DRAG_FACTOR
        while t < SETTLE_MAX:
            if t >= SETTLE_MAX / 2:
                self._drag = drag
            self._advance(np.zeros((self.num_grippers, 6)))
            t += self.dt
            pts = self._points()
            speed = float(np.abs(pts - prev).max()) / self.dt
            prev = pts
            hold = hold + self.dt if speed < SETTLE_SPEED else 0.0
            if hold >= SETTLE_HOLD:
                if self._drag == drag:
                    break
                self._drag, hold = drag, 0.0  # now check at rest with the scene's own drag
        self._drag = drag
        self.settle_time = t
        state = self._raw_state()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")  # unique per process
            np.savez(tmp, physics=state["physics"], q_cmd=np.asarray(state["q_cmd"]))
            tmp.replace(path)
        except OSError:
            pass  # an unwritable cache only costs the settling next time
        return state

    def _reset_raw(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        init = self._initial_points()
        for i in self._free_vertices:
            d.qpos[self._vertex_qpos[i] : self._vertex_qpos[i] + 3] = (
                init[i] - self.rest_positions[i]
            )
        self._ref_pos = self._initial_gripper_pos.copy()
        self._ref_rot = self._initial_gripper_rot.copy()
        if self.arms:
            self._q_cmd = [q.copy() for q in self._home_q]
            self._ik.set_q(self._q_cmd)  # type: ignore[union-attr]
            d.ctrl[:] = np.concatenate(self._q_cmd)
        self._prev_pose = (self._ref_pos.copy(), self._ref_rot.copy())
        self._set_grippers(np.zeros((self.num_grippers, 6)))
        mujoco.mj_forward(m, d)

    def _raw_state(self) -> dict[str, Any]:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        s = np.zeros(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, s, spec)
        q_cmd = [q.copy() for q in self._q_cmd] if self.arms else []
        return {"physics": s, "q_cmd": q_cmd, "time": float(self.data.time)}

    def reset(self) -> Observation:
        """Back to the settled start (time 0, grippers at rest). Returns the first observation."""
        self._load_raw(self._state0)
        self.data.time = 0.0
        self._warnings = self._warning_counts()
        self._last_twist = np.zeros((self.num_grippers, 6))
        self._last_health_extra: dict[str, Any] = {}
        return self.observe()

    def _load_raw(self, state: dict[str, Any]) -> None:
        mujoco.mj_setState(
            self.model, self.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION
        )
        if self.arms:
            self._q_cmd = [np.asarray(q, dtype=float).copy() for q in state["q_cmd"]]
            self._ik.set_q(self._q_cmd)  # type: ignore[union-attr]
            poses = self._ik.fk(self._q_cmd)  # type: ignore[union-attr]
            self._ref_pos = np.stack([p for p, _ in poses])
            self._ref_rot = np.stack([r for _, r in poses])
        else:
            d = self.data
            self._ref_pos = np.stack([d.qpos[a : a + 3] for a in self._grip_qadr]).copy()
            self._ref_rot = np.stack([_mat(d.qpos[a + 3 : a + 7]) for a in self._grip_qadr])
        self._prev_pose = self._hand_poses()
        self._refresh()

    # -- state -------------------------------------------------------------------------------

    def save_state(self) -> dict[str, Any]:
        """A snapshot that :meth:`load_state` restores bit-exactly (on this scene only)."""
        s = self._raw_state()
        s["scene"] = self._model_hash
        s["ref"] = (self._ref_pos.copy(), self._ref_rot.copy())
        return s

    def load_state(self, state: dict[str, Any]) -> Observation:
        if not isinstance(state, dict) or "physics" not in state:
            raise ValueError("state: expected a dict from Scene.save_state()")
        if state.get("scene") != self._model_hash:
            raise ValueError(
                f"state: saved from another scene (model {state.get('scene')!r}), not "
                f"{self.name!r} (model {self._model_hash!r})"
            )
        self._load_raw(state)
        self.data.time = state["time"]
        self._ref_pos, self._ref_rot = (a.copy() for a in state["ref"])
        self._last_twist = np.zeros((self.num_grippers, 6))
        self._warnings = self._warning_counts()
        return self.observe()

    def _points(self) -> np.ndarray:
        return self.data.flexvert_xpos.copy()

    def _hand_poses(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        pos = d.xpos[self._gripper_ids].copy()
        rot = d.xmat[self._gripper_ids].reshape(-1, 3, 3).copy()
        if self.arms:
            # The gripper centre is the tool site (same frame as the tool body).
            return pos, rot
        return pos, rot

    def _refresh(self) -> None:
        """Recompute kinematics, flex and contacts at the current state (one instant)."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)
        mujoco.mj_collision(m, d)

    def observe(self) -> Observation:
        """The current instant: points, gripper poses, realised twists, contacts, health."""
        d = self.data
        pos, rot = self._hand_poses()
        geoms = np.asarray(d.contact.geom[: d.ncon]).copy()
        if self._vertex_contact:
            geoms[self._object_geom[geoms]] = -1  # index -1 reads the last entry: False
        contacts = Contacts(
            geoms,
            np.asarray(d.contact.dist[: d.ncon]).copy(),
            self._geom_names,
        )
        points = self._points()
        return Observation(
            points=points,
            gripper_pos=pos,
            gripper_rot=rot,
            twist=self._last_twist.copy(),
            time=float(d.time),
            contacts=contacts,
            health=self._health(points, pos, rot),
        )

    def _warning_counts(self) -> list[int]:
        return self.data.warning.number.tolist()

    def stretch_ratio(self, points: np.ndarray) -> float:
        """Eq. 11 for this object. A rope's rest distances are arc lengths, so by the triangle
        inequality the largest pair ratio is attained by an edge: O(P) instead of O(P^2)."""
        if isinstance(self.spec_object, RopeSpec):
            # The longest edge, as sqrt of the largest squared length: the same number as the
            # largest norm (sqrt is monotone and correctly rounded), in fewer NumPy calls (this
            # runs every control step, where each call on tiny arrays costs microseconds).
            d = points[1:] - points[:-1]
            return float(np.sqrt((d * d).sum(axis=1).max()) / self.spec_object.spacing)
        return float(self._gamma_fn(jnp.asarray(points), self._rest_j))

    def _health(self, points: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> Health:
        # Every control step, on small arrays: written with few NumPy calls, each giving the
        # same numbers as the plain form (a norm's maximum as the square root of the largest
        # squared norm; warnings compared as Python ints).
        gamma = self.stretch_ratio(points)
        owner = self._held_owner
        want = pos[owner] + np.einsum("nj,nij->ni", self._held_offsets_all, rot[owner])
        gap = points[self._held_all] - want
        err = float(np.sqrt((gap * gap).sum(axis=1).max())) if gap.size else 0.0
        pen = -_min_distance(self._obstacles_np, pos)  # > 0: the gripper centre is inside
        counts = self._warning_counts()
        warned: dict[str, int] = {}
        if counts != self._warnings:
            warned = {
                _WARNING_NAMES.get(i, str(i)): c - c0
                for i, (c, c0) in enumerate(zip(counts, self._warnings, strict=True))
                if c != c0
            }
            self._warnings = counts
        extra = self._last_health_extra
        if self._vc_np:
            off = _off_face(self._vc_np, points, self._vc_reach)
            if off:
                warned["vertex_contact_off_face"] = off
        return Health(
            stretch_ratio=gamma,
            grasp_error=err,
            gripper_penetration=pen,
            warnings=warned,
            tear=gamma > self.tear_ratio,
            impossible=bool((pen > 0).any()),
            clipped=bool(extra.get("clipped", False)),
            ik_error=float(extra.get("ik_error", 0.0)),
        )

    def deformable_object(self) -> DeformableObject:
        """The model-side description: rest distances and grasp of this scene's object."""
        return DeformableObject.create(self.rest_distances, self.grasp)

    def stretching_pairs(self) -> StretchingPairs:
        """Stretching-avoidance pairs of this scene's object (rest shape, grasp)."""
        o = self.spec_object
        rest = o.straight_positions() if isinstance(o, RopeSpec) else self.rest_positions
        return geometry.stretching_pairs(rest, self.rest_distances, self.grasp)

    def object_state(self, obs: Observation | None = None) -> ObjectState:
        """The MuJoCo -> JAX boundary: an :class:`~dirigid_jax.ObjectState` of an observation."""
        o = obs or self.observe()
        return ObjectState.create(o.points, o.gripper_pos, o.gripper_rot)

    # -- stepping ----------------------------------------------------------------------------

    def check_twist(self, twist: Any) -> np.ndarray:
        """Validate a (G, 6) or (6G,) twist; ValueError for bad shapes, NaN or absurd speeds."""
        t = np.asarray(twist, dtype=float) if not isinstance(twist, np.ndarray) else twist
        if t.dtype.kind not in "fiu":
            raise ValueError(f"twist: expected a real array, got dtype {t.dtype}")
        t = t.astype(float)
        if t.shape == (6 * self.num_grippers,):
            t = t.reshape(self.num_grippers, 6)
        if t.shape != (self.num_grippers, 6):
            raise ValueError(
                f"twist: expected shape (G, 6) = ({self.num_grippers}, 6), got {t.shape}"
            )
        if not np.isfinite(t).all():
            raise ValueError("twist: expected finite values, found NaN or inf")
        v, w = t[:, :3], t[:, 3:]
        lin = np.sqrt((v * v).sum(axis=1))  # the norms, in fewer NumPy calls (every step)
        ang = np.sqrt((w * w).sum(axis=1))
        if (lin > MAX_LINEAR_SPEED).any() or (ang > MAX_ANGULAR_SPEED).any():
            raise ValueError(
                f"twist: linear speed {lin.max():.3g} m/s / angular {ang.max():.3g} rad/s exceeds "
                f"the scene's bound ({MAX_LINEAR_SPEED} m/s, {MAX_ANGULAR_SPEED} rad/s)"
            )
        return t

    def step(self, twist: Any) -> Observation:
        """Execute twist (G, 6) = [v world (m/s), omega gripper frame (rad/s)] for one control
        step dt; returns the observation at its end."""
        t = self.check_twist(twist)
        start = self._hand_poses()
        self._advance(t)
        pos, rot = self._hand_poses()
        self._last_twist = _twist_between(start, (pos, rot), self.dt)
        return self.observe()

    def _advance(self, t: np.ndarray) -> None:
        extra: dict[str, Any] = {"clipped": False, "ik_error": 0.0}
        if self.arms:
            self._advance_arms(t, extra)
        else:
            h = self.physics_dt
            for _ in range(self.substeps):
                for g in range(self.num_grippers):
                    self._ref_pos[g] = self._ref_pos[g] + t[g, :3] * h
                    self._ref_rot[g] = _exp_rot(t[g, 3:], h, self._ref_rot[g])
                self._set_grippers(t)
                self._physics_step()
            self._set_grippers(t)
        self._last_health_extra = extra
        self._refresh()

    def _set_grippers(self, t: np.ndarray) -> None:
        """Write the free grippers' poses/twists (and the prescribed cloth vertices)."""
        d = self.data
        if not self.arms:
            for g in range(self.num_grippers):
                qa, da = self._grip_qadr[g], self._grip_dadr[g]
                d.qpos[qa : qa + 3] = self._ref_pos[g]
                d.qpos[qa + 3 : qa + 7] = _quat(self._ref_rot[g])
                d.qvel[da : da + 3] = t[g, :3]
                d.qvel[da + 3 : da + 6] = t[g, 3:]
            if not self.is_rope:
                v = [t[g, :3] for g in range(self.num_grippers)]
                w = [self._ref_rot[g] @ t[g, 3:] for g in range(self.num_grippers)]
                self._prescribe(self._ref_pos, self._ref_rot, v, w)

    def _prescribe(self, pos: Any, rot: Any, v: Any, w: Any) -> None:
        """Set the held cloth vertices to their place on the gripper (pose, world twist)."""
        d = self.data
        for g, held in enumerate(self._held):
            r = self._held_offsets[g] @ rot[g].T
            target = pos[g] + r
            vel = v[g] + np.cross(w[g], r)
            for k, i in enumerate(held):
                qa, da = self._vertex_qpos[i], self._vertex_dof[i]
                d.qpos[qa : qa + 3] = target[k] - self.rest_positions[i]
                d.qvel[da : da + 3] = vel[k]

    def _advance_arms(self, t: np.ndarray, extra: dict[str, Any]) -> None:
        ik = self._ik
        assert ik is not None
        d = self.data
        for g in range(self.num_grippers):
            self._ref_pos[g] = self._ref_pos[g] + t[g, :3] * self.dt
            self._ref_rot[g] = _exp_rot(t[g, 3:], self.dt, self._ref_rot[g])
        ik.set_q(self._q_cmd)
        q_new, info = ik.solve(list(zip(self._ref_pos, self._ref_rot, strict=True)), self.dt)
        extra["clipped"] = bool(any(info["at_joint_limit"])) or info["pose_error"] > 1e-3
        extra["ik_error"] = info["pose_error"]
        q_old = self._q_cmd
        self._q_cmd = q_new
        qd = [(q1 - q0) / self.dt for q0, q1 in zip(q_old, q_new, strict=True)]
        qdot = np.concatenate(qd)
        lead = self._servo_lead()
        q0_all, q1_all = np.concatenate(q_old), np.concatenate(q_new)
        for s in range(self.substeps):
            if not self.is_rope:
                a = s / self.substeps
                q_ref = [(1 - a) * q0 + a * q1 for q0, q1 in zip(q_old, q_new, strict=True)]
                self._prescribe_from_arms(q_ref, qd)
            a1 = (s + 1) / self.substeps
            d.ctrl[:] = ((1 - a1) * q0_all + a1 * q1_all) + lead * qdot
            self._physics_step()
        if not self.is_rope:
            self._prescribe_from_arms(q_new, qd)

    def _servo_lead(self) -> np.ndarray:
        # A position servo f = kp (u - q) - kv qdot lags by kv/kp * qdot; commanding
        # u = q_ref + kv/kp * qdot_ref cancels that lag (velocity feed-forward).
        m = self.model
        return -m.actuator_biasprm[:, 2] / m.actuator_gainprm[:, 0]

    def _prescribe_from_arms(self, qs: list[np.ndarray], qd: list[np.ndarray]) -> None:
        """The held cloth vertices follow the arms' commanded hand poses (the servos track them
        to a fraction of a millimetre; the difference shows as the grasp error)."""
        ik = self._ik
        assert ik is not None
        poses = ik.fk(qs)
        vel = ik.hand_velocity(qs, qd)
        self._prescribe(
            [p for p, _ in poses], [r for _, r in poses], [v for v, _ in vel], [w for _, w in vel]
        )

    def _physics_step(self) -> None:
        d = self.data
        d.qfrc_applied[self._drag_dofs] = -self._drag * d.qvel[self._drag_dofs]
        mujoco.mj_step(self.model, d)


def _twist_between(
    start: tuple[np.ndarray, np.ndarray], end: tuple[np.ndarray, np.ndarray], dt: float
) -> np.ndarray:
    """The constant twist [v world, omega body] that moves each pose ``start`` to ``end`` in dt."""
    (p0, r0), (p1, r1) = start, end
    out = np.zeros((len(p0), 6))
    for g in range(len(p0)):
        out[g, :3] = (p1[g] - p0[g]) / dt
        out[g, 3:] = _log_rot(r0[g].T @ r1[g]) / dt
    return out


def _model_hash(model: mujoco.MjModel, scene: Scene, version: str) -> str:
    """Hash of the compiled model (its MJB bytes, after the run-time edits) and the settle rules."""
    buf = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    h = hashlib.sha256(buf.tobytes())
    h.update(
        repr(
            (
                dataclasses.astuple(scene.config.obj),
                scene._initial_points().round(9).tobytes(),
                SETTLE_SPEED,
                SETTLE_HOLD,
                SETTLE_MAX,
                HELD_MASS_FACTOR,
                version,
            )
        ).encode()
    )
    return h.hexdigest()[:16]


class _NumpyPrimitive(NamedTuple):
    """A primitive's type and its fields as host (NumPy) arrays, read once: the health check
    runs every control step, and reading a JAX array's value costs a transfer each time."""

    kind: type
    f: dict[str, np.ndarray]


def _numpy_primitives(prims: tuple[Any, ...]) -> tuple[_NumpyPrimitive, ...]:
    return tuple(
        _NumpyPrimitive(
            type(p),
            {k.name: np.asarray(getattr(p, k.name), dtype=float) for k in dataclasses.fields(p)},
        )
        for p in prims
    )


def _check_vertex_contact(indices: Any, prims: tuple[Any, ...]) -> tuple[int, ...]:
    """Validate ``SceneConfig.vertex_contact``: indices of planes or of boxes whose local +z
    face points up (a table top)."""
    if not isinstance(indices, (tuple, list)):
        raise ValueError(f"vertex_contact: expected a tuple of obstacle indices, got {indices!r}")
    out = []
    for k in indices:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < len(prims):
            raise ValueError(
                f"vertex_contact: expected obstacle indices in [0, {len(prims)}), got {indices!r}"
            )
        p = prims[int(k)]
        up = isinstance(p, ob.Box) and float(np.asarray(p.rotation, dtype=float)[2, 2]) > 1 - 1e-9
        if not (isinstance(p, ob.Plane) or up):
            raise ValueError(
                f"vertex_contact: obstacle {k} must be a plane or a box with its +z face up "
                f"(a table top), got {type(p).__name__}"
            )
        out.append(int(k))
    return tuple(sorted(set(out)))


def _add_vertex_spheres(
    spec: mujoco.MjSpec, flex: Any, vertbody: list[str], vert: np.ndarray
) -> None:
    """One massless, invisible sphere of the flex's radius and contact parameters at every flex
    vertex (in its vertex body, or at its offset in the gripper body that clamps it), touching
    only the obstacles of bit ``VERTEX_CONTACT_BIT``."""
    if vert.size == 0:  # every vertex at its body's origin
        vert = np.zeros((len(vertbody), 3))
    for i, body in enumerate(vertbody):
        g = spec.body(body).add_geom()
        g.name = f"vertex_sphere{i}"
        g.type = mujoco.mjtGeom.mjGEOM_SPHERE
        g.size = [float(flex.radius), 0.0, 0.0]
        g.pos = vert[i]
        g.mass = 0.0
        g.rgba = [0.0, 0.0, 0.0, 0.0]
        g.group = 5
        g.contype = VERTEX_CONTACT_BIT
        g.conaffinity = 0
        g.condim = int(flex.condim)
        g.friction = list(flex.friction)
        g.solref = list(flex.solref)
        g.solimp = list(flex.solimp)
        g.solmix = float(flex.solmix)
        g.priority = int(flex.priority)
        g.margin = float(flex.margin)
        g.gap = float(flex.gap)


def _off_face(prims: tuple[_NumpyPrimitive, ...], x: np.ndarray, reach: float) -> int:
    """How many points (N, 3) are past the edge of a vertex-contact box's top face and within
    ``reach`` of the box: there an element could touch the edge between its vertex spheres."""
    count = 0
    for p in prims:
        if p.kind is not ob.Box:
            continue  # a plane has no edge
        f = p.f
        local = (x - f["center"]) @ f["rotation"]
        beyond = np.abs(local[:, :2]) > f["half_extents"][:2]
        if beyond.any():  # the common case, every point over the face, stops here
            outside = beyond.any(axis=1)
            count += int((_sdf_numpy(p, x[outside]) < reach).sum())
    return count


def _min_distance(prims: tuple[_NumpyPrimitive, ...], x: np.ndarray) -> np.ndarray:
    """Signed distance (m) of each point (N, 3) to the nearest obstacle (NumPy; inf if none)."""
    if not prims:
        return np.full(len(x), np.inf)
    out = _sdf_numpy(prims[0], x)
    for p in prims[1:]:
        out = np.minimum(out, _sdf_numpy(p, x))
    return out


def _sdf_numpy(p: _NumpyPrimitive, x: np.ndarray) -> np.ndarray:
    """The primitives' signed distances in NumPy (the same formulas as dirigid_jax.obstacles)."""
    f = p.f
    if p.kind is ob.Sphere:
        return np.linalg.norm(x - f["center"], axis=1) - float(f["radius"])
    if p.kind is ob.Plane:
        return (x - f["point"]) @ f["normal"]
    if p.kind is ob.Box:
        local = (x - f["center"]) @ f["rotation"]
        q = np.abs(local) - f["half_extents"]
        qp = np.maximum(q, 0.0)
        return np.sqrt((qp * qp).sum(axis=1)) + np.minimum(q.max(axis=1), 0.0)
    if p.kind is ob.Capsule:
        a, b = f["a"], f["b"]
        w = b - a
        t = np.clip((x - a) @ w / max(float(w @ w), 1e-300), 0.0, 1.0)
        return np.linalg.norm(x - (a + t[:, None] * w), axis=1) - float(f["radius"])
    if p.kind is ob.Cylinder:
        m = x - f["center"]
        axis = f["axis"]
        s = m @ axis
        rho = np.linalg.norm(m - s[:, None] * axis, axis=1)
        d = np.stack([rho - float(f["radius"]), np.abs(s) - float(f["half_length"])], axis=1)
        return np.minimum(d.max(axis=1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=1)
    raise ValueError(f"unsupported primitive {p.kind.__name__}")
