"""The far points' share of the scoring objective as one Pallas kernel (for GPUs).

:func:`dirigid_jax.scoring.score` with ``kernel="pallas"`` evaluates, per candidate twist, the
weighted squared error of the model's point velocities over the points that cannot meet an
obstacle within the step (the ``far_weights`` of a :class:`~dirigid_jax.scoring.ScoringProblem`)
in one Pallas kernel: each program takes a block of candidates and loops over blocks of points
held in registers, so no (N, P) intermediate ever reaches the device's memory. XLA's own fusions
of the same arithmetic (the ``"cpu"`` and ``"fused"`` kernels) write several (C, P) arrays per
chunk, and on a GPU that memory traffic, not the arithmetic, bounds them.

The formulas are those of :func:`dirigid_jax.scoring._velocities` (Eq. 1 of the directional-
rigidity model, term by term in the same order). On the CPU the kernel runs in Pallas's
interpreter (correct, slow: for tests); elsewhere it is compiled by Pallas's Triton backend.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt
from jaxtyping import Array, Float

from dirigid_jax.models import DIRECTION_EPS

__all__ = ["BLOCK", "POINT_BLOCK", "far_objective"]

BLOCK = 64  # candidates per program
POINT_BLOCK = 64  # points per inner step (the points are padded to a multiple of it)


def _pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def _rows(num_g: int) -> dict[str, int]:
    """Row offsets of the per-point constants in the (R, P) matrix the kernel reads."""
    return {
        "rot": 0,  # 3 components x 3G omega entries
        "dhat": 9 * num_g,  # G x 3
        "dvalid": 12 * num_g,
        "trans": 13 * num_g,
        "krho": 14 * num_g,  # k_g * rho
        "desired": 15 * num_g,  # 3
        "weight": 15 * num_g + 3,
        "count": 15 * num_g + 4,
    }


def _constants(problem: Any, padded_points: int) -> Float[Array, "R Pp"]:
    pr = problem
    num_g, num_p = pr.rho.shape
    dtype = pr.points.dtype
    rows = [pr.rot_map.reshape(9 * num_g, num_p)]
    rows.append(jnp.transpose(pr.dhat, (0, 2, 1)).reshape(3 * num_g, num_p))
    rows.append(pr.dvalid.astype(dtype))
    rows.append(pr.trans)
    rows.append(pr.k_g * pr.rho)
    rows.append(pr.desired.T)
    rows.append(pr.far_weights[None, :])
    c = jnp.concatenate([r.astype(dtype) for r in rows], axis=0)
    num_r = c.shape[0]
    return jnp.pad(c, ((0, _pow2(num_r) - num_r), (0, padded_points - num_p)))


def _kernel(
    tw_ref: Any, c_ref: Any, out_ref: Any, *, num_g: int, num_blocks: int, point_block: int
) -> None:
    r = _rows(num_g)
    dtype = out_ref.dtype
    om = [tw_ref[g * 6 + 3 + j, :] for g in range(num_g) for j in range(3)]
    vs = [[tw_ref[g * 6 + k, :] for k in range(3)] for g in range(num_g)]
    nvs = [jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) for v in vs]

    def block(b: Any, acc: Any) -> Any:
        sl = pl.ds(b * point_block, point_block)

        def row(i: int) -> Any:
            return c_ref[i, sl][None, :]

        comps = []
        for k in range(3):
            base = r["rot"] + k * 3 * num_g
            ck = om[0][:, None] * row(base)
            for j in range(1, 3 * num_g):
                ck = ck + om[j][:, None] * row(base + j)
            comps.append(ck)
        for g in range(num_g):
            v, nv = vs[g], nvs[g]
            d0 = r["dhat"] + 3 * g
            dots = v[0][:, None] * row(d0)
            dots = dots + v[1][:, None] * row(d0 + 1)
            dots = dots + v[2][:, None] * row(d0 + 2)
            ok = (row(r["dvalid"] + g) > 0.5) & (nv > DIRECTION_EPS)[:, None]
            cos = jnp.where(ok, dots / jnp.where(nv > 0, nv, 1.0)[:, None], 1.0)
            a = row(r["trans"] + g) * jnp.exp(row(r["krho"] + g) * (cos - 1.0))
            comps = [comps[k] + a * v[k][:, None] for k in range(3)]
        sq = [(comps[k] - row(r["desired"] + k)) ** 2 for k in range(3)]
        return acc + jnp.sum((sq[0] + sq[1] + sq[2]) * row(r["weight"]), axis=1)

    acc = jnp.zeros(out_ref.shape, dtype)
    acc = block(0, acc) if num_blocks == 1 else jax.lax.fori_loop(0, num_blocks, block, acc)
    out_ref[...] = acc


def far_objective(
    problem: Any,
    twists: Float[Array, "C G 6"],
    interpret: bool | None = None,
    block: int = BLOCK,
    point_block: int = POINT_BLOCK,
    num_warps: int = 4,
) -> Float[Array, " C"]:
    """Sum over the far points of far_weight x |velocity - desired|^2 per candidate (C,).

    ``interpret``: None runs Pallas's interpreter on the CPU and compiles elsewhere.
    ``block`` candidates per program, ``point_block`` points per inner step (powers of two),
    ``num_warps`` per program (Triton)."""
    num_c, num_g = twists.shape[0], twists.shape[1]
    num_p = problem.rho.shape[1]
    dtype = problem.points.dtype
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    padded_p = -(-num_p // point_block) * point_block
    consts = _constants(problem, padded_p)
    padded_c = -(-num_c // block) * block
    tw = twists.reshape(num_c, 6 * num_g).astype(dtype).T
    tw = jnp.pad(tw, ((0, _pow2(6 * num_g) - 6 * num_g), (0, padded_c - num_c)))
    blocks = padded_p // point_block

    def kernel(tw_ref: Any, c_ref: Any, out_ref: Any) -> None:
        _kernel(tw_ref, c_ref, out_ref, num_g=num_g, num_blocks=blocks, point_block=point_block)

    out = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((padded_c,), dtype),
        grid=(padded_c // block,),
        in_specs=[
            pl.BlockSpec((tw.shape[0], block), lambda i: (0, i)),
            pl.BlockSpec(consts.shape, lambda i: (0, 0)),
        ],
        out_specs=pl.BlockSpec((block,), lambda i: (i,)),
        interpret=interpret,
        compiler_params=plt.CompilerParams(num_warps=num_warps, num_stages=1),
    )(tw, consts)
    return out[:num_c]
