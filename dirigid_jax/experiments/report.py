"""``RESULTS.md`` from an output folder: every experiment's figures beside the paper's, the plots,
and a plain verdict for each claim of the paper (holds, partly holds, does not hold here).

The verdicts are computed from the JSON files by the rules stated next to each claim; where a
claim does not hold, the causes found by investigating the runs are given (``CAUSES``), with the
figures of the run that show them.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

__all__ = ["CAUSES", "claims", "write_report"]

HOLDS, PARTLY, FAILS, MISSING = "holds", "partly holds", "does not hold here", "not run"

# The task experiments' controllers, in the order of their table rows and images.
TASK_KEYS = ("new", "benchmark", "horizon", "sampling-sim", "sampling-sim-long")

# What investigating the runs found where a claim fails (the figures come from the JSONs).
CAUSES = {
    "pull_back": (
        "After the 180 degree turn the clamped rope end has swung round; pushing back into the "
        "rope buckles it, and both models predict little motion beyond the gripper (the new "
        "model's alpha is small for motion toward the object, the benchmark's weights fall off "
        "with distance), so both errors are close to the true speed."
    ),
    "stretch": (
        "Once the rope is pulled round the cylinder by the kinematic grippers, MuJoCo cannot "
        "keep it inextensible and out of the cylinder at once: holding the grippers still after "
        "the wrap, the stretch ratio stays near 1.2 with a standard deviation of 0.07 and the "
        "contacting nodes vibrate at about 1 m/s. The new controller's commands do respect the "
        "stretching cones (it stops the grippers), but the stretch that the contact locks in "
        "remains, and its peaks cross the tear ratio."
    ),
    "zig": (
        "The greedy one-step objective reaches a local minimum: the controllers stop moving the "
        "grippers (the new controller's line search finds no descent; zero command with one "
        "iteration per call) while the cover points that wrap round the box corners are still "
        "uncovered. The benchmark's least squares asks for large rotations, which its weighted "
        "clamp (1/400 m/rad) lets through and the scene's 10 rad/s limit clips."
    ),
    "horizon_vs_sim_cloth": (
        "The simulator's rollouts see the cloth's real response, the model's do not; their cost "
        "(the task error at the rollout's end plus a stretching penalty) lets the sampler buy "
        "coverage with stretch, so its gamma goes well past gamma_s + 0.02, near which the "
        "horizon controller's penalty keeps the cloth. The rule compares task errors only."
    ),
}


def _load(dir_: Path, name: str) -> dict[str, Any] | None:
    p = dir_ / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _f(x: Any, nd: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{nd}f}" if abs(x) >= 10 ** (-nd) or x == 0 else f"{x:.2e}"


def claims(d: dict[str, dict[str, Any] | None]) -> list[dict[str, str]]:
    """The paper's claims with their verdicts (and the rule each verdict follows)."""
    out: list[dict[str, str]] = []

    def add(cid: str, claim: str, rule: str, verdict: str, evidence: str, cause: str = "") -> None:
        out.append(
            {
                "id": cid,
                "claim": claim,
                "rule": rule,
                "verdict": verdict,
                "evidence": evidence,
                "cause": cause if verdict != HOLDS else "",
            }
        )

    acc = [d.get("accuracy-rope"), d.get("accuracy-cloth")]
    for phase, claim, rule in (
        (
            "pull",
            "The new model is more accurate when pulling.",
            "new RMS < benchmark RMS in the pull phase (both objects: holds; one: partly).",
        ),
        (
            "turn",
            "Both models are comparable when turning.",
            "|new - benchmark| <= 25 % of the benchmark in the turn phase.",
        ),
        (
            "pull_back",
            "The new model is better again when pulling back.",
            "new RMS <= 0.9 x benchmark in the pull-back phase (both: holds; better on one or by "
            "less than 10 %: partly).",
        ),
    ):
        rows = [a["phases"][phase] for a in acc if a]
        if not rows:
            add(phase, claim, rule, MISSING, "")
            continue
        if phase == "turn":
            ok = [abs(r["new"] - r["benchmark"]) <= 0.25 * r["benchmark"] for r in rows]
        elif phase == "pull":
            ok = [r["new"] < r["benchmark"] for r in rows]
        else:
            ok = [r["new"] <= 0.9 * r["benchmark"] for r in rows]
        weak = [r["new"] < r["benchmark"] for r in rows]
        verdict = (
            HOLDS if all(ok) and len(rows) == 2 else (PARTLY if any(ok) or any(weak) else FAILS)
        )
        ev = "; ".join(
            f"{n}: new {_f(r['new'])} vs benchmark {_f(r['benchmark'])} m/s"
            for n, r in zip(("rope", "cloth"), rows, strict=False)
        )
        add(phase, claim, rule, verdict, ev, CAUSES.get(phase, ""))
    rule = (
        "new: gamma_max <= gamma_s + 0.1 and no tear; benchmark tears (all runs: holds; the "
        "new controller's gamma_max below the benchmark's: partly)."
    )
    runs = [(n, d.get(n)) for n in ("stretch-rope", "stretch-cloth")]
    good: list[bool] = []
    better: list[bool] = []
    ev_list: list[str] = []
    for n, r in runs:
        if not r:
            continue
        new, bench = r["new"], r["benchmark"]
        good.append(
            new["gamma_max"] <= new["gamma_s"] + 0.1
            and new["tear_step"] is None
            and bench["tear_step"] is not None
        )
        better.append(new["gamma_max"] < bench["gamma_max"])
        ev_list.append(
            f"{n}: new gamma_max {_f(new['gamma_max'])} (tear step {new['tear_step']}), "
            f"benchmark {_f(bench['gamma_max'])} (tear step {bench['tear_step']})"
        )
    verdict = (
        MISSING
        if not good
        else (HOLDS if all(good) else (PARTLY if any(good) or any(better) else FAILS))
    )
    add(
        "stretch",
        "The new controller keeps gamma near gamma_s where the benchmark overstretches and tears.",
        rule,
        verdict,
        "; ".join(ev_list),
        CAUSES["stretch"],
    )
    zig = d.get("task-rope-zig")
    if zig:
        done = [zig["new"]["done"], zig["benchmark"]["done"]]
        verdict = HOLDS if all(done) else (PARTLY if any(done) else FAILS)
        ev = (
            f"final error new {_f(zig['new']['final_error'])}, benchmark "
            f"{_f(zig['benchmark']['final_error'])} (done below {_f(zig['done_threshold'])} m)"
        )
        add(
            "zig",
            "Both controllers finish the rope zig path.",
            "both reach the done threshold.",
            verdict,
            ev,
            CAUSES["zig"],
        )
    else:
        add("zig", "Both controllers finish the rope zig path.", "", MISSING, "")
    two = d.get("task-cloth-two-cylinders")
    if two:
        stalled = [not two["new"]["done"], not two["benchmark"]["done"]]
        verdict = HOLDS if all(stalled) else (PARTLY if any(stalled) else FAILS)
        ev = (
            f"final error new {_f(two['new']['final_error'])} (from "
            f"{_f(two['new']['initial_error'])}), benchmark {_f(two['benchmark']['final_error'])}"
            f" (from {_f(two['benchmark']['initial_error'])})"
        )
        add(
            "two",
            "Both controllers stall in a local minimum on the two cylinders.",
            "neither reaches the done threshold.",
            verdict,
            ev,
        )
    else:
        add(
            "two",
            "Both controllers stall in a local minimum on the two cylinders.",
            "",
            MISSING,
            "",
        )
    for n, label in (("task-cloth-two-cylinders", "cloth"), ("task-rope-zig", "rope")):
        r = d.get(n)
        if not r or "horizon" not in r:
            continue
        hz, new, bench = r["horizon"], r["new"], r["benchmark"]
        best = min(new["final_error"], bench["final_error"])
        sim = r.get("sampling-sim")
        if label == "cloth":
            claim = (
                "Beyond the paper: the horizon controller escapes the two-cylinder local minimum "
                "(done, or half the better paper controller's final error, gamma <= gamma_s + 0.02)."
            )
            ok = hz["done"] or hz["final_error"] <= 0.5 * best
            ok = ok and hz["gamma_max"] <= r.get("gamma_s", 1.25) + 0.02
            part = hz["final_error"] < best
        else:
            claim = "Beyond the paper: the horizon controller finishes the zig path."
            ok = hz["done"]
            part = hz["final_error"] < best
        ev = (
            f"final error horizon {_f(hz['final_error'])}, new {_f(new['final_error'])}, "
            f"benchmark {_f(bench['final_error'])}"
            + (f", sampling-sim {_f(sim['final_error'])}" if sim else "")
            + f"; horizon gamma max {_f(hz['gamma_max'])}, "
            f"{_f(hz['controller']['ms_per_call_median'], 1)} ms per call"
        )
        if r.get("error_floor"):
            f = r["error_floor"]
            ev += (
                f"; no state spanning the start's extent can go below {_f(f['at_start_extent'])}"
                f" (one within gamma <= {_f(f['gamma_limit'])}: {_f(f['at_max_extent'])})"
            )
        add(
            f"horizon_{label}",
            claim,
            "as stated (partly: below the better paper controller's final error).",
            HOLDS if ok else (PARTLY if part else FAILS),
            ev,
            CAUSES.get(f"horizon_{label}", ""),
        )
        if sim:
            ev_sim = (
                f"horizon {_f(hz['final_error'])} vs sampling-sim {_f(sim['final_error'])} "
                f"({_f(sim.get('rollouts_per_call'), 1)} rollouts of "
                f"{sim.get('rollout_steps', '?')} control steps per call in "
                f"{_f(sim['controller']['ms_per_call_median'], 1)} ms, against the horizon's "
                f"{_f(hz['controller']['ms_per_call_median'], 1)} ms; gamma max sampling-sim "
                f"{_f(sim['gamma_max'])}, horizon {_f(hz['gamma_max'])})"
            )
            long = r.get("sampling-sim-long")
            if long:
                ratio = (
                    long["controller"]["ms_per_call_median"]
                    / hz["controller"]["ms_per_call_median"]
                )
                ev_sim += (
                    f"; with {_f(ratio, 1)}x the horizon's time per call (rollouts of "
                    f"{long.get('rollout_steps', '?')} steps, at least two) sampling-sim-long "
                    f"ends at {_f(long['final_error'])}"
                )
            add(
                f"horizon_vs_sim_{label}",
                f"Beyond the paper: at equal compute per call the horizon controller ends lower "
                f"than sampling with the simulator ({label}).",
                "horizon final error < sampling-sim final error (sampling-sim's rollouts "
                "shortened so that two fit in the horizon's median time per call).",
                HOLDS if hz["final_error"] < sim["final_error"] else FAILS,
                ev_sim,
                CAUSES.get(f"horizon_vs_sim_{label}", ""),
            )
    tim = d.get("timing")
    if tim:
        ratios = {n: r["sim_over_model"] for n, r in tim["scenes"].items()}
        verdict = (
            HOLDS
            if all(v >= 10 for v in ratios.values())
            else (PARTLY if any(v >= 10 for v in ratios.values()) else FAILS)
        )
        ev = ", ".join(f"{n} {v:.0f}x" for n, v in ratios.items())
        add(
            "speed",
            "The model is far (10x or more) faster than simulation.",
            "simulator ms per prediction / model ms per evaluation >= 10 in every scene.",
            verdict,
            ev,
        )
    else:
        add("speed", "The model is far faster than simulation.", "", MISSING, "")
    return out


