"""Model evaluation speed: one jitted prediction, a vmapped batch, and a vectorised NumPy baseline.

    python benchmarks/model_eval.py --out FILE.json [--quick] [--gpu-candidates 65536]

Directional-rigidity model (no obstacles) on rope 29/39 (1 and 2 grippers) and cloth 20x20 and
30x50 (2 grippers), float64 and float32. Every timing blocks on the output; figures are medians.
The validated call (:func:`dirigid_jax.predict`) and the bare jitted core are sampled in
alternation, each call blocked on its own result; ``validated_over_jit`` is the median of the
paired ratios.
The paper's Table II (ms per prediction, i7-8700K, C++) is stored alongside.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

import dirigid_jax as dj

PAPER_TABLE_II_MS = {
    "rope-wrapping-cylinder": {"bullet": 0.686, "new_model": 0.029, "evals_per_call": 50.72},
    "rope-matching-zig-path": {"bullet": 0.571, "new_model": 0.014, "evals_per_call": 143.5},
    "cloth-passing-single-pole": {"bullet": 19.29, "new_model": 1.172, "evals_per_call": 83.81},
    "cloth-covering-two-cylinders": {"bullet": 3.680, "new_model": 0.339, "evals_per_call": 63.32},
}


def make_case(kind: str, n: int, grippers: int, dtype: np.dtype):
    rng = np.random.default_rng(0)
    if kind == "rope":
        rest_pos = dj.rope_rest_positions(n, 0.02)
        held = [[0]] if grippers == 1 else [[0], [n - 1]]
        grasp = dj.grasp_from_indices(n, held)
        pos = rest_pos[[h[0] for h in held]]
    else:
        nx, ny = n
        rest_pos = dj.cloth_rest_positions(nx, ny, 0.01 * (nx - 1) * 1.0, 0.01 * (ny - 1))
        corners = rest_pos[[0, (nx - 1) * ny]]
        grasp = dj.grasp_from_radius(rest_pos, corners, 0.015)
        pos = corners
    rest = dj.euclidean_rest_distances(rest_pos)
    pts = rest_pos * 0.97 + 0.002 * rng.standard_normal(rest_pos.shape)
    rot = np.stack([np.eye(3)] * grasp.shape[0])
    c = lambda a: np.asarray(a, dtype=dtype)  # noqa: E731
    obj = dj.DeformableObject.create(c(rest), grasp)
    state = dj.ObjectState.create(c(pts), c(pos), c(rot))
    params = dj.DirectionalRigidity(dtype.type(4.0), dtype.type(10.0), dtype.type(20.0))
    return (
        obj,
        state,
        params,
        c(pts),
        c(pos),
        c(rot),
        np.asarray(obj.geometry.closest),
        c(obj.geometry.rho),
        c(obj.geometry.theta),
    )


def numpy_predict(pts, pos, rot, closest, rho, theta, twist, k=(4.0, 10.0, 20.0)):
    """Vectorised NumPy directional-rigidity prediction (same formulas, no JAX)."""
    k_g, k_d, k_r = k
    d = pts[closest] - pts[:, None, :]
    v = twist[:, :3]
    nd = np.linalg.norm(d, axis=-1)
    nv = np.linalg.norm(v, axis=-1)[None, :]
    valid = (nd > 1e-6) & (nv > 1e-6)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(valid, np.einsum("pgk,gk->pg", d, v) / (nd * nv), 1.0)
        tau = np.minimum(nd / np.where(rho < 1e-5, 1.0, rho), 1.0)
    alpha = np.exp(k_g * rho * (cos - 1.0))
    beta = np.where(rho < 1e-5, 1.0, tau**k_d)
    w_r = np.exp(-k_r * rho)
    omega = np.einsum("gij,gj->gi", rot, twist[:, 3:])
    r = pts[:, None, :] - pos[None]
    rot_v = np.cross(np.broadcast_to(omega[None], r.shape), r)
    return np.sum(
        (theta * alpha * beta)[..., None] * v[None] + (theta * w_r)[..., None] * rot_v, axis=1
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="fewer repeats (CI smoke run)")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument(
        "--gpu-candidates",
        type=int,
        default=0,
        help="also time this many candidates in one call (candidates per second)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    reps = 15 if args.quick else 101
    cases = []
    specs = [
        ("rope", 29, 1),
        ("rope", 29, 2),
        ("rope", 39, 1),
        ("rope", 39, 2),
        ("cloth", (20, 20), 2),
        ("cloth", (30, 50), 2),
    ]
    for kind, n, g in specs:
        for dtype in (np.dtype(np.float64), np.dtype(np.float32)):
            obj, state, params, pts, pos, rot, closest, rho, theta = make_case(kind, n, g, dtype)
            rng = np.random.default_rng(1)
            twist = (0.1 * rng.standard_normal((g, 6))).astype(dtype)
            twists = (0.1 * rng.standard_normal((args.batch, g, 6))).astype(dtype)
            tw_j, tws_j = jnp.asarray(twist), jnp.asarray(twists)
            out = dj.predict(params, obj, state, tw_j)
            assert out.dtype == dtype, (out.dtype, dtype)
            ref = numpy_predict(pts, pos, rot, closest, rho, theta, twist)
            err = float(np.abs(np.asarray(out) - ref).max())
            raw = jax.jit(dj.predict_velocities)  # the same call without the Python-side checks
            singles, raws = _timing.paired_samples(
                lambda: dj.predict(params, obj, state, tw_j),
                lambda: raw(params, obj, state, tw_j),
                reps,
                inner=5,
            )
            single = float(np.median(singles))
            batch = _timing.median_seconds(
                lambda: dj.batch_predict(params, obj, state, tws_j), max(5, reps // 5)
            )
            npy = _timing.median_seconds(
                lambda: numpy_predict(pts, pos, rot, closest, rho, theta, twist), reps, inner=5
            )
            npts = int(pts.shape[0])
            row = {
                "object": kind,
                "points": npts,
                "grippers": g,
                "dtype": dtype.name,
                "single_us": single * 1e6,
                "single_us_p10": float(np.percentile(singles, 10)) * 1e6,
                "jit_only_us": float(np.median(raws)) * 1e6,
                "jit_only_us_p10": float(np.percentile(raws, 10)) * 1e6,
                "validated_over_jit": float(np.median(singles / raws)),
                "batch_us_per_candidate": batch * 1e6 / args.batch,
                "numpy_us": npy * 1e6,
                "numpy_over_single": npy / single,
                "max_abs_diff_vs_numpy": err,
            }
            if args.gpu_candidates:
                big = jnp.asarray(
                    (0.1 * rng.standard_normal((args.gpu_candidates, g, 6))).astype(dtype)
                )
                t_big = _timing.median_seconds(lambda: dj.batch_predict(params, obj, state, big), 5)
                row["large_batch"] = args.gpu_candidates
                row["candidates_per_second"] = args.gpu_candidates / t_big
            cases.append(row)
            print(
                f"{kind:5s} P={npts:5d} G={g} {dtype.name:7s} single {single * 1e6:8.1f} us "
                f"(p10 {row['single_us_p10']:6.1f}, jit-only {row['jit_only_us']:6.1f}, "
                f"ratio {row['validated_over_jit']:4.2f})  "
                f"batch {batch * 1e6 / args.batch:8.3f} us/cand  numpy {npy * 1e6:8.1f} us"
                + (f"  {row['candidates_per_second']:.3g} cand/s" if args.gpu_candidates else "")
            )
    _timing.write_json(
        args.out,
        {
            "benchmark": "model_eval",
            "machine": _timing.machine(),
            "batch": args.batch,
            "cases": cases,
            "paper_table_ii_ms": PAPER_TABLE_II_MS,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
