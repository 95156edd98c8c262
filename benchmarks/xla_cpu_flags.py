"""XLA's CPU options side by side: compile and run time, XLA's defaults against alternatives.

XLA's defaults; ``--xla_cpu_use_fusion_emitters=false`` (XLA's classic fusion emitters);
``--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED`` (XLA's scheduler that orders
the operations for memory instead of for running independent ones concurrently); and
``--xla_cpu_experimental_ynn_fusion_type=`` (no YNNPACK library fusions: XLA's own loops for
the reductions and dots that it would otherwise hand to YNNPACK), in one run.

    python benchmarks/xla_cpu_flags.py --out FILE.json [--quick] [--rounds 2] [--configs ...]

XLA reads its flags once per process, so every configuration runs in a child process of its own
(this script with ``--child``), and the configurations alternate (A B, B A, ...) over ``rounds``
rounds so that the drift of a shared machine hits both alike. Each child times, from the settled
start of the task scenes:

* the horizon controller's replanning call (:class:`~dirigid_jax.horizon.HorizonController`,
  default settings): the first call (tracing and compiling included) and the median of 10 more
  (since stop 35 that call is compiled without YNNPACK fusions on the CPU in every setting, by
  its own compile option, ``dirigid_jax._compile.CPU_COMPILE_OPTIONS``; since then the new
  controller on objects of 1 000 points or more runs its search so too);
* the new controller in the closed loop (:func:`~dirigid_jax.loop.paper_controller`): likewise;
* batched scoring (:func:`dirigid_jax.scoring.score`, rope 39 with a table below it, float32,
  2^16 candidates in chunks of 8192): candidates per second;
* the new controller's call on ``controller_time.py``'s synthetic states (rope 29, cloth 30 x 50,
  stretching inactive, the table plane below): the bare jitted call, median.

The JSON gives every child's figures, the median per configuration, and the ratios of each
alternative over the defaults (below 1: the alternative takes less time, or, for candidates
per second, scores fewer). CPU only: on a GPU these flags do not apply.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

CONFIGS = {
    "default": "",
    "classic_emitters": "--xla_cpu_use_fusion_emitters=false",
    "memory_scheduler": "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED",
    "no_ynn_fusions": "--xla_cpu_experimental_ynn_fusion_type=",
}
SCENES = ("rope-matching-zig-path", "cloth-covering-two-cylinders")


def _timed_calls(fn: Any, repeats: int) -> dict[str, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"first_call_s": first, "ms_per_call_median": float(np.median(times) * 1e3)}


def child(scenes: list[str]) -> dict[str, Any]:
    """The figures of one configuration (this process's XLA_FLAGS)."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import _timing
    import scoring as scoring_bench

    from dirigid_jax.experiments.paper_tasks import paper_task
    from dirigid_jax.horizon import HorizonController, HorizonSettings
    from dirigid_jax.loop import paper_controller
    from dirigid_jax.scoring import score
    from dirigid_jax.sim import make_scene

    out: dict[str, Any] = {"xla_flags": os.environ.get("XLA_FLAGS", ""), "scenes": {}}
    for name in scenes:
        scene = make_scene(name)
        task = paper_task(scene)
        obs = scene.reset()
        state = scene.object_state(obs)
        desired, weights = task.desired_motion(obs.points)
        new = paper_controller("new", scene)
        horizon = HorizonController(new.controller, task, HorizonSettings())  # type: ignore[attr-defined]
        out["scenes"][name] = {
            "horizon": _timed_calls(lambda: horizon(state, desired, weights, obs), 10),
            "new_controller": _timed_calls(lambda: new(state, desired, weights, obs), 10),
        }
    _, _, _, problem, _ = scoring_bench.case("rope", np.dtype(np.float32), True)
    cands = jnp.asarray(0.15 * np.random.default_rng(1).standard_normal((1 << 16, 2, 6)), "float32")
    t0 = time.perf_counter()
    jax.block_until_ready(score(problem, cands, chunk=8192))
    first = time.perf_counter() - t0
    t = _timing.median_seconds(lambda: score(problem, cands, chunk=8192), 7)
    out["scoring_rope39_table_float32"] = {"first_call_s": first, "candidates_per_s": (1 << 16) / t}
    out["controller_call_ms"] = _synthetic_controller_ms()
    return out


def _synthetic_controller_ms() -> dict[str, float]:
    """The new controller's bare jitted call on controller_time.py's slack synthetic states."""
    import _timing
    import controller_time as ct
    import jax
    import jax.numpy as jnp

    from dirigid_jax import controllers as ctl
    from dirigid_jax import obstacles as ob
    from dirigid_jax.constraints import ConstraintSettings

    table = (ob.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),)
    out = {}
    for label, kind, size, gamma_s in (
        ("rope29", "rope", 29, 1.10),
        ("cloth30x50", "cloth", (30, 50), 1.1667),
    ):
        rest_pos, obj, pairs, _ = ct.make_scene(kind, size, gamma_s)
        c = ctl.NewController(
            obj, pairs, obstacles=table, settings=ConstraintSettings(gamma_s=gamma_s), backend="jax"
        )
        state = ct.state_for(rest_pos, obj.grasp, False, gamma_s)
        d = jnp.asarray(ct.desired_for(state))
        w = jnp.ones(state.points.shape[0], d.dtype)
        z = jnp.zeros(6 * obj.num_grippers, d.dtype)
        jax.block_until_ready(ctl.new_control(c.spec, state, d, w, z))
        reps = 61 if kind == "rope" else 21
        t = _timing.median_seconds(
            lambda: ctl.new_control(c.spec, state, d, w, z)[0], reps, warmup=2
        )
        out[label] = t * 1e3
    return out