def _beyond(d: dict[str, dict[str, Any] | None], img: Any) -> list[str]:
    """The sections on what the paper left open: fitted parameters, online refits."""
    L: list[str] = []
    fits = [(n, d.get(n)) for n in ("fit-rope", "fit-cloth") if d.get(n)]
    if fits:
        L += [
            "## Beyond the paper: fitted parameters",
            "",
            "Both models fitted (L-BFGS on log-parameters) to the point velocities of scripted "
            "MuJoCo runs on the accuracy scenes, trained on some motion profiles and judged on "
            "others never fitted on. RMS of predicted minus observed velocity over the free "
            "points (m/s), paper parameters -> fitted.",
            "",
            "| experiment | model | fitted parameters | training RMS | held-out RMS |",
            "|---|---|---|---|---|",
        ]
        for n, r in fits:
            assert r is not None
            for kind in ("new", "benchmark"):
                x = r[kind]
                params = ", ".join(f"{k} = {v:.3g}" for k, v in x["params"].items())
                held = "; ".join(
                    f"{h}: {_f(v['rms_before'], 4)} -> {_f(v['rms_after'], 4)}"
                    for h, v in x["heldout"].items()
                )
                L.append(
                    f"| {n} (train: {', '.join(x['train'])}) | {kind} | {params} | "
                    f"{_f(x['train_rms_before'], 4)} -> {_f(x['train_rms_after'], 4)} | {held} |"
                )
        L += [""] + [img(n) for n, _ in fits] + [""]
    on = d.get("online-fitting")
    if on:
        L += [
            "## Beyond the paper: online fitting in the loop",
            "",
            f"The new controller with fixed paper parameters against the same controller "
            f"refitting them every {on['every']} steps ({on['adam_steps']} Adam steps on the "
            f"last {on['window']} transitions), same start, same duration.",
            "",
            "| scene | variant | final task error (m) | min error | gamma max | ms / call (median, "
            "p90) | parameters at the end |",
            "|---|---|---|---|---|---|---|",
        ]
        for n, row in on["scenes"].items():
            for v in ("fixed", "online"):
                x = row[v]
                params = ", ".join(f"{k} = {p:.3g}" for k, p in x["params_end"].items())
                L.append(
                    f"| {n} | {v} | {_f(x['final_error'])} | {_f(x['min_error'])} | "
                    f"{_f(x['gamma_max'])} | {_f(x['controller']['ms_per_call_median'], 2)}, "
                    f"{_f(x['controller']['ms_per_call_p90'], 2)} | {params} |"
                )
        L += ["", img("online-fitting"), ""]
    return L


