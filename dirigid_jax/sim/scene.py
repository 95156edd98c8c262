"""A MuJoCo scene of a rope or cloth held by grippers: build, reset, observe, step, save/load.

Constructs, chosen by measurement on MuJoCo 4.0.1 (see the module-level constants):

* The object is a ``flexcomp`` (dim=1 rope, dim=2 cloth) with **edge equality** constraints and a
  stiff ``solref`` (0.004): inextensible to about 1 % at rest, 0.04 ms (rope 29) and 2.2 ms
  (cloth 20x20) per 2 ms physics step with ``implicitfast``. Elastic flexes (bending rods,
  elastic2d membranes) need the ``discrete`` integrator and cannot be pinned to mocap bodies;
  edge equality can, and held points then move exactly with their gripper.
* Grippers are **mocap bodies** driven kinematically by the commanded twist (or the tool bodies
  of two iiwa-style arms, see :mod:`dirigid_jax.sim.arms`). Held vertices are *re-pointed* to the
  gripper body in MjSpec (their generated bodies deleted afterwards), a hard pin: held points
  stay on their gripper to machine precision while dragging.

The scene is the boundary between MuJoCo and the JAX model: :meth:`Scene.object_state` converts
an observation to a :class:`dirigid_jax.ObjectState` once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from dirigid_jax import geometry
from dirigid_jax.models import DeformableObject, ObjectState
from dirigid_jax.obstacles import as_primitives
from dirigid_jax.sim.arms import ArmTracker, add_iiwa
from dirigid_jax.sim.geoms import add_obstacle_geom

PHYSICS_DT = 0.002  # s; 5 substeps per 0.01 s control step
CONTROL_DT = 0.01
EDGE_SOLREF = 0.004  # s; the default 0.02 let a rope stretch 9-21 %
# Speeds a step accepts: 5x the controllers' bound (0.2 m/s), far above any sane command.
MAX_LINEAR_SPEED = 1.0  # m/s
MAX_ANGULAR_SPEED = 10.0  # rad/s


@dataclass(frozen=True)
class ObjectSpec:
    """Rope (dim 1) or cloth (dim 2) description in real units."""

    kind: str  # "rope" | "cloth"
    count: tuple[int, int]  # (nodes, 1) for a rope, (nx, ny) for a cloth
    size: tuple[float, float]  # rope: (length, radius); cloth: (size_x, size_y)
    origin: tuple[float, float, float]  # position of vertex 0
    mass: float = 0.1  # kg, whole object
    friction: float = 0.8
    radius: float = 0.01  # collision radius of rope nodes / cloth vertices (m)
    damping: float = 0.002  # edge damping
    # Linear drag on every vertex, per unit mass (1/s), standing in for air resistance: without
    # it a hanging cloth swings like an undamped pendulum (free-edge speeds of 6-7 m/s measured).
    drag: float = 3.0
    # Start a cloth hanging from its y = origin[1] edge (an isometric fold of the flat rest
    # shape) instead of flat, so the settle phase does not begin with a free fall.
    hang: bool = False

    def initial_positions(self) -> np.ndarray:
        rest = self.rest_positions()
        if not self.hang:
            return rest
        y0, z0 = self.origin[1], self.origin[2]
        out = rest.copy()
        out[:, 1] = y0
        out[:, 2] = z0 - (rest[:, 1] - y0)
        return out

    def rest_positions(self) -> np.ndarray:
        if self.kind == "rope":
            n = self.count[0]
            return geometry.rope_rest_positions(n, self.size[0] / (n - 1), start=self.origin)
        nx, ny = self.count
        return geometry.cloth_rest_positions(nx, ny, self.size[0], self.size[1], origin=self.origin)

    def edges(self) -> np.ndarray:
        if self.kind == "rope":
            return geometry.rope_edges(self.count[0])
        return geometry.cloth_edges(*self.count)


@dataclass
class Observation:
    points: np.ndarray  # (P, 3)
    gripper_pos: np.ndarray  # (G, 3)
    gripper_rot: np.ndarray  # (G, 3, 3)
    time: float
    contacts: list[tuple[str, str, float]] = field(default_factory=list)  # (geom, geom, dist)


def _flexcomp_xml(obj: ObjectSpec) -> str:
    rest = obj.rest_positions()
    center = 0.5 * (rest.min(axis=0) + rest.max(axis=0))
    if obj.kind == "rope":
        n = obj.count[0]
        sp = obj.size[0] / (n - 1)
        count, spacing, dim = f"{n} 1 1", f"{sp} {sp} {sp}", 1
    else:
        nx, ny = obj.count
        sx, sy = obj.size[0] / (nx - 1), obj.size[1] / (ny - 1)
        count, spacing, dim = f"{nx} {ny} 1", f"{sx} {sy} {sx}", 2
    return f"""
