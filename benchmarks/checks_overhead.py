"""What a value check at the Python boundary costs the jitted call that follows it.

    python benchmarks/checks_overhead.py --out FILE.json [--quick]

On this CPU a small jitted call runs on the calling thread, and its time depends on what ran just
before it: one NumPy ufunc dispatch (``np.isfinite(x).all()``, 1-2 us on its own) makes the next
call of the new controller (rope 29, a few hundred small kernels) tens of microseconds slower,
more than the check costs by itself. This script measures that, every call blocked on its own
result and the variants sampled round-robin in one process:

- ``sizes``: the rope-29 controller's bare call (``controllers._new_control_sequential``, the
  program :class:`~dirigid_jax.NewController` runs on the CPU) preceded by nothing, by NumPy's
  check and by the Python-float check (``_checks.all_finite``'s small-array form) of an array of
  n values; ``*_extra_us`` is the median minus the median with nothing before it. The two cross
  where :data:`dirigid_jax._checks.SMALL_FINITE` is set.
- ``wrappers``: :class:`~dirigid_jax.NewController` (rope 29 and 39, slack and stretched) and
  :func:`~dirigid_jax.predict` (rope 39, float32, JAX and NumPy twists) with the library's
  checks as they are (``python_floats``) and with ``SMALL_FINITE = 0`` (every check through
  NumPy: the controller's and the NumPy twist's checks as they were before this script; the
  JAX twist's check on the CPU went through Python floats before too), alternated; ``ratio``
  is python_floats / numpy. The controllers are given weights (ones), as the closed loop
  gives them, so their calls check two arrays.
- ``state_create``: :meth:`~dirigid_jax.ObjectState.create` of NumPy arrays (what a scene's
  ``object_state`` does every control step), rope 29 / cloth 20 x 20 / cloth 30 x 50 held by two
  grippers, against the same checks as they were before (``before``: each array moved by its
  own ``jnp.asarray``, the rotations checked by NumPy), alternated; ``ratio`` is now / before.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing
import controller_time as ct
from model_eval import make_case

import dirigid_jax as dj
from dirigid_jax import _checks
from dirigid_jax import controllers as ctl
from dirigid_jax import obstacles as ob
from dirigid_jax.constraints import ConstraintSettings


def _with_small(fn, small: int):  # type: ignore[no-untyped-def]
    """``fn`` run with ``_checks.SMALL_FINITE = small`` (restored afterwards)."""

    def run():  # type: ignore[no-untyped-def]
        old = _checks.SMALL_FINITE
        _checks.SMALL_FINITE = small
        try:
            return fn()
        finally:
            _checks.SMALL_FINITE = old

    return run


def _create_before(points, pos, rot):  # type: ignore[no-untyped-def]
    """ObjectState.create as it was: jnp.asarray of each array, the rotations through NumPy."""
    dims: dict = {}
    p = _checks.array("points", points, ("P", 3), dims)
    x = _checks.array("gripper_pos", pos, ("G", 3), dims)
    r = _checks.array("gripper_rot", rot, ("G", 3, 3), dims)
    rr = np.asarray(r).astype(float)
    err = np.abs(np.einsum("...ji,...jk->...ik", rr, rr) - np.eye(3)).max(axis=(-2, -1))
    det = np.linalg.det(rr)
    tol = _checks.ROTATION_TOLERANCE
    if np.flatnonzero(np.atleast_1d((err > tol) | (np.abs(det - 1.0) > tol))).size:
        raise ValueError("gripper_rot: expected rotation matrices")
    return dj.ObjectState(points=p, gripper_pos=x, gripper_rot=r)


def _medians_us(fns: dict, repeats: int) -> dict[str, float]:
    samples = _timing.round_robin(fns, repeats)
    return {k: float(np.median(v)) * 1e6 for k, v in samples.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="fewer repeats and sizes (smoke run)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    repeats = 11 if args.quick else 61
    passes = 1 if args.quick else 3
    plane = (ob.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),)

    rest_pos, obj, pairs, _ = ct.make_scene("rope", 29, 1.10)
    ctrl = dj.NewController(
        obj, pairs, obstacles=plane, settings=ConstraintSettings(gamma_s=1.10), backend="jax"
    )
    state = ct.state_for(rest_pos, obj.grasp, True, 1.10)
    desired = ct.desired_for(state)
    program = ctl._new_control_sequential

    def after(pre):  # type: ignore[no-untyped-def]
        def run():  # type: ignore[no-untyped-def]
            pre()
            return program(ctrl.spec, state, desired, None, None)[0]

        return run

    sizes = []
    for n in (12, 87) if args.quick else (12, 87, 300, 600, 1200, 4500):
        a = np.random.default_rng(0).normal(size=n)
        fns = {
            "nothing": after(lambda: None),
            "numpy": after(lambda a=a: bool(np.isfinite(a).all())),
            "python_floats": after(lambda a=a: all(map(math.isfinite, a.ravel().tolist()))),
        }
        for _ in range(passes):
            m = _medians_us(fns, repeats)
            row = {
                "values": n,
                "nothing_us": m["nothing"],
                "numpy_extra_us": m["numpy"] - m["nothing"],
                "python_floats_extra_us": m["python_floats"] - m["nothing"],
            }
            sizes.append(row)
            print(
                f"n={n:5d}  call {row['nothing_us']:6.1f} us  extra: numpy "
                f"{row['numpy_extra_us']:5.1f}  python floats {row['python_floats_extra_us']:5.1f}"
            )

    def paired(rows: list, name: str, fns: dict) -> None:
        """``passes`` rows of the two variants' medians, alternated, and their ratio (the first
        over the second)."""
        first, second = fns
        for _ in range(passes):
            m = _medians_us(fns, repeats)
            row = {"case": name, **{f"{k}_us": v for k, v in m.items()}}
            row["ratio"] = m[first] / m[second]
            rows.append(row)
            print(
                f"{name:32s} {first} {m[first]:6.1f} us  {second} {m[second]:6.1f} us  "
                f"ratio {row['ratio']:.3f}"
            )

    wrappers: list = []

    def compare(name: str, fn) -> None:  # type: ignore[no-untyped-def]
        paired(wrappers, name, {"python_floats": fn, "numpy": _with_small(fn, 0)})

    for size in (29,) if args.quick else (29, 39):
        rest_pos, obj, pairs, _ = ct.make_scene("rope", size, 1.10)
        c = dj.NewController(
            obj, pairs, obstacles=plane, settings=ConstraintSettings(gamma_s=1.10), backend="jax"
        )
        for stretched in (False, True):
            s = ct.state_for(rest_pos, obj.grasp, stretched, 1.10)
            d = ct.desired_for(s)
            w = np.ones(size)
            label = f"NewController rope {size} {'stretched' if stretched else 'slack'}"
            compare(label, lambda c=c, s=s, d=d, w=w: c(s, d, w)[0])

    obj, state, params, *_ = make_case("rope", 39, 2, np.dtype(np.float32))
    tw_np = (0.1 * np.random.default_rng(1).standard_normal((2, 6))).astype(np.float32)
    tw = jnp.asarray(tw_np)
    compare("predict rope 39, JAX twist", lambda: dj.predict(params, obj, state, tw))
    compare("predict rope 39, NumPy twist", lambda: dj.predict(params, obj, state, tw_np))

    state_create: list = []
    rng = np.random.default_rng(2)
    rot = np.stack([np.eye(3), np.eye(3)])
    for label, num_p in (("rope 29", 29), ("cloth 20 x 20", 400), ("cloth 30 x 50", 1500)):
        pts, pos = rng.normal(size=(num_p, 3)), rng.normal(size=(2, 3))
        fns = {
            "now": lambda pts=pts, pos=pos: dj.ObjectState.create(pts, pos, rot),
            "before": lambda pts=pts, pos=pos: _create_before(pts, pos, rot),
        }
        paired(state_create, f"ObjectState.create {label}", fns)

    _timing.write_json(
        args.out,
        {
            "benchmark": "checks_overhead",
            "machine": _timing.machine(),
            "small_finite": _checks.SMALL_FINITE,
            "repeats": repeats,
            "sizes": sizes,
            "wrappers": wrappers,
            "state_create": state_create,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
