"""Per-program XLA compile options on the CPU, with a fallback where a jaxlib rejects them.

XLA's CPU compiler hands reductions and dots to YNNPACK library fusions by default, whose inputs
must be materialised. For the programs that loop over many small evaluations (the horizon
controller's rollouts and their gradients, the new controller's search on large objects) XLA's
own fused loops are faster (``benchmarks/xla_cpu_flags.py``, ``docs/library.md``). The option is
given to those programs' ``jax.jit`` (``compiler_options``), never set as a process flag; the
library sets no XLA flag.

The controllers' calls on small objects (ropes) are a different kind of program: a few hundred
tiny operations (in loops, for the new controller), each far cheaper than handing it to another
thread. XLA's default CPU scheduler orders them so that independent ones run concurrently on
its worker threads, and the hand-offs cost more than the operations; its memory-optimised
scheduler orders them one after the other (:data:`CPU_SEQUENTIAL_OPTIONS`: the same operations
and the same results, fewer hand-offs; ``benchmarks/controller_time.py``).
"""

from __future__ import annotations

import functools
from typing import Any

import jax

__all__ = [
    "CPU_COMPILE_OPTIONS",
    "CPU_SEQUENTIAL_OPTIONS",
    "call_with_cpu_options",
    "cpu_options_apply",
]

CPU_COMPILE_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
CPU_SEQUENTIAL_OPTIONS = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}
_REJECTED: list[bool] = []  # set once if this jaxlib rejects an option (then none is used)


@functools.cache
def _cpu_backend() -> bool:
    """Whether JAX's default backend is the CPU (asked once, at the first call that needs it;
    it cannot change within a process). A controller's call on a rope asks on every call, and
    ``jax.default_backend()`` is a few hundred nanoseconds alone, several times that between
    two compiled calls."""
    return jax.default_backend() == "cpu"


def cpu_options_apply() -> bool:
    """Whether the CPU compile options (:data:`CPU_COMPILE_OPTIONS`,
    :data:`CPU_SEQUENTIAL_OPTIONS`) are used: on the CPU backend, unless this jaxlib has rejected
    one of them."""
    return _cpu_backend() and not _REJECTED


def call_with_cpu_options(with_options: Any, default: Any, *args: Any) -> Any:
    """``with_options(*args)`` (the program jitted with CPU compile options) where
    :func:`cpu_options_apply`, ``default(*args)`` elsewhere and where a jaxlib rejects the
    option ("No such compile option": detected once, then always the default); any other error
    is raised."""
    if not cpu_options_apply():
        return default(*args)
    try:
        return with_options(*args)
    except Exception as e:  # only an unknown option falls back
        if "No such compile option" not in str(e):
            raise
        _REJECTED.append(True)
        return default(*args)