<mujoco model="dirigid_scene">
  <compiler angle="radian"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic"/>
  <size memory="64M"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <flexcomp name="obj" type="grid" count="{count}" spacing="{spacing}"
              pos="{center[0]} {center[1]} {center[2]}" radius="{obj.radius}" dim="{dim}"
              mass="{obj.mass}" rgba="0.2 0.4 0.9 1">
      <edge equality="true" solref="{EDGE_SOLREF} 1" damping="{obj.damping}"/>
      <contact condim="3" solref="0.005 1" friction="{obj.friction}" selfcollide="none"/>
    </flexcomp>
  </worldbody>
</mujoco>"""


def _look_down() -> np.ndarray:
    """Gripper orientation used by every scene: tool z axis pointing down."""
    return np.diag([1.0, -1.0, -1.0])


class Scene:
    """A built MuJoCo scene. Use :func:`dirigid_jax.sim.make_scene` to get one by name."""

    def __init__(
        self,
        name: str,
        obj: ObjectSpec,
        gripper_pos: np.ndarray,
        grasp_radius: float,
        obstacles: tuple[Any, ...],
        gamma_s: float,
        s_s: float = 0.4,
        arms: bool = False,
        settle_steps: int = 100,
        arm_bases: np.ndarray | None = None,
    ) -> None:
        self.name = name
        self.spec_object = obj
        self.gamma_s = gamma_s
        self.s_s = s_s
        self.dt = CONTROL_DT
        self.substeps = round(CONTROL_DT / PHYSICS_DT)
        self.obstacles = tuple(as_primitives(obstacles))
        self.rest_positions = obj.rest_positions()
        self.initial_positions = obj.initial_positions()
        self.edges = obj.edges()
        self.rest_distances = geometry.euclidean_rest_distances(self.rest_positions)
        self.num_points = len(self.rest_positions)
        gp = np.asarray(gripper_pos, dtype=float).reshape(-1, 3)
        self.num_grippers = len(gp)
        self.grasp = geometry.grasp_from_radius(self.rest_positions, gp, grasp_radius)
        self.arms = arms
        self._build(gp, arm_bases)
        self.settle_steps = settle_steps
        self.reset()

    # -- construction ------------------------------------------------------------------------

    def _build(self, gp: np.ndarray, arm_bases: np.ndarray | None) -> None:
        spec = mujoco.MjSpec.from_string(_flexcomp_xml(self.spec_object))
        for name, p in zip(
            spec.flexes[0].vertbody, self.spec_object.initial_positions(), strict=True
        ):
            spec.body(name).pos = p
        for k, prim in enumerate(self.obstacles):
            add_obstacle_geom(spec.worldbody, prim, f"obstacle{k}")
        rot0 = _look_down()
        quat0 = np.zeros(4)
        mujoco.mju_mat2Quat(quat0, rot0.ravel())
        self._gripper_bodies: list[str] = []
        self._arm_joints: list[list[str]] = []
        self._tool_sites: list[str] = []
        for g in range(self.num_grippers):
            if self.arms:
                base = (
                    arm_bases[g] if arm_bases is not None else gp[g] + np.array([0.0, -0.55, -0.45])
                )
                joints, tool, site = add_iiwa(spec, f"arm{g}_", base, np.array([1.0, 0, 0, 0]))
                self._arm_joints.append(joints)
                self._tool_sites.append(site)
                self._gripper_bodies.append(tool)
            else:
                b = spec.worldbody.add_body()
                b.name = f"gripper{g}"
                b.mocap = True
                b.pos = gp[g]
                b.quat = quat0
                self._gripper_bodies.append(b.name)
            marker = spec.body(self._gripper_bodies[-1]).add_geom()
            marker.type = mujoco.mjtGeom.mjGEOM_SPHERE
            marker.size = [0.012, 0, 0]
            marker.rgba = [0.9, 0.1, 0.1, 1]
            marker.contype = 0
            marker.conaffinity = 0
            marker.mass = 0.01
        self._initial_gripper_pos = gp.copy()
        self._initial_gripper_rot = np.stack([rot0] * self.num_grippers)
        if self.arms:
            self._pin_to_arms(spec, gp, rot0)
        self._repoint(spec, gp, rot0)
        self.model = spec.compile()
        # Edge rest lengths are computed at compile time from qpos0; with arms the held vertices
        # sit on tool bodies whose zero pose is elsewhere, so set them from the rest shape.
        ev = self.model.flex_edge.reshape(-1, 2)
        self.model.flexedge_length0[:] = np.linalg.norm(
            self.rest_positions[ev[:, 0]] - self.rest_positions[ev[:, 1]], axis=1
        )
        self.data = mujoco.MjData(self.model)
        # Slide dofs of the free vertices (flex vertex bodies may not carry joint damping, so the
        # drag is applied as a generalised force before every physics step).
        vb = self.model.flex_vertbodyid
        free = [b for b in vb if self.model.body_mocapid[b] < 0 and self.model.body_dofnum[b] == 3]
        self._vertex_dofs = (
            np.concatenate([self.model.body_dofadr[b] + np.arange(3) for b in free])
            if free
            else np.zeros(0, dtype=int)
        )
        self._drag = self.spec_object.drag * self.spec_object.mass / self.num_points
        self._gripper_body_ids = np.array(
            [
                mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, n)
                for n in self._gripper_bodies
            ]
        )
        self._mocap_ids = np.array([self.model.body_mocapid[b] for b in self._gripper_body_ids])
        if self.arms:
            self._setup_trackers()

    def _pin_to_arms(self, spec: mujoco.MjSpec, gp: np.ndarray, rot0: np.ndarray) -> None:
        """Solve the arms' IK to the initial gripper poses before the flex is pinned to them."""
        m = spec.compile()
        self._home_q = []
        for g in range(self.num_grippers):
            home = np.array([0.0, 0.6, 0.0, -1.4, 0.0, 0.9, 0.0])
            tr = ArmTracker.for_arm(
                m, self._arm_joints[g], self._tool_sites[g], home, damping=1e-2, null_gain=0.05
            )
            q = home.copy()
            for _ in range(200):
                q, _ = tr.solve(q, gp[g], rot0, iterations=1)
            x, r = tr.fk(q)
            if np.linalg.norm(x - gp[g]) > 1e-4 or np.abs(r - rot0).max() > 1e-3:
                raise RuntimeError(f"arm {g}: the initial gripper pose is out of reach")
            self._home_q.append(q)

    def _repoint(self, spec: mujoco.MjSpec, gp: np.ndarray, rot0: np.ndarray) -> None:
        """Hard-pin held vertices to their gripper body: re-point first, then delete bodies."""
        flex = spec.flexes[0]
        old = list(flex.vertbody)
        pos0 = np.array([spec.body(b).pos for b in old])
        self._vertex_offset = np.zeros((len(old), 3))
        new = list(old)
        vert = np.zeros((len(old), 3))
        for g in range(self.num_grippers):
            for i in np.flatnonzero(self.grasp[g]):
                new[i] = self._gripper_bodies[g]
                # Local offset in the gripper frame (the same for a mocap and an arm tool body:
                # both start at gp[g] with orientation rot0; arms are reset to that IK pose).
                vert[i] = rot0.T @ (pos0[i] - gp[g])
        flex.vertbody = new
        flex.vert = vert.ravel()
        for a, b in zip(old, new, strict=True):
            if a != b:
                spec.delete(spec.body(a))

    def _setup_trackers(self) -> None:
        m = self.model
        self._trackers = [
            ArmTracker.for_arm(m, self._arm_joints[g], self._tool_sites[g], self._home_q[g])
            for g in range(self.num_grippers)
        ]
        self._qadr = [tr.qpos_adr for tr in self._trackers]
        self._lead = -m.actuator_biasprm[:, 2] / m.actuator_gainprm[:, 0]

    # -- state -------------------------------------------------------------------------------

    def reset(self) -> Observation:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if self.arms:
            for g in range(self.num_grippers):
                d.qpos[self._qadr[g]] = self._home_q[g]
            self._q_cmd = [q.copy() for q in self._home_q]
            d.ctrl[:] = np.concatenate(self._q_cmd)
        else:
            quat = np.zeros(4)
            for g in range(self.num_grippers):
                mujoco.mju_mat2Quat(quat, self._initial_gripper_rot[g].ravel())
                d.mocap_pos[self._mocap_ids[g]] = self._initial_gripper_pos[g]
                d.mocap_quat[self._mocap_ids[g]] = quat
        mujoco.mj_forward(m, d)
        for _ in range(self.settle_steps):
            self._physics_step()
        d.time = 0.0
        self.clipped = np.zeros(self.num_grippers, dtype=bool)
        return self.observe()

    def observe(self) -> Observation:
        d = self.data
        pos = d.xpos[self._gripper_body_ids].copy()
        rot = d.xmat[self._gripper_body_ids].reshape(-1, 3, 3).copy()
        contacts = []
        for c in d.contact[: d.ncon]:
            n1 = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, c.geom1) or "flex"
            n2 = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, c.geom2) or "flex"
            contacts.append((n1, n2, float(c.dist)))
        return Observation(
            points=d.flexvert_xpos.copy(),
            gripper_pos=pos,
            gripper_rot=rot,
            time=float(d.time),
            contacts=contacts,
        )

    def deformable_object(self) -> DeformableObject:
        return DeformableObject.create(self.rest_distances, self.grasp)

    def object_state(self, obs: Observation | None = None) -> ObjectState:
        o = obs or self.observe()
        return ObjectState.create(o.points, o.gripper_pos, o.gripper_rot)

    def save_state(self) -> dict[str, Any]:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        size = mujoco.mj_stateSize(self.model, spec)
        s = np.zeros(size)
        mujoco.mj_getState(self.model, self.data, s, spec)
        out: dict[str, Any] = {"physics": s}
        if self.arms:
            out["q_cmd"] = [q.copy() for q in self._q_cmd]
        return out

    def load_state(self, state: dict[str, Any]) -> None:
        mujoco.mj_setState(
            self.model, self.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION
        )
        if self.arms:
            self._q_cmd = [q.copy() for q in state["q_cmd"]]
        mujoco.mj_forward(self.model, self.data)

    # -- stepping ----------------------------------------------------------------------------

    def _check_twist(self, twist: Any) -> np.ndarray:
        t = np.asarray(twist, dtype=float)
        if t.shape == (6 * self.num_grippers,):
            t = t.reshape(self.num_grippers, 6)
        if t.shape != (self.num_grippers, 6):
            raise ValueError(
                f"twist: expected shape (G, 6) = ({self.num_grippers}, 6), got {t.shape}"
            )
        if not np.all(np.isfinite(t)):
            raise ValueError("twist: expected finite values, found NaN or inf")
        lin = np.linalg.norm(t[:, :3], axis=1)
        ang = np.linalg.norm(t[:, 3:], axis=1)
        if np.any(lin > MAX_LINEAR_SPEED) or np.any(ang > MAX_ANGULAR_SPEED):
            raise ValueError(
                f"twist: linear speed {lin.max():.3g} m/s / angular {ang.max():.3g} rad/s exceeds "
                f"the scene's bound ({MAX_LINEAR_SPEED} m/s, {MAX_ANGULAR_SPEED} rad/s)"
            )
        return t

    def step(self, twist: Any) -> Observation:
        """Execute twist (G, 6) = [v world, omega gripper frame] for one control step dt."""
        t = self._check_twist(twist)
        d = self.data
        h = PHYSICS_DT
        if self.arms:
            self._step_arms(t)
            return self.observe()
        for _ in range(self.substeps):
            for g in range(self.num_grippers):
                k = self._mocap_ids[g]
                d.mocap_pos[k] = d.mocap_pos[k] + t[g, :3] * h
                q = d.mocap_quat[k].copy()
                mujoco.mju_quatIntegrate(q, t[g, 3:], h)
                mujoco.mju_normalize4(q)
                d.mocap_quat[k] = q
            self._physics_step()
        return self.observe()

    def _step_arms(self, t: np.ndarray) -> None:
        d = self.data
        targets = []
        for g, tr in enumerate(self._trackers):
            x, r = tr.fk(self._q_cmd[g])
            x_des = x + t[g, :3] * self.dt
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, r.ravel())
            mujoco.mju_quatIntegrate(q, t[g, 3:], self.dt)
            r_des = np.zeros(9)
            mujoco.mju_quat2Mat(r_des, q)
            q_new, clipped = tr.solve(self._q_cmd[g], x_des, r_des.reshape(3, 3))
            self.clipped[g] = clipped
            targets.append((self._q_cmd[g], q_new))
            self._q_cmd[g] = q_new
        # Velocity feed-forward: a position servo f = kp (u - q) - kv qdot lags by kv/kp * qdot;
        # commanding u = q_ref + kv/kp * qdot_ref cancels that lag.
        qdot = np.concatenate([(q1 - q0) / self.dt for q0, q1 in targets])
        for s in range(self.substeps):
            a = (s + 1) / self.substeps
            q_ref = np.concatenate([(1 - a) * q0 + a * q1 for q0, q1 in targets])
            d.ctrl[:] = q_ref + self._lead * qdot
            self._physics_step()

    def _physics_step(self) -> None:
        d = self.data
        d.qfrc_applied[self._vertex_dofs] = -self._drag * d.qvel[self._vertex_dofs]
        mujoco.mj_step(self.model, d)

    def held_point_error(self, obs: Observation | None = None) -> float:
        """Largest distance of a held vertex from where its gripper holds it (m)."""
        o = obs or self.observe()
        err = 0.0
        for g in range(self.num_grippers):
            held = np.flatnonzero(self.grasp[g])
            want = (
                o.gripper_pos[g]
                + (
                    o.gripper_rot[g]
                    @ self._initial_gripper_rot[g].T
                    @ (self.initial_positions[held] - self._initial_gripper_pos[g]).T
                ).T
            )
            err = max(err, float(np.linalg.norm(o.points[held] - want, axis=1).max()))
        return err
