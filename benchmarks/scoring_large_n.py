"""Candidates per second of ``scoring.score`` for rope 39 (float32) at large N and chunk sizes.

    python benchmarks/scoring_large_n.py --out FILE.json

The rope case of ``benchmarks/scoring.py`` (two grippers, the paper's settings), without
obstacles and lying flat just above a table (every point projected by Eq. 9), at N = 2^20,
2^21 and 2^22 candidates; per N the chunk sizes are sampled round-robin (7 rounds, every call
blocked on its result), medians. Meant for a GPU: on a CPU pass ``--max-log-n 16``
(``--quick``: 2^12 only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing
from scoring import case, chunk_sweep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0].replace("``", ""))
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--max-log-n", type=int, default=22, help="largest N as a power of two")
    ap.add_argument("--quick", action="store_true", help="N = 2^12 only, 3 rounds (smoke run)")
    args = ap.parse_args(argv)
    if args.quick:
        args.max_log_n = 12
    if not 1 <= args.max_log_n <= 30:
        ap.error(f"--max-log-n: expected an integer from 1 to 30, got {args.max_log_n}")
    out: dict = {"machine": _timing.machine(), "rows": []}
    for obstacles in (False, True):
        _, _, _, problem, _ = case("rope", np.dtype(np.float32), obstacles)
        for log_n in range(min(20, args.max_log_n), args.max_log_n + 1):
            n = 1 << log_n
            rng = np.random.default_rng(1)
            cands = jnp.asarray(0.15 * rng.standard_normal((n, 2, 6)), jnp.float32)
            sizes = (1 << 14, 1 << 16, 1 << 18) if obstacles else (1 << 16, 1 << 18, 1 << 20, n)
            sweep = chunk_sweep(
                problem, cands, 3 if args.quick else 7, sorted({min(c, n) for c in sizes})
            )
            row = {"obstacles": obstacles, "n": n, "candidates_per_s": sweep["candidates_per_s"]}
            print(row, flush=True)
            out["rows"].append(row)
    _timing.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
