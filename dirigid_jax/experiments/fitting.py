"""Parameter fitting on MuJoCo logs: fit on some motion profiles, judge on others.

``fit-rope`` / ``fit-cloth`` script four motion profiles on the accuracy scenes (the rope of
Fig. 4 with one gripper, the 30 x 50 cloth of Fig. 5 with two):

* ``pull-turn-back`` -- the accuracy experiment's script (pull, turn 180 degrees, pull back);
* ``sweep`` -- lift, sweep sideways, sweep back while turning about the vertical, lower;
* ``wave-a``, ``wave-b`` -- smooth seeded random motions: sums of three sines per axis (linear
  0.04 m/s, angular 0.5 rad/s scale), the gripper kept above its starting height.

Both models are fitted (L-BFGS on log-parameters, :mod:`dirigid_jax.fitting`) on ``sweep``
and ``wave-a`` and judged on the held-out ``wave-b`` and ``pull-turn-back``: RMS of predicted
minus observed point velocity over the free points, before (paper parameters) and after. The
accuracy script is held out rather than fitted on: its 180-degree turn in 0.5 s whips the free
end at metres per second, far from the quasi-static motion the models describe, and would
dominate a squared-error fit. The fitted parameters are written as ``NAME-params-new.json`` and
``NAME-params-benchmark.json``, which ``dirigid experiment ... --params`` loads.

:func:`fit_logs` is the same procedure on any logs (the ``dirigid fit`` command).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dirigid_jax.experiments.accuracy import script as accuracy_script
from dirigid_jax.experiments.common import Output, load_params, plt, scene_for
from dirigid_jax.fitting import FitSettings, fit, merge, params_dict, rms, transitions
from dirigid_jax.logs import Log, load_log
from dirigid_jax.loop import run_scripted
from dirigid_jax.models import DiminishingRigidity, DirectionalRigidity

__all__ = ["HELDOUT", "PROFILES", "TRAIN", "fit_logs", "profile", "run_fitting"]

PROFILES = ("pull-turn-back", "sweep", "wave-a", "wave-b")
TRAIN = ("sweep", "wave-a")
HELDOUT = ("wave-b", "pull-turn-back")
# Duration (s) of the sweep and wave profiles per object; quick runs take a quarter.
DURATION = {"rope": 6.0, "cloth": 3.0}


def paper_params(kind: str, obj_kind: str) -> Any:
    """The parameters the accuracy experiments use (the starting point of a fit)."""
    if kind == "new":
        return DirectionalRigidity(4.0, 10.0, 10.0)
    k = 10.0 if obj_kind == "rope" else 14.0
    return DiminishingRigidity(k, k)


def profile(name: str, obj_kind: str, num_grippers: int, dt: float, quick: bool) -> np.ndarray:
    """The scripted twists (T, G, 6) of one profile (the same for every gripper)."""
    if name == "pull-turn-back":
        return accuracy_script(obj_kind, num_grippers, dt, quick)[0]
    duration = DURATION[obj_kind] * (0.25 if quick else 1.0)
    steps = round(duration / dt)
    t = np.arange(steps) * dt
    tw = np.zeros((steps, 6))
    if name == "sweep":
        q = duration / 6.0
        tw[t < q, 2] = 0.04  # lift
        sel = (t >= q) & (t < 3 * q)
        tw[sel, 1] = 0.05  # sideways
        sel = (t >= 3 * q) & (t < 5 * q)
        tw[sel, 1] = -0.05  # back, turning
        tw[sel, 5] = 0.6
        tw[t >= 5 * q, 2] = -0.03  # lower (ends 1 cm above the start)
    elif name in ("wave-a", "wave-b"):
        rng = np.random.default_rng(1 if name == "wave-a" else 2)
        scale = np.array([0.04, 0.04, 0.02, 0.3, 0.3, 0.5])
        for axis in range(6):
            freq = rng.uniform(0.15, 0.6, 3)
            phase = rng.uniform(0, 2 * np.pi, 3)
            amp = rng.uniform(0.3, 1.0, 3)
            wave = np.sum(amp[:, None] * np.sin(2 * np.pi * freq[:, None] * t + phase[:, None]), 0)
            tw[:, axis] = scale[axis] * wave / np.sum(amp)
        tw[t < 0.5, :] = 0.0
        tw[t < 0.5, 2] = 0.04  # lift 2 cm first
        z = np.cumsum(tw[:, 2]) * dt
        low = z < 0.01  # never lower the gripper below 1 cm above the start
        tw[low & (tw[:, 2] < 0), 2] = 0.0
    else:
        raise ValueError(f"profile: expected one of {PROFILES}, got {name!r}")
    return np.repeat(tw[:, None, :], num_grippers, axis=1)


def fit_logs(
    train: Sequence[Log],
    heldout: Sequence[Log],
    kind: str,
    initial: Any = None,
    settings: FitSettings | None = None,
    progress: bool = False,
    names: tuple[Sequence[str], Sequence[str]] | None = None,
) -> dict[str, Any]:
    """Fit the ``kind`` model on the ``train`` logs; RMS before/after on train and held-out.

    ``initial`` defaults to the paper's parameters for the logs' object (rope or cloth, by the
    ``meta["scene"]`` name, else rope values). Returns a JSON-ready dict with ``params``.
    """
    if not train:
        raise ValueError("train: expected at least one log to fit on")
    if kind not in ("new", "benchmark"):
        raise ValueError(f"kind: expected 'new' or 'benchmark', got {kind!r}")
    obj_kind = "cloth" if "cloth" in str(train[0].meta.get("scene", "")) else "rope"
    initial = initial or paper_params(kind, obj_kind)
    settings = settings or FitSettings(steps=100)
    tr = merge([transitions(log) for log in train])
    ho = [merge([transitions(log)]) for log in heldout]
    res = fit(initial, tr, settings, progress=progress)
    train_names, held_names = names or (
        [str(i) for i in range(len(train))],
        [str(i) for i in range(len(heldout))],
    )
    out: dict[str, Any] = {
        "model": kind,
        "params": params_dict(res.params),
        "initial": params_dict(initial),
        "optimizer": settings.optimizer,
        "steps": settings.steps,
        "train": list(train_names),
        "train_rms_before": res.train_rms_before,
        "train_rms_after": res.train_rms_after,
        "heldout": {},
        "loss_curve": [float(x) for x in res.loss_curve],
    }
    for name, groups in zip(held_names, ho, strict=True):
        out["heldout"][name] = {
            "rms_before": rms(initial, groups),
            "rms_after": rms(res.params, groups),
        }
    return out


def _plot(result: dict[str, Any], out: Output) -> None:
    pyplot = plt()
    fig, axes = pyplot.subplots(1, 2, figsize=(10, 3.5))
    for kind, style in (("new", "b-"), ("benchmark", "r-")):
        curve = np.sqrt(np.asarray(result[kind]["loss_curve"]))
        axes[0].plot(curve, style, label=kind)
    axes[0].set_xlabel("optimiser step")
    axes[0].set_ylabel("training RMS (m/s)")
    axes[0].set_title("loss curves")
    axes[0].legend()
    labels = list(result["new"]["heldout"])
    x = np.arange(len(labels))
    for i, (kind, colour) in enumerate((("new", "b"), ("benchmark", "r"))):
        h = result[kind]["heldout"]
        axes[1].bar(
            x + 0.2 * (2 * i - 1.5),
            [h[n]["rms_before"] for n in labels],
            0.18,
            color=colour,
            alpha=0.35,
            label=f"{kind} paper params",
        )
        axes[1].bar(
            x + 0.2 * (2 * i - 0.5),
            [h[n]["rms_after"] for n in labels],
            0.18,
            color=colour,
            label=f"{kind} fitted",
        )
    axes[1].set_xticks(x, labels)
    axes[1].set_ylabel("held-out RMS (m/s)")
    axes[1].set_title("held-out trajectories")
    axes[1].legend(fontsize=7)
    out.figure(fig, "")


def run_fitting(
    obj_kind: str,
    out_dir: str,
    quick: bool = False,
    arms: bool = False,
    params: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``fit-rope`` or ``fit-cloth`` (see the module): NAME.json, NAME.png, logs, params."""
    name = f"fit-{obj_kind}"
    out = Output(out_dir, name)
    scene = scene_for(f"{obj_kind}-accuracy", quick, arms)
    logs: dict[str, Log] = {}
    for prof in PROFILES:
        twists = profile(prof, obj_kind, scene.num_grippers, scene.dt, quick)
        logs[prof] = run_scripted(scene, twists, progress=progress, name=prof)
        out.log(logs[prof], f"-{prof}")
    result: dict[str, Any] = {
        "scene": scene.name,
        "points": scene.num_points,
        "arms": arms,
        "quick": quick,
        "train": list(TRAIN),
        "heldout": list(HELDOUT),
        "steps": {p: logs[p].num_steps for p in PROFILES},
        "gamma_max": {p: float(np.max(logs[p].gamma)) for p in PROFILES},
    }
    settings = FitSettings(steps=30 if quick else 100)
    for kind in ("new", "benchmark"):
        initial = load_params(params, kind) if params else None
        r = fit_logs(
            [logs[p] for p in TRAIN],
            [logs[p] for p in HELDOUT],
            kind,
            initial=initial,
            settings=settings,
            progress=progress,
            names=(TRAIN, HELDOUT),
        )
        result[kind] = r
        out.path(f"-params-{kind}.json").write_text(
            json.dumps({"model": kind, "params": r["params"], "source": name}, indent=2)
        )
    _plot(result, out)
    out.json(result)
    return result


