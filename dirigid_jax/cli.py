"""The ``dirigid`` command: run the paper's experiments, write the report, run the demo.

dirigid experiment NAME --out DIR [--quick] [--arms] [--params FILE]
dirigid experiment all --out DIR [--quick]
dirigid fit LOGS... --model new|benchmark --out FILE.json [--holdout LOG...]
dirigid report DIR [--out FILE]
dirigid demo [--out DIR]
dirigid list
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

__all__ = ["main"]

DESCRIPTIONS = {
    "accuracy-rope": "model accuracy on a rope: pull, turn, pull back (Fig. 4)",
    "accuracy-cloth": "model accuracy on a cloth: pull, turn, pull back (Fig. 5)",
    "stretch-rope": "stretching avoidance, rope wrapping a cylinder (Fig. 7a)",
    "stretch-cloth": "stretching avoidance, cloth passing a pole, s_s = 0.4/0.6/0.8 (Fig. 7b)",
    "task-rope-zig": "task performance, rope matching a zig path (Fig. 9)",
    "task-cloth-two-cylinders": "task performance, cloth covering two cylinders (Fig. 8)",
    "timing": "controller and model time vs the simulator (Tables I and II)",
    "fit-rope": "fit both models' parameters on rope logs, judge on held-out motions",
    "fit-cloth": "fit both models' parameters on cloth logs, judge on held-out motions",
    "online-fitting": "the new controller refitting its model online vs fixed parameters",
}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="dirigid",
        description="Directional-rigidity models and controllers for rope and cloth: the paper's "
        "experiments on MuJoCo ground truth.",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    ex = sub.add_parser(
        "experiment",
        help="run one of the paper's experiments (or 'all')",
        description="Run an experiment and write DIR/NAME.json, PNG plots and one "
        "DIR/NAME-CONTROLLER.npz log per closed-loop run. Experiments: "
        + "; ".join(f"{k}: {v}" for k, v in DESCRIPTIONS.items()),
    )
    ex.add_argument("name", metavar="NAME", help="an experiment name (see `dirigid list`) or 'all'")
    ex.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    ex.add_argument(
        "--quick", action="store_true", help="short runs, 15 x 25 cloths (a smoke test)"
    )
    ex.add_argument("--arms", action="store_true", help="iiwa arms instead of free grippers")
    ex.add_argument("--params", metavar="FILE", help="model parameters from `dirigid fit`")
    ex.add_argument("--no-progress", action="store_true", help="no progress bars")
    ft = sub.add_parser(
        "fit",
        help="fit model parameters to logged trajectories",
        description="Fit k_g, k_D, k_r (--model new) or k_trans, k_rot (--model benchmark) to "
        "the point velocities of .npz logs (from `dirigid experiment`), by L-BFGS or Adam on "
        "log-parameters. Writes FILE.json (parameters, RMS before and after on the training and "
        "held-out logs, the loss curve) and FILE.png (the loss curve); "
        "`dirigid experiment NAME --params FILE.json` runs with the fitted parameters.",
    )
    ft.add_argument("logs", nargs="+", metavar="LOGS", help=".npz logs to fit on")
    ft.add_argument("--model", required=True, choices=("new", "benchmark"), help="which model")
    ft.add_argument("--out", required=True, metavar="FILE", help="output .json (and .png)")
    ft.add_argument(
        "--holdout",
        nargs="+",
        default=[],
        metavar="LOG",
        help="logs to judge on, not fit on (may repeat names given in LOGS)",
    )
    ft.add_argument("--steps", type=int, default=100, help="optimiser steps (default 100)")
    ft.add_argument(
        "--optimizer", choices=("lbfgs", "adam"), default="lbfgs", help="default: lbfgs"
    )
    ft.add_argument("--init", metavar="FILE", help="start from these parameters (JSON)")
    ft.add_argument("--no-progress", action="store_true", help="no progress bar")
    rp = sub.add_parser(
        "report",
        help="write RESULTS.md from an output folder",
        description="Write RESULTS.md: the figures beside the paper's and a "
        "verdict per claim, from the JSON files in DIR.",
    )
    rp.add_argument("dir", metavar="DIR", help="the folder `dirigid experiment` wrote into")
    rp.add_argument("--out", metavar="FILE", help="where to write (default DIR/RESULTS.md)")
    dm = sub.add_parser(
        "demo",
        help="the short demo (models, then a closed-loop rope)",
        description="Predict rope and cloth motion with both models, then run the "
        "new controller on the rope-wrapping-cylinder scene for a few seconds.",
    )
    dm.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    sub.add_parser("list", help="list the experiments")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "list":
        try:
            for k, v in DESCRIPTIONS.items():
                print(f"{k:26s} {v}")
            sys.stdout.flush()
        except BrokenPipeError:  # `dirigid list | head`: the reader left, no traceback
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must precede `import mujoco`
    import jax

    jax.config.update("jax_enable_x64", True)  # an entry point, not an import side effect
    try:
        if args.command == "experiment":
            from dirigid_jax.experiments import EXPERIMENTS, run_experiment

            names = EXPERIMENTS if args.name == "all" else (args.name,)
            if args.name != "all" and args.name not in EXPERIMENTS:
                raise ValueError(
                    f"NAME: expected one of {', '.join(EXPERIMENTS)} or 'all', got {args.name!r}"
                )
            for name in names:
                t0 = time.perf_counter()
                run_experiment(
                    name,
                    args.out,
                    quick=args.quick,
                    arms=args.arms,
                    params=args.params,
                    progress=not args.no_progress,
                )
                print(f"{name}: done in {time.perf_counter() - t0:.0f} s -> {args.out}/{name}.json")
            return 0
        if args.command == "fit":
            from dirigid_jax.experiments.fitting import fit_command

            for label, paths in (("LOGS", args.logs), ("--holdout", args.holdout)):
                for p in paths:
                    if not Path(p).is_file():
                        raise ValueError(f"{label}: no log file at {p}")
            r = fit_command(
                args.logs + [h for h in args.holdout if h not in args.logs],
                args.holdout,
                args.model,
                args.out,
                args.steps,
                args.optimizer,
                args.init,
                not args.no_progress,
            )
            print(
                f"{args.model}: {r['params']}; training RMS {r['train_rms_before']:.4g} -> "
                f"{r['train_rms_after']:.4g} m/s"
            )
            for name, h in r["heldout"].items():
                print(f"  held out {name}: {h['rms_before']:.4g} -> {h['rms_after']:.4g} m/s")
            print(f"wrote {args.out}")
            return 0
        if args.command == "report":
            from dirigid_jax.experiments.report import write_report

            print(f"wrote {write_report(args.dir, args.out)}")
            return 0
        if args.command == "demo":
            from dirigid_jax import demo

            return demo.main(["--out", args.out])
    except ValueError as err:
        print(f"dirigid: error: {err}", file=sys.stderr)
        return 2
    return 1  # pragma: no cover - argparse rejects unknown commands


if __name__ == "__main__":
    raise SystemExit(main())