def write_report(dir_: str | Path, out: str | Path | None = None) -> Path:
    """Write ``RESULTS.md`` (default: into ``dir_``) from the experiments' JSON files."""
    d_ = Path(dir_)
    if not d_.is_dir():
        raise ValueError(f"dir: no folder {d_}")
    names = (
        "accuracy-rope",
        "accuracy-cloth",
        "stretch-rope",
        "stretch-cloth",
        "task-rope-zig",
        "task-cloth-two-cylinders",
        "timing",
        "fit-rope",
        "fit-cloth",
        "online-fitting",
    )
    d = {n: _load(d_, n) for n in names}
    if not any(d.values()):
        raise ValueError(f"dir: {d_} holds no experiment results (run `dirigid experiment ...`)")
    target = Path(out) if out else d_ / "RESULTS.md"
    target.parent.mkdir(parents=True, exist_ok=True)

    def link(p: Path) -> str:
        """``p`` relative to the report's folder (``..`` where the report lies elsewhere)."""
        return Path(os.path.relpath(p.resolve(), target.parent.resolve())).as_posix()

    def img(name: str, suffix: str = "") -> str:
        p = d_ / f"{name}{suffix}.png"
        return f"![{name}{suffix}]({link(p)})" if p.exists() else ""

    quick = any(v and v.get("quick") for v in d.values())
    L: list[str] = ["# Results: the paper's experiments on MuJoCo ground truth", ""]
    L += [
        "Generated by `dirigid report` from the JSON files of `dirigid experiment NAME --out DIR`"
        + (
            " (**quick runs**: shortened, 15 x 25 cloths)."
            if quick
            else " (full runs: the paper's durations and resolutions)."
        ),
        f"Machine: {platform.platform()}, Python {platform.python_version()}.",
        "Parameters are the paper's: new model k_g = 4, k_D = 10, k_r = 20 (k_r = 10 for "
        "accuracy), l_c = 0.023 m, s_s = 0.4, dq_max = 2 mm per 10 ms step; benchmark k = 10 "
        "(rope), 14 (cloth). Nothing was tuned to make a claim hold.",
        "",
        "## Claims",
        "",
        "| claim | verdict | evidence |",
        "|---|---|---|",
    ]
    cl = claims(d)
    for c in cl:
        L.append(f"| {c['claim']} | **{c['verdict']}** | {c['evidence']} |")
    L += [""]
    for c in cl:
        if c["cause"] and c["verdict"] not in (HOLDS, MISSING):
            L += [f"*{c['claim']}* -- {c['verdict']}. Rule: {c['rule']} Cause: {c['cause']}", ""]
    L += [
        "## Model accuracy (Fig. 4 and 5)",
        "",
        "RMS over the unheld points of predicted minus true point velocity (m/s), per phase; "
        "both models predict from the pre-step state and the realised twist.",
        "",
        "| object | phase | new | benchmark | true speed |",
        "|---|---|---|---|---|",
    ]
    for kind in ("rope", "cloth"):
        a = d.get(f"accuracy-{kind}")
        if not a:
            continue
        for phase, r in a["phases"].items():
            L.append(
                f"| {kind} ({a['points']} points) | {phase} | {_f(r['new'])} | "
                f"{_f(r['benchmark'])} | {_f(r['truth'])} |"
            )
    L += ["", img("accuracy-rope"), img("accuracy-cloth"), ""]
    L += [
        "## Stretching avoidance (Fig. 7)",
        "",
        "| run | controller | s_s | gamma_s | gamma max | gamma final | steps above gamma_s | "
        "first step above the tear ratio | controller ms / call |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in ("stretch-rope", "stretch-cloth"):
        r = d.get(n)
        if not r:
            continue
        for key in ("benchmark", "new", "new_s0.6", "new_s0.8"):
            if key in r:
                x = r[key]
                L.append(
                    f"| {n} | {key} | {_f(x['s_s'], 1)} | {_f(x['gamma_s'])} | "
                    f"{_f(x['gamma_max'])} | {_f(x['gamma_final'])} | "
                    f"{x['steps_above_gamma_s']} | {x['tear_step'] if x['tear_step'] is not None else 'none'} | "
                    f"{_f(x['controller']['ms_per_call_median'], 2)} |"
                )
    L += ["", img("stretch-rope"), img("stretch-cloth"), ""]
    L += [
        "## Task performance (Fig. 8 and 9)",
        "",
        "The paper's two controllers, and beyond the paper: `horizon` (receding-horizon gradient "
        "planning through the model) and predictive sampling with MuJoCo rollouts at the "
        "horizon controller's median time per call: `sampling-sim` with its rollouts shortened "
        "so that two fit in that time (equal compute), `sampling-sim-long` with rollouts of 20 "
        "control steps, at least two per call whatever they cost; their evals are simulated "
        "control steps.",
        "",
        "| task | controller | initial error (m) | final error | min error | done | gamma max | "
        "ms / call | evals / call | final bound (extent) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    floors: list[str] = []
    for n in ("task-rope-zig", "task-cloth-two-cylinders"):
        r = d.get(n)
        if not r:
            continue
        for key in TASK_KEYS:
            if key not in r:
                continue
            x = r[key]
            L.append(
                f"| {n} | {key} | {_f(x['initial_error'])} | {_f(x['final_error'])} | "
                f"{_f(x['min_error'])} | {_f(x['done'])} | {_f(x['gamma_max'])} | "
                f"{_f(x['controller']['ms_per_call_median'], 2)} | "
                f"{_f(x['controller']['model_evals_per_call'], 1)} | "
                f"{_f(x.get('final_error_bound'))} ({_f(x.get('final_extent'))}) |"
            )
        f = r.get("error_floor")
        if f:
            u = ", ".join(f"{c:.2f}" for c in f["direction"])
            floors.append(
                f"- {n}: along u = ({u}), no state spanning at most the start's "
                f"{_f(f['start_extent'])} m has a task error below {_f(f['at_start_extent'])} m; "
                f"none within gamma <= {_f(f['gamma_limit'])} (at most {_f(f['max_extent'])} m) "
                f"below {_f(f['at_max_extent'])} m."
            )
    if floors:
        L += [
            "",
            "What no state can beat: along u, the cover points' principal axis, a cover point "
            "outside the object's span contributes at least its distance from the span (less the "
            "covered test's slack), summed in `Task.error_bound`; `Task.error_floor` is its "
            "least value over all spans of a given extent. The last column: the bound at each "
            "controller's final state, and that state's extent along u (m).",
            "",
            *floors,
        ]
    for n in ("task-rope-zig", "task-cloth-two-cylinders"):
        r = d.get(n)
        if not r:
            continue
        L += ["", img(n)]
        for key in TASK_KEYS:
            for which in ("start", "end"):
                p = d_ / f"{n}-{key}-{which}.png"
                if p.exists():
                    L.append(f"![{n} {key} {which}]({link(p)})")
        L.append("")
    tim = d.get("timing")
    if tim:
        L += [
            "## Computation time (Tables I and II)",
            "",
            "| scene | new ctrl ms/call (paper) | benchmark ms/call (paper) | evals/call (paper) | "
            "model ms/eval (paper) | MuJoCo ms/prediction (paper's Bullet) | MuJoCo / model | "
            "horizon ms/replan |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for n, r in tim["scenes"].items():
            p1, p2 = r["paper"]["table_i_s"], r["paper"]["table_ii_ms"]
            L.append(
                f"| {n} | {_f(r['new']['ms_per_call_mean'], 2)} ({_f(p1['new'] * 1e3, 1)}) | "
                f"{_f(r['benchmark']['ms_per_call_mean'], 2)} ({_f(p1['benchmark'] * 1e3, 1)}) | "
                f"{_f(r['new']['model_evals_per_call'], 1)} ({_f(p2['evals_per_call'], 1)}) | "
                f"{_f(r['model_ms_per_eval'], 3)} ({_f(p2['new_model'], 3)}) | "
                f"{_f(r['sim_ms_per_prediction'], 2)} ({_f(p2['bullet'], 2)}) | "
                f"{_f(r['sim_over_model'], 0)}x | "
                f"{_f(r.get('horizon', {}).get('ms_per_call_median'), 1)} |"
            )
        L += ["", img("timing"), ""]
    L += _beyond(d, img)
    target.write_text("\n".join(L) + "\n")
    return target