def fit_command(
    paths: Sequence[str],
    holdout: Sequence[str] | None,
    kind: str,
    out_path: str,
    steps: int,
    optimizer: str,
    init: str | None,
    progress: bool,
) -> dict[str, Any]:
    """``dirigid fit``: fit on ``paths``, judge on ``holdout``; write JSON and a loss plot."""
    if not paths:
        raise ValueError("LOGS: expected at least one .npz log")
    held = list(holdout or [])
    train = [p for p in paths if p not in held]
    if not train:
        raise ValueError("LOGS: every log is held out; nothing left to fit on")
    dest = Path(out_path)  # checked before the fit, which may take minutes
    if dest.suffix != ".json":
        raise ValueError(f"--out: expected a .json file name, got {out_path}")
    settings = FitSettings(steps=steps, optimizer=optimizer)
    result = fit_logs(
        [load_log(p) for p in train],
        [load_log(p) for p in held],
        kind,
        initial=load_params(init, kind) if init else None,
        settings=settings,
        progress=progress,
        names=([Path(p).name for p in train], [Path(p).name for p in held]),
    )
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=2))
    pyplot = plt()
    fig, ax = pyplot.subplots(figsize=(5, 3.2))
    ax.semilogy(np.sqrt(np.asarray(result["loss_curve"])), "b-")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("training RMS (m/s)")
    ax.set_title(f"dirigid fit: {kind} model")
    fig.savefig(dest.with_suffix(".png"), dpi=110, bbox_inches="tight")
    pyplot.close(fig)
    return result
