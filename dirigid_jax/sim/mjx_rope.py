"""An MJX-compatible rope: a chain of capsule bodies joined by ball joints.

MJX cannot simulate flex ("Flex not implemented for JAX backend") and rejects the ``discrete``
integrator, so the flexcomp scenes stay on C MuJoCo. This rope (one capsule per segment, a ball
joint at each node, hanging from a fixed root) runs under ``mujoco.mjx`` and is meant for batched
stepping on a GPU. On a CPU with jax 0.10.x, XLA's fusion emitters make compile and step time grow
steeply with chain depth: set ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false`` there.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np


def capsule_rope_xml(
    num_links: int = 29,
    link_length: float = 0.02,
    radius: float = 0.01,
    mass: float = 0.05,
    height: float = 0.6,
) -> str:
    """MJCF of the chain, built as nested bodies along +x from a root at ``height``."""
    if num_links < 1:
        raise ValueError(f"num_links: expected >= 1, got {num_links}")
    opened, closed = [], []
    for k in range(num_links):
        x = 0.0 if k == 0 else link_length
        opened.append(
            f'<body name="link{k}" pos="{x} 0 0"><joint name="ball{k}" type="ball" damping="0.0005"/>'
            f'<geom type="capsule" fromto="0 0 0 {link_length} 0 0" size="{radius}" '
            f'mass="{mass / num_links}" contype="1" conaffinity="0"/>'
        )
        closed.append("</body>")
    return (
        '<mujoco model="capsule_rope"><option timestep="0.002" integrator="implicitfast"/>'
        '<worldbody><geom name="floor" type="plane" size="2 2 0.1" conaffinity="1"/>'
        f'<body name="root" pos="0 0 {height}">'
        + "".join(opened)
        + "".join(closed)
        + "</body></worldbody></mujoco>"
    )


def capsule_rope_model(num_links: int = 29, **kwargs: Any) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(capsule_rope_xml(num_links, **kwargs))


def node_positions(model: mujoco.MjModel, data: Any) -> np.ndarray:
    """(num_links + 1, 3) rope nodes: each link's origin plus the far end of the last link."""
    xpos = np.asarray(data.xpos)[2:]
    xmat = np.asarray(data.xmat)[-1].reshape(3, 3)
    tip = xpos[-1] + xmat @ np.array([float(model.geom_size[-1][1]) * 2, 0.0, 0.0])
    return np.vstack([xpos, tip])


def mjx_batched_stepper(model: mujoco.MjModel, batch: int, steps: int) -> tuple[Any, Any]:
    """(jitted function, initial batched data): ``f(d)`` advances every copy ``steps`` steps."""
    import jax
    from mujoco import mjx

    mx = mjx.put_model(model)
    d0 = mjx.put_data(model, mujoco.MjData(model))
    rng = np.random.default_rng(0)
    qvel = rng.normal(0.0, 0.1, (batch, model.nv))
    dbatch = jax.vmap(lambda v: d0.replace(qvel=v))(jax.numpy.asarray(qvel, dtype=d0.qvel.dtype))

    def run(d: Any) -> Any:
        def body(_: Any, dd: Any) -> Any:
            return jax.vmap(mjx.step, in_axes=(None, 0))(mx, dd)

        return jax.lax.fori_loop(0, steps, body, d)

    return jax.jit(run), dbatch
