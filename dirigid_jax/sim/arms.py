"""KUKA LBR iiwa 14-style 7-DoF arms built from the public kinematic data, and their IK.

Kinematics (iiwa 14 R820 data sheet / URDF): seven revolute joints alternating about the link
z and y axes in the zero pose (z, y, z, -y, z, y, z), the base-to-shoulder offset 0.36 m, the
elbow offsets 0.42 m and 0.40 m, the wrist-to-flange offset 0.126 m; joint limits +-170, 120,
170, 120, 170, 120, 175 degrees. Links are capsules. Every link is gravity-compensated and driven
by a position servo.

Tracking (:class:`ArmTracker`): damped-least-squares differential IK on MuJoCo's site Jacobian,
with a null-space pull toward the home posture, integrated on the *commanded* joint vector at
the control rate (closing the loop on measured joints was unstable with the servos' lag); the
commanded vector is clipped to the joint limits, so a twist that would leave them is clipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

# (offset from the previous joint in its frame, joint axis), iiwa 14 in the zero pose.
IIWA14_JOINTS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 0.1575), (0.0, 0.0, 1.0)),
    ((0.0, 0.0, 0.2025), (0.0, 1.0, 0.0)),
    ((0.0, 0.0, 0.2045), (0.0, 0.0, 1.0)),
    ((0.0, 0.0, 0.2155), (0.0, -1.0, 0.0)),
    ((0.0, 0.0, 0.1845), (0.0, 0.0, 1.0)),
    ((0.0, 0.0, 0.2155), (0.0, 1.0, 0.0)),
    ((0.0, 0.0, 0.0810), (0.0, 0.0, 1.0)),
)
IIWA14_FLANGE = 0.045
IIWA14_LIMITS_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
IIWA14_LINK_RADIUS = (0.07, 0.07, 0.065, 0.065, 0.06, 0.055, 0.045)
IIWA14_LINK_MASS = (4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3)


def add_iiwa(
    spec: mujoco.MjSpec,
    prefix: str,
    base_pos: np.ndarray,
    base_quat: np.ndarray,
    tool_length: float = 0.06,
    kp: float = 20000.0,
) -> tuple[list[str], str, str]:
    """Add one arm; returns (joint names, tool body name, tool site name)."""
    parent = spec.worldbody.add_body()
    parent.name = f"{prefix}base"
    parent.pos = np.asarray(base_pos, dtype=float)
    parent.quat = np.asarray(base_quat, dtype=float)
    g = parent.add_geom()
    g.type = mujoco.mjtGeom.mjGEOM_CYLINDER
    g.size = [0.08, 0.04, 0]
    g.pos = [0, 0, 0.04]
    g.contype = 0
    g.conaffinity = 0
    joints = []
    offsets = [j[0] for j in IIWA14_JOINTS[1:]] + [(0.0, 0.0, IIWA14_FLANGE + tool_length)]
    for k, ((off, axis), nxt) in enumerate(zip(IIWA14_JOINTS, offsets, strict=True)):
        body = parent.add_body()
        body.name = f"{prefix}link{k + 1}"
        body.pos = np.asarray(off, dtype=float)
        body.gravcomp = 1.0
        j = body.add_joint()
        j.name = f"{prefix}j{k + 1}"
        j.type = mujoco.mjtJoint.mjJNT_HINGE
        j.axis = np.asarray(axis, dtype=float)
        lim = np.deg2rad(IIWA14_LIMITS_DEG[k])
        j.range = [-lim, lim]
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.damping = np.array([2.0, 0.0, 0.0])  # MuJoCo 4: (linear, 0, 0)
        j.armature = 0.1
        geom = body.add_geom()
        geom.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        geom.fromto = [0, 0, 0, *nxt] if k < 6 else [0, 0, 0, 0, 0, IIWA14_FLANGE]
        geom.size = [IIWA14_LINK_RADIUS[k], 0, 0]
        geom.mass = IIWA14_LINK_MASS[k]
        geom.rgba = [1.0, 0.45, 0.0, 1.0] if k % 2 else [0.85, 0.85, 0.85, 1.0]
        # Arm links do not collide with the object or the scene: the task-space collision
        # constraint covers the grippers only (as in the paper).
        geom.contype = 0
        geom.conaffinity = 0
        joints.append(j.name)
        act = spec.add_actuator()
        act.name = f"{prefix}a{k + 1}"
        act.target = j.name
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=kp * (1.0 if k < 4 else 0.3), dampratio=1.0)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE  # limits live on the joints
        parent = body
    tool = parent.add_body()
    tool.name = f"{prefix}tool"
    tool.pos = [0.0, 0.0, IIWA14_FLANGE + tool_length]
    tool.gravcomp = 1.0
    site = tool.add_site()
    site.name = f"{prefix}tool_site"
    return joints, tool.name, site.name


def _rotation_error(r_des: np.ndarray, r_cur: np.ndarray) -> np.ndarray:
    """World-frame axis-angle of r_des r_cur^T."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, (r_des @ r_cur.T).ravel())
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


@dataclass
class ArmTracker:
    """Differential IK for one arm on a scratch ``MjData`` (kinematics only)."""

    model: mujoco.MjModel
    qpos_adr: np.ndarray  # (7,)
    dof_adr: np.ndarray  # (7,)
    site_id: int
    lower: np.ndarray
    upper: np.ndarray
    home: np.ndarray
    damping: float = 1e-3
    null_gain: float = 0.2

    def __post_init__(self) -> None:
        self.scratch = mujoco.MjData(self.model)

    @classmethod
    def for_arm(
        cls, model: mujoco.MjModel, joints: list[str], site: str, home: np.ndarray, **kwargs: float
    ) -> ArmTracker:
        """A tracker for the arm whose joints and tool site are named (limits: iiwa 14)."""
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
        lim = np.deg2rad(IIWA14_LIMITS_DEG)
        return cls(
            model,
            np.array([model.jnt_qposadr[i] for i in ids]),
            np.array([model.jnt_dofadr[i] for i in ids]),
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site),
            -lim,
            lim,
            np.asarray(home, dtype=float).copy(),
            **kwargs,
        )

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self.scratch
        d.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.site_id].copy(), d.site_xmat[self.site_id].reshape(3, 3).copy()

    def solve(
        self, q: np.ndarray, x_des: np.ndarray, r_des: np.ndarray, iterations: int = 3
    ) -> tuple[np.ndarray, bool]:
        """Joint vector reaching (x_des, r_des) from q; returns (q_new, clipped)."""
        d = self.scratch
        q = q.copy()
        clipped = False
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        for _ in range(iterations):
            x, r = self.fk(q)
            err = np.concatenate([x_des - x, _rotation_error(r_des, r)])
            mujoco.mj_comPos(self.model, d)
            mujoco.mj_jacSite(self.model, d, jacp, jacr, self.site_id)
            jac = np.vstack([jacp[:, self.dof_adr], jacr[:, self.dof_adr]])
            jjt = jac @ jac.T + self.damping**2 * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err)
            pinv = jac.T @ np.linalg.solve(jjt, jac)
            dq += (np.eye(7) - pinv) @ (self.null_gain * (self.home - q))
            q_new = np.clip(q + dq, self.lower, self.upper)
            clipped = clipped or bool(np.any(q_new != q + dq))
            q = q_new
        return q, clipped
