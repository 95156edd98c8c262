"""Timing helpers shared by the benchmarks: medians of blocked calls after a warm-up."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np


def median_seconds(fn: Callable[[], Any], repeats: int, warmup: int = 3, inner: int = 1) -> float:
    """Median wall time of ``fn()`` (blocked on its output), ``inner`` calls per sample."""
    return float(np.median(sample_seconds(fn, repeats, warmup, inner)))


def sample_seconds(
    fn: Callable[[], Any], repeats: int, warmup: int = 3, inner: int = 1
) -> np.ndarray:
    """Per-call wall times of ``repeats`` samples (each the mean of ``inner`` blocked calls)."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            out = fn()
        jax.block_until_ready(out)
        samples.append((time.perf_counter() - t0) / inner)
    return np.asarray(samples)


def paired_samples(
    fn_a: Callable[[], Any], fn_b: Callable[[], Any], repeats: int, warmup: int = 3, inner: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Per-call wall times of two functions sampled in alternation (A B, B A, ...), every call
    blocked on its own output: a single-call latency comparison that neither side can win by
    queueing asynchronous dispatches, and that machine noise hits on both sides alike."""
    for _ in range(warmup):
        jax.block_until_ready(fn_a())
        jax.block_until_ready(fn_b())

    def one(fn: Callable[[], Any]) -> float:
        t0 = time.perf_counter()
        for _ in range(inner):
            jax.block_until_ready(fn())
        return (time.perf_counter() - t0) / inner

    a, b = [], []
    for k in range(repeats):
        if k % 2:
            b.append(one(fn_b))
            a.append(one(fn_a))
        else:
            a.append(one(fn_a))
            b.append(one(fn_b))
    return np.asarray(a), np.asarray(b)


def round_robin(fns: dict, repeats: int, inner: int = 5) -> dict[Any, np.ndarray]:
    """Per-call wall times of every function, sampled in rotating order, each call blocked."""
    names = list(fns)
    for name in names:
        for _ in range(3):
            jax.block_until_ready(fns[name]())
    out: dict[str, list[float]] = {n: [] for n in names}
    for k in range(repeats):
        order = names[k % len(names) :] + names[: k % len(names)]
        for name in order:
            fn = fns[name]
            t0 = time.perf_counter()
            for _ in range(inner):
                jax.block_until_ready(fn())
            out[name].append((time.perf_counter() - t0) / inner)
    return {n: np.asarray(v) for n, v in out.items()}


def machine() -> dict[str, Any]:
    dev = jax.devices()[0]
    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "processor": platform.processor() or platform.machine(),
    }


def write_json(path: str, payload: dict[str, Any]) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(payload, indent=2))
    print(f"wrote {p}")
