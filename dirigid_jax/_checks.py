"""Validation at the Python boundary: clear ``ValueError`` messages naming the argument.

Policy (documented in ``docs/conventions.md``):

* Shapes are static and always checked, also under ``jit`` and ``vmap``.
* Values (finite, ranges, rotations, symmetry) are checked when the argument is *concrete*: a
  NumPy/Python value or a JAX array outside any trace. Inside ``jit``/``vmap``/``grad`` the value
  checks step aside (a tracer cannot be inspected without a host round trip); the public entry
  points check before they enter their jitted core.
* Nothing here ever runs an eager JAX operation on a host value: checks use NumPy, so the
  validated call path costs microseconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dirigid_jax._pytree import is_concrete

__all__ = [
    "ROTATION_TOLERANCE",
    "SMALL_FINITE",
    "SYMMETRY_TOLERANCE",
    "all_finite",
    "any_negative",
    "array",
    "as_jax",
    "boolean",
    "grasp",
    "integer_setting",
    "rest_distances",
    "rotations",
    "scalar",
    "setting",
    "unit_vector",
]

# A rotation matrix read from a simulator or a file carries rounding of about 1e-7 in float32;
# accept deviations from orthonormality up to this much.
ROTATION_TOLERANCE = 1e-4
# Rest distances must be symmetric to this relative tolerance (float32 rounding is ~1e-7).
SYMMETRY_TOLERANCE = 1e-6

Dim = int | str

# Arrays of up to this many values are checked for NaN/inf through Python floats, larger ones by
# NumPy. On the CPU a small jitted call runs on the calling thread, and one NumPy ufunc dispatch
# just before it cost the next call of a rope controller 34-40 us, against 5-17 us for Python
# floats of 12-87 values; the two cross between 300 and 600 values (benchmarks/checks_overhead.py).
SMALL_FINITE = 256


def all_finite(a: np.ndarray) -> bool:
    """``np.isfinite(a).all()`` for a NumPy array; through Python floats up to
    :data:`SMALL_FINITE` values (see there)."""
    if a.size <= SMALL_FINITE:
        return all(map(math.isfinite, a.ravel().tolist()))
    return bool(np.isfinite(a).all())


# The identity, compiled: host arrays handed to it come back as JAX arrays (the dtype canonicalised
# as by jnp.asarray). One call for three arrays cost 16-30 us on the project's CPU (jax 0.10),
# where jnp.asarray cost 40-90 us per array (ObjectState.create: benchmarks/checks_overhead.py,
# ``state_create``).
_identity = jax.jit(lambda *xs: xs)


def as_jax(*xs: Any) -> tuple[Any, ...]:
    """``jnp.asarray`` of each argument: JAX arrays (tracers included) as they are, the others
    (NumPy arrays) moved to the default device together by one compiled identity call."""
    host = [k for k, x in enumerate(xs) if not isinstance(x, jax.Array)]
    if not host:
        return xs
    moved = _identity(*(xs[k] for k in host))
    out = list(xs)
    for k, m in zip(host, moved, strict=True):
        out[k] = m
    return tuple(out)


def any_negative(a: np.ndarray) -> bool:
    """``np.any(a < 0)`` for a finite NumPy array (check :func:`all_finite` first), through
    Python floats up to :data:`SMALL_FINITE` values as there."""
    if a.size == 0:
        return False
    if a.size <= SMALL_FINITE:
        return min(a.ravel().tolist()) < 0
    return bool(np.any(a < 0))


def _fmt(spec: Sequence[Dim], dims: dict[str, Any]) -> str:
    parts = [str(s) if isinstance(s, int) else s for s in spec]
    sym = "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"
    if all(isinstance(s, int) or s in dims for s in spec):
        vals = [s if isinstance(s, int) else dims[s] for s in spec]
        if any(isinstance(s, str) for s in spec):
            sym += " = " + str(tuple(vals))
    return sym


def _host(x: Any) -> np.ndarray | None:
    """The value of ``x`` as NumPy if it is concrete, else None (tracers)."""
    if not is_concrete(x):
        return None
    return np.asarray(x)


def array(
    name: str,
    x: Any,
    spec: Sequence[Dim],
    dims: dict[str, int] | None = None,
    *,
    finite: bool = True,
    values: bool = True,
    convert: bool = True,
) -> Any:
    """Check the shape of ``x`` against ``spec`` and (if concrete) that it is finite.

    ``spec`` holds ints (fixed sizes) and names (sizes bound on first use in ``dims`` and then
    required to agree across arguments). Returns a JAX array (or, with ``convert=False``, the
    input as NumPy/JAX without copying). Integer and boolean input becomes floating point.
    ``values=False`` skips the value checks (shape only).
    """
    if dims is None:
        dims = {}
    elif (
        type(x) is np.ndarray
        and x.dtype.kind == "f"
        and len(x.shape) == len(spec)
        and all(
            n == (s if isinstance(s, int) else dims.get(s, -1)) and (isinstance(s, int) or n > 0)
            for n, s in zip(x.shape, spec, strict=True)
        )
    ):
        # The common case -- a float NumPy array whose every size is fixed or already bound --
        # takes the same checks without the bookkeeping below.
        if finite and values and not all_finite(x):
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
        return jnp.asarray(x) if convert else x
    # Which argument bound each symbolic size (named in mismatch messages).
    sources: dict[str, str] = dims.setdefault("@sources", {})  # type: ignore[arg-type, assignment]
    if x is None:
        raise ValueError(f"{name}: expected an array of shape {_fmt(spec, dims)}, got None")
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        try:
            x = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(
                f"{name}: expected a numeric array of shape {_fmt(spec, dims)}, "
                f"got {type(x).__name__}"
            ) from None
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
                src = sources.get(s, "an earlier argument")
                raise ValueError(
                    f"{name}: expected shape {_fmt(spec, dims)} ({s} = {dims[s]} from {src}), "
                    f"got {shape}"
                )
        else:
            dims[s] = size
            sources[s] = name
    if any(isinstance(s, str) and dims[s] == 0 for s in spec):
        raise ValueError(
            f"{name}: expected a non-empty array of shape {_fmt(spec, dims)}, got {shape}"
        )
    kind = np.dtype(x.dtype).kind
    if kind not in "fiub":
        raise ValueError(f"{name}: expected a real numeric array, got dtype {x.dtype}")
    if kind != "f":
        x = x.astype(float) if isinstance(x, np.ndarray) else jnp.asarray(x, dtype=float)
    if finite and values:
        host = _host(x)
        if host is not None and not all_finite(host):
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
    return jnp.asarray(x) if convert else x


def scalar(
    name: str,
    x: Any,
    *,
    minimum: float | None = 0.0,
    strict: bool = False,
    convert: bool = True,
) -> Any:
    """A real scalar, checked (if concrete) to be finite and >= ``minimum`` (> when ``strict``)."""
    if x is None or isinstance(x, (str, bytes, bool)):
        raise ValueError(f"{name}: expected a number, got {x!r}")
    if not hasattr(x, "shape"):
        try:
            x = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected a number, got {type(x).__name__}") from None
    if tuple(x.shape) != ():
        raise ValueError(f"{name}: expected a scalar, got shape {tuple(x.shape)}")
    if np.dtype(x.dtype).kind not in "fiu":
        raise ValueError(f"{name}: expected a real number, got dtype {x.dtype}")
    host = _host(x)
    if host is not None:
        v = float(host)
        if not np.isfinite(v):
            raise ValueError(f"{name}: expected a finite number, got {v}")
        if minimum is not None:
            if strict and not v > minimum:
                raise ValueError(f"{name}: expected a number > {minimum}, got {v}")
            if not strict and not v >= minimum:
                raise ValueError(f"{name}: expected a number >= {minimum}, got {v}")
    if not convert:
        return x
    out = jnp.asarray(x)
    if not jnp.issubdtype(out.dtype, jnp.floating):
        out = out.astype(float)
    return out


def rotations(name: str, rot: Any) -> None:
    """Check that every (3, 3) block of ``rot`` is a proper rotation (if concrete)."""
    r = _host(rot)
    if r is None:
        return
    if r.size <= SMALL_FINITE:
        # A few grippers' rotations through Python floats (the NumPy path below cost ~20 us).
        bad = [k for k, m in enumerate(r.reshape(-1, 3, 3).tolist()) if not _is_rotation(m)]
        first = bad[0] if bad else None
    else:
        r = r.astype(float)
        eye = np.eye(3)
        with np.errstate(invalid="ignore"):  # NaN entries: rejected below, without a warning
            err = np.abs(np.einsum("...ji,...jk->...ik", r, r) - eye).max(axis=(-2, -1))
            det = np.linalg.det(r)
        ok = (err <= ROTATION_TOLERANCE) & (np.abs(det - 1.0) <= ROTATION_TOLERANCE)
        idx = np.flatnonzero(~np.atleast_1d(ok))
        first = int(idx[0]) if idx.size else None
    if first is not None:
        raise ValueError(
            f"{name}: expected rotation matrices (R^T R = I, det R = +1 within "
            f"{ROTATION_TOLERANCE}); entry {first} is not one"
        )


def _is_rotation(m: list[list[float]]) -> bool:
    """R^T R = I and det R = +1 within :data:`ROTATION_TOLERANCE` for one 3 x 3 nested list
    (False for NaN entries, as the NumPy test)."""
    for i in range(3):
        for k in range(i, 3):
            dot = m[0][i] * m[0][k] + m[1][i] * m[1][k] + m[2][i] * m[2][k]
            if not abs(dot - (1.0 if i == k else 0.0)) <= ROTATION_TOLERANCE:
                return False
    det = (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )
    return abs(det - 1.0) <= ROTATION_TOLERANCE


def grasp(name: str, x: Any, dims: dict[str, int]) -> Any:
    """A (G, P) boolean grasp matrix in which every gripper holds at least one point."""
    if x is None:
        raise ValueError(f"{name}: expected a boolean (G, P) matrix, got None")
    if not hasattr(x, "shape"):
        x = np.asarray(x)
    array(name, x, ("G", "P"), dims, finite=False, convert=False)
    gb = _host(x)
    if gb is not None:
        if gb.dtype != bool and not np.all((gb == 0) | (gb == 1)):
            raise ValueError(f"{name}: expected a boolean (G, P) matrix, got values other than 0/1")
        held = np.asarray(gb, dtype=bool).sum(axis=1)
        empty = np.flatnonzero(held == 0)
        if empty.size:
            raise ValueError(f"{name}: gripper {int(empty[0])} holds no point (row of all False)")
    return jnp.asarray(x).astype(bool)


def rest_distances(name: str, x: Any, dims: dict[str, int]) -> Any:
    """A (P, P) symmetric matrix of finite rest distances: zero diagonal, positive elsewhere."""
    r = array(name, x, ("P", "P"), dims)
    rn = _host(r)
    if rn is not None:
        if np.any(rn < 0):
            raise ValueError(f"{name}: expected non-negative distances")
        if np.any(np.abs(np.diag(rn)) > 0):
            raise ValueError(f"{name}: expected a zero diagonal")
        scale = max(float(np.abs(rn).max()), 1e-300)
        if np.abs(rn - rn.T).max() > SYMMETRY_TOLERANCE * scale:
            raise ValueError(f"{name}: expected a symmetric matrix (rest[i, j] == rest[j, i])")
        off = rn[~np.eye(rn.shape[0], dtype=bool)]
        if off.size and not np.all(off > 0):
            raise ValueError(
                f"{name}: expected positive distances between distinct points (two points "
                "cannot rest at the same place)"
            )
    return r


def setting(
    name: str, value: Any, minimum: float, *, strict: bool = False, below: float | None = None
) -> float:
    """A static float setting: finite, >= minimum (> when ``strict``), < ``below`` if given."""
    if isinstance(value, (bool, str, bytes)) or value is None:
        raise ValueError(f"{name}: expected a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    ok = bool(np.isfinite(v)) and (v > minimum if strict else v >= minimum)
    if below is not None:
        ok = ok and v < below
    if not ok:
        rng = f"{'>' if strict else '>='} {minimum}" + (
            f" and < {below}" if below is not None else ""
        )
        raise ValueError(f"{name}: expected a finite number {rng}, got {value}")
    return v


def integer_setting(name: str, value: Any, minimum: int) -> int:
    """A static integer setting >= ``minimum`` (bools and non-integral floats rejected)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value}")
    return int(value)


def boolean(name: str, value: Any) -> bool:
    """A flag that must be a real ``bool`` (``'no'`` or ``1`` are rejected, not guessed)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: expected True or False, got {value!r}")
    return bool(value)


def unit_vector(name: str, value: Any) -> np.ndarray:
    """A host direction (3,): finite and non-zero, returned normalised (float64)."""
    v = np.asarray(array(name, value, (3,), convert=False), dtype=float)
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError(f"{name}: expected a non-zero 3-vector, got {v.tolist()}")
    return v / n
