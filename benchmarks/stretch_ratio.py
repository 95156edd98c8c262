"""Stretch ratio (Eq. 11) over all pairs: the triangle of static blocks against the full-row loop.

    python benchmarks/stretch_ratio.py --out FILE.json [--quick]

``stretch_ratio_core`` visits each pair of the symmetric rest matrix once, through static
row-block slices, up to ``MAX_TRIANGLE_BLOCKS`` blocks; beyond that (and before this benchmark's
change) it loops over full rows of 256, visiting every pair twice. Both are compiled here side by
side (the full-row loop by setting the block limit to 0 while tracing it) and timed round robin,
value alone and value with gradient, for the 30 x 50 cloth (1500 points: the controllers' and the
scene health check's largest object), the 20 x 20 cloth and the 39-point rope, float32 and
float64, blocked on the output. The JSON also records that both give the same value and gradient.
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
from dirigid_jax import geometry

OBJECTS = {
    "rope 39": lambda: np.asarray(dj.rope_rest_positions(39, 0.02)),
    "cloth 20 x 20": lambda: np.asarray(dj.cloth_rest_positions(20, 20, 0.4, 0.4)),
    "cloth 30 x 50": lambda: np.asarray(dj.cloth_rest_positions(30, 50, 0.3, 0.5)),
}


def _compiled(limit: int, grad: bool):  # type: ignore[no-untyped-def]
    """stretch_ratio_core (or its value and gradient) traced with the block limit ``limit``."""

    def f(p, r):  # type: ignore[no-untyped-def]
        return geometry.stretch_ratio_core(p, r)

    fn = jax.jit(jax.value_and_grad(f) if grad else f)
    saved = geometry.MAX_TRIANGLE_BLOCKS

    def traced(p, r):  # type: ignore[no-untyped-def]
        geometry.MAX_TRIANGLE_BLOCKS = limit
        try:
            return fn.lower(p, r).compile()
        finally:
            geometry.MAX_TRIANGLE_BLOCKS = saved

    return traced


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    repeats = 5 if args.quick else 21
    rng = np.random.default_rng(0)
    rows = []
    for name, make in OBJECTS.items():
        rest_pos = make()
        rest = np.asarray(dj.euclidean_rest_distances(rest_pos))
        pts = rest_pos + rng.normal(scale=0.002, size=rest_pos.shape)
        for dtype in (jnp.float32, jnp.float64):
            p, r = jnp.asarray(pts, dtype), jnp.asarray(rest, dtype)
            for grad in (False, True):
                tri = _compiled(geometry.MAX_TRIANGLE_BLOCKS, grad)(p, r)
                full = _compiled(0, grad)(p, r)
                same = jax.tree.map(
                    lambda a, b: float(jnp.max(jnp.abs(a - b))), tri(p, r), full(p, r)
                )
                times = _timing.round_robin(
                    {"triangle": lambda f=tri: f(p, r), "full_rows": lambda f=full: f(p, r)},
                    repeats,
                )
                ms = {k: float(np.median(v) * 1e3) for k, v in times.items()}
                row = {
                    "object": name,
                    "points": len(pts),
                    "dtype": jnp.dtype(dtype).name,
                    "with_gradient": grad,
                    "triangle_ms": ms["triangle"],
                    "full_rows_ms": ms["full_rows"],
                    "triangle_over_full": ms["triangle"] / ms["full_rows"],
                    "max_abs_difference": same,
                }
                rows.append(row)
                print(
                    f"{name:14s} {row['dtype']:8s} {'value+grad' if grad else 'value':10s} "
                    f"triangle {ms['triangle']:8.3f} ms  full rows {ms['full_rows']:8.3f} ms  "
                    f"ratio {row['triangle_over_full']:.2f}",
                    flush=True,
                )
    _timing.write_json(
        args.out, {"benchmark": "stretch_ratio", "machine": _timing.machine(), "cases": rows}
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
