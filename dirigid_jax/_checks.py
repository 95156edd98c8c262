"""Validation at the Python boundary: clear ``ValueError`` messages naming the argument.

Shapes are static and always checked, also under ``jit``. Values (finite, ranges, rotations) are
checked only when the argument is concrete: inside a traced function they cannot be inspected
without a host round trip, so the public entry points check them before entering ``jit``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from dirigid_jax._pytree import is_concrete

# A rotation matrix read from a simulator or a file carries rounding of about 1e-7 in float32;
# accept deviations from orthonormality up to this much.
ROTATION_TOLERANCE = 1e-4

Dim = int | str


def _fmt(spec: Sequence[Dim], dims: dict[str, int]) -> str:
    parts = [str(s) if isinstance(s, int) else s for s in spec]
    sym = "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"
    if all(isinstance(s, int) or s in dims for s in spec):
        vals = [s if isinstance(s, int) else dims[s] for s in spec]
        if any(isinstance(s, str) for s in spec):
            sym += " = " + str(tuple(vals))
    return sym


def array(
    name: str,
    x: Any,
    spec: Sequence[Dim],
    dims: dict[str, int] | None = None,
    *,
    dtype: Any = None,
    finite: bool = True,
) -> jnp.ndarray:
    """Convert ``x`` to a JAX array and check its shape against ``spec``.

    ``spec`` holds ints (fixed sizes) and names (sizes bound on first use in ``dims`` and then
    required to agree across arguments).
    """
    if x is None:
        raise ValueError(f"{name}: expected an array of shape {_fmt(spec, dims or {})}, got None")
    if dims is None:
        dims = {}
    if not hasattr(x, "shape"):
        try:
            x = np.asarray(x)
        except Exception as err:  # pragma: no cover - exotic inputs
            raise ValueError(f"{name}: expected an array, got {type(x).__name__}") from err
    shape = tuple(x.shape)
    if len(shape) != len(spec):
        raise ValueError(
            f"{name}: expected shape {_fmt(spec, dims)} ({len(spec)} dims), got {shape}"
        )
    for size, s in zip(shape, spec, strict=True):
        if isinstance(s, int):
            if size != s:
                raise ValueError(f"{name}: expected shape {_fmt(spec, dims)}, got {shape}")
        elif s in dims:
            if size != dims[s]:
                raise ValueError(
                    f"{name}: expected shape {_fmt(spec, dims)} ({s} = {dims[s]} from an earlier "
                    f"argument), got {shape}"
                )
        else:
            dims[s] = size
    if any(isinstance(s, str) and dims[s] == 0 for s in spec):
        raise ValueError(
            f"{name}: expected a non-empty array of shape {_fmt(spec, dims)}, got {shape}"
        )
    if dtype is None:
        if isinstance(x, np.ndarray) and not np.issubdtype(x.dtype, np.floating):
            x = x.astype(float)
        out = jnp.asarray(x)
        if not jnp.issubdtype(out.dtype, jnp.floating):
            out = out.astype(float)
    else:
        out = jnp.asarray(x, dtype=dtype)
    if finite and is_concrete(x) and jnp.issubdtype(out.dtype, jnp.floating):
        # NumPy on the concrete value: never staged into a surrounding trace.
        ok = np.all(np.isfinite(np.asarray(x, dtype=float)))
        if not bool(ok):
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
    return out


def scalar(name: str, x: Any, *, minimum: float | None = 0.0, strict: bool = False) -> jnp.ndarray:
    """A float scalar, checked to be finite and >= ``minimum`` (> when ``strict``) if concrete."""
    out = jnp.asarray(x)
    if out.shape != ():
        raise ValueError(f"{name}: expected a scalar, got shape {out.shape}")
    if not jnp.issubdtype(out.dtype, jnp.floating):
        out = out.astype(float)
    if is_concrete(x):
        v = float(np.asarray(x, dtype=float))
        if not np.isfinite(v):
            raise ValueError(f"{name}: expected a finite number, got {v}")
        if minimum is not None:
            if strict and not v > minimum:
                raise ValueError(f"{name}: expected a number > {minimum}, got {v}")
            if not strict and not v >= minimum:
                raise ValueError(f"{name}: expected a number >= {minimum}, got {v}")
    return out


def rotations(name: str, rot: jnp.ndarray) -> None:
    """Check that every (3, 3) block of ``rot`` is a proper rotation (if concrete)."""
    if not is_concrete(rot):
        return
    r = np.asarray(rot, dtype=float)
    eye = np.eye(3)
    err = np.abs(np.einsum("...ji,...jk->...ik", r, r) - eye).max(axis=(-2, -1))
    det = np.linalg.det(r)
    bad = np.flatnonzero((err > ROTATION_TOLERANCE) | (np.abs(det - 1.0) > ROTATION_TOLERANCE))
    if bad.size:
        raise ValueError(
            f"{name}: expected rotation matrices (R^T R = I, det R = +1 within "
            f"{ROTATION_TOLERANCE}); entry {int(bad[0])} is not one"
        )


def grasp(name: str, x: Any, dims: dict[str, int]) -> jnp.ndarray:
    """A (G, P) boolean grasp matrix in which every gripper holds at least one point."""
    g = array(name, x, ("G", "P"), dims, finite=False)
    if is_concrete(x):
        gb = np.asarray(x)
        if gb.dtype != bool and not np.all((gb == 0) | (gb == 1)):
            raise ValueError(f"{name}: expected a boolean (G, P) matrix, got values other than 0/1")
        held = np.asarray(gb, dtype=bool).sum(axis=1)
        empty = np.flatnonzero(held == 0)
        if empty.size:
            raise ValueError(f"{name}: gripper {int(empty[0])} holds no point (row of all False)")
    return g.astype(bool)


def rest_distances(name: str, x: Any, dims: dict[str, int]) -> jnp.ndarray:
    """A (P, P) symmetric matrix of non-negative, finite rest distances with zero diagonal."""
    r = array(name, x, ("P", "P"), dims)
    if is_concrete(x):
        rn = np.asarray(r)
        if np.any(rn < 0):
            raise ValueError(f"{name}: expected non-negative distances")
        if np.any(np.abs(np.diag(rn)) > 0):
            raise ValueError(f"{name}: expected a zero diagonal")
    return r


def setting(
    name: str, value: Any, minimum: float, *, strict: bool = False, below: float | None = None
) -> float:
    """A static float setting: finite, >= minimum (> when ``strict``), < ``below`` if given."""
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a number, got {value!r}") from err
    ok = np.isfinite(v) and (v > minimum if strict else v >= minimum)
    if below is not None:
        ok = ok and v < below
    if not ok:
        rng = f"{'>' if strict else '>='} {minimum}" + (
            f" and < {below}" if below is not None else ""
        )
        raise ValueError(f"{name}: expected a finite number {rng}, got {value}")
    return v