def _leaves(d: dict[str, Any], prefix: str = "") -> dict[str, float]:
    flat: dict[str, float] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            flat.update(_leaves(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float)):
            flat[f"{prefix}{k}"] = float(v)
    return flat


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="one round, the rope scene only")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds (default 2)")
    ap.add_argument(
        "--configs",
        nargs="+",
        choices=list(CONFIGS),
        default=list(CONFIGS),
        metavar="NAME",
        help=f"the configurations to run (default: all of {', '.join(CONFIGS)}; "
        "'default' is always included)",
    )
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        Path(args.out).write_text(json.dumps(child(args.scenes)))
        return 0
    if args.rounds < 1:
        ap.error("--rounds: expected an integer >= 1")
    import _timing

    rounds = 1 if args.quick else args.rounds
    scenes = SCENES[:1] if args.quick else SCENES
    configs = {k: v for k, v in CONFIGS.items() if k == "default" or k in args.configs}
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in configs}
    order = list(configs)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for label in order if r % 2 == 0 else order[::-1]:
                path = os.path.join(tmp, f"{label}-{r}.json")
                flags = f"{os.environ.get('XLA_FLAGS', '')} {configs[label]}".strip()
                env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
                cmd = [sys.executable, __file__, "--child", "--out", path, "--scenes", *scenes]
                subprocess.run(cmd, env=env, check=True)
                runs[label].append(json.loads(Path(path).read_text()))
                print(f"round {r + 1}/{rounds} {label}: done", flush=True)
    medians = {
        label: {k: float(np.median([_leaves(run)[k] for run in rs])) for k in _leaves(rs[0])}
        for label, rs in runs.items()
    }
    ratios = {
        label: {
            k: medians[label][k] / medians["default"][k]
            for k in medians["default"]
            if medians["default"][k] > 0
        }
        for label in configs
        if label != "default"
    }
    for label, rs in ratios.items():
        for k, v in rs.items():
            print(f"{k}: {label} / default = {v:.2f}")
    payload = {
        "machine": _timing.machine(),
        "configs": configs,
        "rounds": rounds,
        "runs": runs,
        "medians": medians,
        "ratios_over_default": ratios,
    }
    _timing.write_json(args.out, payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
