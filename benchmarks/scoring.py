"""Batched candidate scoring throughput: candidates/s against N, beside batch_predict and a bound.

    python benchmarks/scoring.py --out FILE.json [--quick] [--max-n 1048576]

Cases: rope 39 points and cloth 30 x 50 (1500 points), two grippers each, the paper's new
controller settings, with obstacles that put every point within one step's reach (a table just
below the object: the obstacle projection runs on all points) and without obstacles; float32
(and float64 for the rope). For each N: :func:`dirigid_jax.scoring.score` (objective,
violations, best feasible) in one jitted call, and -- up to the N whose (N, P, 3) output fits in
memory -- :func:`dirigid_jax.batch_predict` (velocities only) for comparison. Every timing
blocks on the result; figures are medians of repeated calls. ``kernels``: per case, both chunk
kernels of :func:`~dirigid_jax.scoring.score` (``"fused"`` and ``"cpu"``, the default everywhere)
sampled in alternation at one N (2^16 on the CPU, 2^20 on a GPU), and their ratio.
``chunks`` (full runs): candidates/s of :func:`~dirigid_jax.scoring.score` at chunk sizes
64, 256, 1024 and 8192 in rounds at N = 2^16 on the CPU, the evidence for its default chunk; on
a GPU 8192 to 2^20 at N = 2^20 (the sizes whose (chunk, P) arrays stay under 4 GiB).

The arithmetic bound: the device's measured float32 matrix-product rate (a large GEMM, the most
a device can do) divided by :func:`dirigid_jax.scoring.arithmetic_flops` per candidate -- an
upper bound no elementwise-heavy kernel reaches (one exp counts as 10 flops).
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
from dirigid_jax import obstacles as ob
from dirigid_jax.scoring import KERNELS, arithmetic_flops, default_chunk, make_problem, score


def gemm_flops(dtype: jnp.dtype) -> float:
    n = 4096 if jax.default_backend() == "cpu" else 8192
    a = jnp.ones((n, n), dtype)
    f = jax.jit(lambda x: x @ x)
    t = _timing.median_seconds(lambda: f(a), 3 if jax.default_backend() == "cpu" else 10)
    return 2.0 * n**3 / t


def case(kind: str, dtype: np.dtype, obstacles: bool):
    rng = np.random.default_rng(0)
    if kind == "rope":
        rest_pos = dj.rope_rest_positions(39, 0.02)
        grasp = dj.grasp_from_indices(39, [[0], [38]])
        pos = rest_pos[[0, 38]]
    else:
        rest_pos = dj.cloth_rest_positions(30, 50, 0.29, 0.49)
        corners = rest_pos[[0, 29 * 50]]
        grasp = dj.grasp_from_radius(rest_pos, corners, 0.03)
        pos = corners
    rest = dj.euclidean_rest_distances(rest_pos)
    pts = rest_pos * 0.98 + 0.002 * rng.standard_normal(rest_pos.shape)
    obj = dj.DeformableObject.create(rest, grasp)
    pairs = dj.stretching_pairs(rest_pos, rest, grasp)
    obs: tuple = ()
    if obstacles:
        # Lying flat 0.1 mm above a table: every point within one step's reach of it, so the
        # projection runs on all of them (a table 3 mm below the noisy points, as before stop
        # 42, was out of every point's reach once the reach became per point at stop 41).
        pts[:, 2] = float(pts[:, 2].mean())
        obs = (ob.Plane([0, 0, float(pts[0, 2]) - 1e-4], [0, 0, 1]),)
    settings = dj.ConstraintSettings(dt=0.01, dq_max=0.002, l_c=0.023, gamma_s=1.1, s_s=0.4)
    ctrl = dj.NewController(obj, pairs, obstacles=obs, gripper_obstacles=(), settings=settings)
    c = lambda a: np.asarray(a, dtype=dtype)  # noqa: E731
    state = dj.ObjectState.create(c(pts), c(pos), np.stack([np.eye(3, dtype=dtype)] * 2))
    desired = c(0.05 * rng.standard_normal(pts.shape))
    problem = make_problem(ctrl.spec, state, desired)
    return ctrl, obj, state, problem, obs


CHUNKS = (64, 256, 1024, 8192)
# On a GPU: sizes up to one chunk of 2^20, those whose (chunk, P) float arrays stay under 4 GiB.
GPU_CHUNKS = (8192, 1 << 16, 1 << 18, 1 << 20)
GPU_CHUNK_BYTES = 4 << 30


def chunk_sweep(problem, cands, repeats: int = 7, sizes=CHUNKS) -> dict:
    """Candidates/s of :func:`score` at each chunk size of ``sizes``, sampled round-robin (so
    machine noise hits all alike); medians per size."""
    fns = {ch: (lambda ch=ch: score(problem, cands, chunk=ch)) for ch in sizes}
    times = _timing.round_robin(fns, repeats, inner=1)
    n = cands.shape[0]
    rates = {str(ch): n / float(np.median(t)) for ch, t in times.items()}
    best = max(rates, key=lambda k: rates[k])
    return {"n": n, "candidates_per_s": rates, "best_chunk": int(best)}


def run(args: argparse.Namespace) -> dict:
    quick = args.quick
    gpu = jax.default_backend() != "cpu"
    max_n = args.max_n or (1 << 20 if gpu else 1 << 18)
    ns = [1 << k for k in range(10, int(np.log2(max_n)) + 1, 2)]
    if quick:
        ns = ns[:2]
    out: dict = {"machine": _timing.machine(), "cases": []}
    peak32 = gemm_flops(jnp.float32)
    out["gemm_flops_float32"] = peak32
    dtypes = [np.float32] + ([np.float64] if jax.config.read("jax_enable_x64") else [])
    for kind in ("rope", "cloth"):
        for dtype in dtypes:
            if kind == "cloth" and dtype == np.float64:
                continue
            for obstacles in (True, False):
                ctrl, obj, state, problem, obs = case(kind, np.dtype(dtype), obstacles)
                num_p = obj.num_points
                near = int(np.sum(np.asarray(problem.near) >= 0))
                flops = arithmetic_flops(num_p, 2, near)
                row = {
                    "object": kind,
                    "points": num_p,
                    "dtype": np.dtype(dtype).name,
                    "obstacles": obstacles,
                    "near_points": near,
                    "flops_per_candidate": flops,
                    "bound_candidates_per_s": peak32 / flops,
                    "score": [],
                    "batch_predict": [],
                }
                rng = np.random.default_rng(1)
                for n in ns:
                    cands = jnp.asarray(0.15 * rng.standard_normal((n, 2, 6)), dtype)
                    chunk = default_chunk() if not gpu else min(n, 1 << 16)
                    reps = 3 if (quick or n >= 1 << 18) else 7
                    t = _timing.median_seconds(lambda: score(problem, cands, chunk=chunk), reps)
                    row["score"].append(
                        {"n": n, "chunk": chunk, "seconds": t, "candidates_per_s": n / t}
                    )
                    mem = n * num_p * 3 * np.dtype(dtype).itemsize
                    if mem <= (2 << 30 if gpu else 512 << 20):
                        t2 = _timing.median_seconds(
                            lambda: dj.batch_predict(
                                ctrl.spec.params, obj, state, cands, obs, 0.01
                            ),
                            reps,
                        )
                        row["batch_predict"].append(
                            {"n": n, "seconds": t2, "candidates_per_s": n / t2}
                        )
                    print(
                        f"{kind} {np.dtype(dtype).name} obstacles={obstacles} N={n}: score "
                        f"{n / t:.3g}/s"
                        + (
                            f", batch_predict {row['batch_predict'][-1]['candidates_per_s']:.3g}/s"
                            if row["batch_predict"] and row["batch_predict"][-1]["n"] == n
                            else ""
                        ),
                        flush=True,
                    )
                n_k = min(max_n, 1 << 20 if gpu else 1 << 16) if not quick else ns[-1]
                cands = jnp.asarray(0.15 * rng.standard_normal((n_k, 2, 6)), dtype)
                chunk = default_chunk() if not gpu else min(n_k, 1 << 16)
                fa, fb = (
                    (lambda k=k: score(problem, cands, chunk=chunk, kernel=k)) for k in KERNELS
                )
                ta, tb = _timing.paired_samples(fa, fb, 3 if quick else 7)
                row["kernels"] = {
                    "n": n_k,
                    "chunk": chunk,
                    **{
                        f"{k}_candidates_per_s": n_k / float(np.median(t))
                        for k, t in zip(KERNELS, (ta, tb), strict=True)
                    },
                    f"{KERNELS[1]}_over_{KERNELS[0]}": float(np.median(ta) / np.median(tb)),
                }
                print(f"  kernels at N={n_k}: {row['kernels']}", flush=True)
                if not quick:
                    sizes = CHUNKS
                    if gpu:
                        per = num_p * 3 * np.dtype(dtype).itemsize
                        sizes = tuple(
                            c for c in GPU_CHUNKS if c <= n_k and c * per <= GPU_CHUNK_BYTES
                        )
                    row["chunks"] = chunk_sweep(problem, cands, sizes=sizes)
                    print(f"  chunks at N={n_k}: {row['chunks']}", flush=True)
                best = max(r["candidates_per_s"] for r in row["score"])
                row["best_candidates_per_s"] = best
                row["fraction_of_bound"] = best / row["bound_candidates_per_s"]
                out["cases"].append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="two sizes only (smoke run)")
    ap.add_argument("--max-n", type=int, default=0, help="largest N (default 2^20 GPU, 2^18 CPU)")
    ap.add_argument("--x64", action="store_true", help="enable float64 (adds float64 rope rows)")
    args = ap.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    _timing.write_json(args.out, run(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
