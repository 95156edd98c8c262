"""Ground-truth cost: median ms per 0.01 s control step (= one prediction of the truth) per scene.

    python benchmarks/sim_step.py --out FILE.json [--quick] [--mjx-batch 4096]

Every scene, free grippers and iiwa-style arms, C MuJoCo with elastic flexes (the 0.3 x 0.5 m
cloths at the paper's 30 x 50), each at rest (zero twist: a hanging cloth) and moving (a gentle
twist), and beside each scene that touches a table through vertex spheres the same scene
touching it through the flex's elements (``SceneConfig.vertex_contact``). The cases are timed in ``--rounds`` round-robin passes (every case once per pass, each
from its settled start), and the JSON gives the median over the passes of each pass's median,
with every pass's figure beside it: one pass catches the shared machine's slow moments. With
``--mjx-batch N`` also the MJX capsule-chain rope (29 links): N copies stepped
together, against C MuJoCo stepping the same chain one copy at a time. The paper's Bullet
figures (0.686 ms rope, 19.29 ms cloth of 1500 nodes) sit alongside, with our ratio to them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

from dirigid_jax.sim import SCENE_NAMES, Scene, scene_config

PAPER_BULLET_MS = {"rope": 0.686, "cloth_1500_nodes": 19.29}


ELEMENTS = "table touched by the flex's elements"


def _scene(name: str, arms: bool, variant: str) -> Scene:
    cfg = scene_config(name, arms, 1.0)
    if variant == ELEMENTS:
        cfg = dataclasses.replace(cfg, vertex_contact=())
    return Scene(cfg)


def _median_ms(scene, twist_fn, steps: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for k in range(steps):
        t = twist_fn(k)
        t0 = time.perf_counter()
        scene.step(t)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def time_scene(scene, steps: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Median ms per control step of one pass: at rest (zero twist), then moving (a gentle one)."""
    g = scene.num_grippers

    def gentle(k: int) -> np.ndarray:
        t = np.zeros((g, 6))
        t[:, 1] = 0.1 * np.cos(0.02 * k)
        t[:, 5] = 0.2 * np.sin(0.01 * k)
        return t

    scene.reset()
    still = _median_ms(scene, lambda k: np.zeros((g, 6)), steps)
    scene.reset()
    moving = _median_ms(scene, gentle, steps)
    return still, moving


def case_row(name: str, arms: bool, scene, rest: list, moving: list) -> dict:  # type: ignore[no-untyped-def]
    bullet = PAPER_BULLET_MS["rope"] if scene.is_rope else PAPER_BULLET_MS["cloth_1500_nodes"]
    move = float(np.median(moving))
    return {
        "scene": name,
        "arms": arms,
        "points": scene.num_points,
        "physics_steps_per_control_step": scene.substeps,
        "ms_per_control_step_at_rest": float(np.median(rest)),
        "ms_per_control_step_moving": move,
        "at_rest_per_pass": rest,
        "moving_per_pass": moving,
        "paper_bullet_ms": bullet,
        "ratio_to_bullet_moving": move / bullet,
    }


def time_mjx(batch: int, steps: int) -> dict:
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
    import jax
    import mujoco

    from dirigid_jax.sim import mjx_rope

    m = mjx_rope.capsule_rope_model(29)
    d = mujoco.MjData(m)
    t0 = time.perf_counter()
    for _ in range(500):
        mujoco.mj_step(m, d)
    c_ms = (time.perf_counter() - t0) / 500 * 1e3
    with jax.numpy_rank_promotion("allow"):
        run, d0 = mjx_rope.mjx_batched_stepper(m, batch, steps)
        t0 = time.perf_counter()
        out = run(d0)
        jax.block_until_ready(out.qpos)
        compile_s = time.perf_counter() - t0
        t_run = _timing.median_seconds(lambda: run(d0).qpos, 3, warmup=0)
    per_step = t_run / steps
    return {
        "model": "capsule-chain rope, 29 links, ball joints",
        "batch": batch,
        "mjx_ms_per_batched_step": per_step * 1e3,
        "mjx_us_per_copy_step": per_step / batch * 1e6,
        "c_mujoco_ms_per_step": c_ms,
        "speedup_vs_c_serial": (c_ms * 1e-3 * batch) / per_step,
        "compile_s": compile_s,
        "backend": jax.default_backend(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument(
        "--quick", action="store_true", help="20 steps per case and one pass (smoke run)"
    )
    ap.add_argument(
        "--mjx-batch", type=int, default=0, help="also the MJX rope, N copies stepped together"
    )
    ap.add_argument("--rounds", type=int, default=3, help="round-robin passes (default 3)")
    ap.add_argument("--no-flex", action="store_true", help="skip the flex scenes (MJX only)")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"argument --rounds: expected at least 1 pass, got {args.rounds}")
    steps = 20 if args.quick else 100
    rounds = 1 if args.quick else args.rounds
    cases = []
    if not args.no_flex:
        keys = [(name, arms, "") for name in SCENE_NAMES for arms in (False, True)]
        # Beside each scene that touches a face through vertex spheres, the same scene touching
        # it through the flex's elements (MuJoCo's own contacts, duplicates included).
        keys += [
            (name, arms, ELEMENTS)
            for name in SCENE_NAMES
            if scene_config(name, False, 1.0).vertex_contact
            for arms in (False, True)
        ]
        scenes = {k: _scene(*k) for k in keys}
        rest: dict = {k: [] for k in keys}
        moving: dict = {k: [] for k in keys}
        for r in range(rounds):
            for k in keys:
                a, b = time_scene(scenes[k], steps)
                rest[k].append(a)
                moving[k].append(b)
            print(f"pass {r + 1} of {rounds} done", flush=True)
        for k in keys:
            row = case_row(k[0], k[1], scenes[k], rest[k], moving[k])
            if k[2]:
                row["variant"] = k[2]
            cases.append(row)
            label = f"{k[0]} [{k[2]}]" if k[2] else k[0]
            print(
                f"{label:30s} arms={k[1]!s:5s} P={row['points']:4d} "
                f"at rest {row['ms_per_control_step_at_rest']:7.2f} ms, moving "
                f"{row['ms_per_control_step_moving']:7.2f} ms / control step "
                f"(passes {' '.join(f'{x:.2f}' for x in moving[k])}; "
                f"{row['ratio_to_bullet_moving']:.2f}x the paper's Bullet)",
                flush=True,
            )
    payload = {
        "benchmark": "sim_step",
        "machine": _timing.machine(),
        "cases": cases,
        "paper_bullet_ms": PAPER_BULLET_MS,
    }
    if args.mjx_batch:
        payload["mjx"] = time_mjx(args.mjx_batch, 50)
        print(payload["mjx"])
    _timing.write_json(args.out, payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
