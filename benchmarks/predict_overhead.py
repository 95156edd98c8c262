"""Where the validated ``predict`` spends its time beyond the bare jitted core.

    python benchmarks/predict_overhead.py --out FILE.json [--quick]

One case per row (rope 39 with two grippers, cloth 30 x 50, float32, no obstacles). Five ways
of making the same prediction are sampled round-robin, every call blocked on its own result:

- ``bare_defaults``: ``jax.jit(predict_velocities)`` given only (params, obj, state, twist), so
  ``obstacles`` and ``dt`` are the function's defaults (trace-time constants, nothing to transfer);
- ``bare``: the same jitted function with every argument passed explicitly (``dt`` a Python float);
- ``flag_unread``: the same core compiled with the finiteness flag as a second output, only the
  velocities waited for;
- ``flag_read``: as ``flag_unread``, and the flag read back to the host (its transfer started at
  once, then waited for: what :func:`dirigid_jax.predict` does where a platform cannot place the
  flag in host memory);
- ``flag_host``: as ``flag_read``, with the flag placed in pinned host memory by the compiled
  program itself (``jax.device_put(flag, jax.memory.Space.Host)`` inside the jit), so reading it
  waits for the program and nothing else (what :func:`dirigid_jax.predict` does where it can);
- ``validated``: :func:`dirigid_jax.predict` with a JAX-array twist (shape checks, then the
  value check: on the CPU NumPy reads the array in place after the call is dispatched, which
  overlaps the call where it runs asynchronously (the cloth, not the rope); elsewhere the flag);
- ``validated_numpy``: :func:`dirigid_jax.predict` with a NumPy twist (checked on the host, then
  transferred);
- ``bare_fresh`` / ``validated_fresh``: ``bare`` and ``validated`` given a new JAX array on every
  call (drawn from a pool made beforehand), so that nothing a first read of an array caches on it
  (NumPy's view of a CPU array) is reused;
- ``validated_read``: ``validated_fresh`` with every array of its pool read once by NumPy
  beforehand, as a caller that has looked at its twist leaves it (off the CPU, JAX then keeps a
  host copy on the array, which :func:`dirigid_jax.predict` checks instead of the flag).

Medians in microseconds and the ratios to ``bare``.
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
from model_eval import make_case

import dirigid_jax as dj


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0].replace("``", ""))
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    args = ap.parse_args(argv)
    repeats = 21 if args.quick else 201
    bare = jax.jit(dj.predict_velocities)

    def with_flag(params, obj, state, twist, obstacles, dt):  # type: ignore[no-untyped-def]
        out = dj.predict_velocities(params, obj, state, twist, obstacles, dt)
        return out, jnp.all(jnp.isfinite(twist))

    flagged = jax.jit(with_flag)

    def with_host_flag(params, obj, state, twist, obstacles, dt):  # type: ignore[no-untyped-def]
        out, ok = with_flag(params, obj, state, twist, obstacles, dt)
        return out, jax.device_put(ok, jax.memory.Space.Host)

    host_flagged = jax.jit(with_host_flag)
    rows = []
    for kind, n in (("rope", 39), ("cloth", (30, 50))):
        obj, state, params, *_ = make_case(kind, n, 2, np.dtype(np.float32))
        rng = np.random.default_rng(1)
        tw_np = (0.1 * rng.standard_normal((2, 6))).astype(np.float32)
        tw = jnp.asarray(tw_np)
        dt = 0.01

        def flag_read():  # type: ignore[no-untyped-def]
            out, ok = flagged(params, obj, state, tw, None, dt)
            ok.copy_to_host_async()  # the read as the library does it
            if not np.asarray(ok):
                raise ValueError("twist")
            return out

        def flag_host():  # type: ignore[no-untyped-def]
            out, ok = host_flagged(params, obj, state, tw, None, dt)
            if not np.asarray(ok):
                raise ValueError("twist")
            return out

        # One fresh twist per call and variant: warm-up (3) + repeats x inner (5) calls each.
        pools = {
            k: iter([jnp.asarray(tw_np.copy()) for _ in range(3 + 5 * repeats)])
            for k in ("bare_fresh", "validated_fresh")
        }
        read_before = [jnp.asarray(tw_np.copy()) for _ in range(3 + 5 * repeats)]
        for x in read_before:
            np.asarray(x)  # each read once by NumPy beforehand
        pools["validated_read"] = iter(read_before)
        fns = {
            "bare_defaults": lambda: bare(params, obj, state, tw),
            "bare": lambda: bare(params, obj, state, tw, None, dt),
            "flag_unread": lambda: flagged(params, obj, state, tw, None, dt)[0],
            "flag_read": flag_read,
            "flag_host": flag_host,
            "validated": lambda: dj.predict(params, obj, state, tw),
            "validated_numpy": lambda: dj.predict(params, obj, state, tw_np),
            "bare_fresh": lambda: bare(params, obj, state, next(pools["bare_fresh"]), None, dt),
            "validated_fresh": lambda: dj.predict(
                params, obj, state, next(pools["validated_fresh"])
            ),
            "validated_read": lambda: dj.predict(params, obj, state, next(pools["validated_read"])),
        }
        samples = _timing.round_robin(fns, repeats)
        med = {k: float(np.median(v)) * 1e6 for k, v in samples.items()}
        row = {
            "object": kind,
            "points": int(state.points.shape[0]),
            "dtype": "float32",
            "median_us": med,
            "p10_us": {k: float(np.percentile(v, 10)) * 1e6 for k, v in samples.items()},
            "over_bare": {k: med[k] / med["bare"] for k in med},
        }
        rows.append(row)
        print(
            f"{kind:5s} P={row['points']:5d} "
            + "  ".join(f"{k} {v:7.1f} us ({row['over_bare'][k]:.2f}x)" for k, v in med.items())
        )
    _timing.write_json(
        args.out,
        {"benchmark": "predict_overhead", "machine": _timing.machine(), "cases": rows},
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
