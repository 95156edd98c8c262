"""Controller time per call: new controller (both projection backends), the paper's
numerical-gradient variant, and the Berenson 2013 benchmark, side by side in one run.

    python benchmarks/controller_time.py --out FILE.json [--quick]

Synthetic states after the paper's scenes: rope 29 and 39 (both ends held), cloth 20x20 and
30x50 (two corners held), each with stretching inactive (slack) and active (stretched 15 %
beyond gamma_s), a table plane as obstacle, and a Dijkstra-like desired motion (every point
pulled toward a goal offset). Medians over repeated calls, blocked on the output.

For the new controller (JAX backend) each row also carries ``profile``: where one call's time
goes. Each part is timed inside one compiled loop of many calls (no dispatch in it; the spec and
the state are the loop's arguments, as they are the call's) and multiplied by the counts the
call reports: building the feasible set (Eq. 11's O(P^2) test of the stretch ratio, through
the float32 screen for objects of 256 points or more; the avoidance vectors, the collision
rows), objective evaluations and gradient evaluations (value and gradient) of the search's own
objective (``loop_objective2``: the state's terms made once per call, outside the loop, as the
call makes them), projections (as the loop makes them without the Clarabel fallback: the
closed form while no cone is active, Dykstra's sweeps otherwise); ``dispatch_and_checks_ms``
is the validated call minus the bare jitted function, ``rest_ms`` what the parts leave
unexplained (line-search bookkeeping, the loop itself). ``one_iteration_ms`` is the bare call
with the search capped at one outer iteration (the constraints, the objective's state terms, the
start, one iteration and the report), ``per_further_iteration_ms`` what each further iteration
adds (the bare call's difference over the iterations beyond the first). On the CPU, objects of
up to ``controllers.SEQUENTIAL_MAX_POINTS`` points are run by ``NewController`` through the same
program compiled with XLA's memory-optimised (sequential) scheduler: ``bare_sequential_ms`` is
that program bare, ``sequential_over_default`` its ratio to the bare default-scheduled
``new_control``, and ``dispatch_and_checks_ms`` is then taken against it. The calls are sampled
in rotation.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

import dirigid_jax as dj
from dirigid_jax import controllers as ctl
from dirigid_jax import obstacles as ob
from dirigid_jax.constraints import ConstraintSettings, build_constraints_core
from dirigid_jax.projection import project_in_jit

PAPER_TABLE_I_S = {
    "rope-wrapping-cylinder": {"benchmark": 0.0055, "new": 0.0342},
    "rope-matching-zig-path": {"benchmark": 0.0054, "new": 0.0834},
    "cloth-passing-single-pole": {"benchmark": 0.0153, "new": 0.2363},
    "cloth-covering-two-cylinders": {"benchmark": 0.0037, "new": 0.1008},
}


def make_scene(kind: str, size, gamma_s: float):
    if kind == "rope":
        n = size
        rest_pos = dj.rope_rest_positions(n, 0.02)
        grasp = dj.grasp_from_indices(n, [[0], [n - 1]])
        edges = dj.rope_edges(n)
    else:
        nx, ny = size
        spacing = 0.4 / 19 if (nx, ny) == (20, 20) else 0.3 / 29
        rest_pos = dj.cloth_rest_positions(nx, ny, spacing * (nx - 1), spacing * (ny - 1))
        corners = rest_pos[[0, (nx - 1) * ny]]
        grasp = dj.grasp_from_radius(rest_pos, corners, 1.2 * spacing)
        edges = dj.cloth_edges(nx, ny)
    rest = dj.euclidean_rest_distances(rest_pos)
    obj = dj.DeformableObject.create(rest, grasp)
    pairs = dj.stretching_pairs(rest_pos, rest, grasp)
    return rest_pos, obj, pairs, edges


def state_for(rest_pos, grasp, stretched: bool, gamma_s: float):
    rng = np.random.default_rng(0)
    scale = gamma_s * 1.15 if stretched else 0.9
    pts = rest_pos * np.array([scale, 1.0, 1.0]) + np.array([0.0, 0.0, 0.3])
    if not stretched:
        pts[:, 2] += 0.03 * np.sin(np.linspace(0, np.pi, len(pts)))
    pts = pts + 1e-4 * rng.standard_normal(pts.shape)
    held = np.asarray(grasp)
    pos = np.stack([pts[h].mean(axis=0) for h in held])
    return dj.ObjectState.create(pts, pos, np.stack([np.eye(3)] * len(held)))


def desired_for(state, goal_offset=(0.0, 0.3, -0.1)):
    pts = np.asarray(state.points)
    goal = pts + np.asarray(goal_offset)
    # A coverage-like field: each point is pulled toward its goal, spreading the ends apart.
    d = (goal - pts) / 0.01 * 0.01
    d[:, 0] += np.linspace(-0.2, 0.2, len(pts))
    return d


_BARE = jax.jit(ctl.new_control)  # the pure controller, without the wrapper's checks


def _in_loop_seconds(make, x, *args, n: int = 40) -> float:
    """Seconds per call of ``make(*args)(x)`` inside one jitted loop of ``n`` calls. ``args``
    (spec, state, ...) are arguments of the compiled loop, as they are of the controller's call,
    not constants baked into it (XLA would fold what depends on them alone: 20-30 % faster
    objective evaluations than the call sees, measured); ``make(*args)`` runs once, before the
    loop, as the call's own preparation does; the input ``x`` is nudged each time, so that
    nothing that depends on it is hoisted out of the loop."""

    def run(x, *args):
        fn = make(*args)

        def body(i, acc):
            out = fn(jax.tree_util.tree_map(lambda a: a + 1e-12 * i, x))
            return acc + sum(jax.numpy.sum(o) for o in jax.tree_util.tree_leaves(out))

        return jax.lax.fori_loop(0, n, body, 0.0)

    loop = jax.jit(run)
    return _timing.median_seconds(lambda: loop(x, *args), 7) / n


def profile(c, state, desired, q, info) -> dict:
    """Where one call of the new controller goes (see the module docstring); ``q`` and
    ``info`` are the call's command and report."""
    spec = c.spec
    w = jax.numpy.ones(state.points.shape[0], state.points.dtype)
    x0 = jax.numpy.asarray(0.05 * np.random.default_rng(2).standard_normal(12))

    d_j = jax.numpy.asarray(desired)

    # e(qdot) as each line-search trial evaluates it: the state's terms made once, before the
    # timed loop, as new_control makes them once per call (ctl.loop_objective2).
    def objective_of(spec, state, d, w):
        f2 = ctl.loop_objective2(spec, state, d, w, spec.settings.radius)
        return lambda x: jax.numpy.sqrt(f2(x))

    def value_and_gradient_of(spec, state, d, w):
        return jax.value_and_grad(objective_of(spec, state, d, w))

    def build_of(spec, state):
        # As the call builds C: Eq. 11's test through the spec's float32 screen where it has one.
        return lambda pts: build_constraints_core(
            spec.settings,
            pts,
            state.gripper_pos,
            spec.obj.rest_distances,
            spec.pairs,
            spec.gripper_obstacles,
            stretched=ctl.screened_stretch(
                spec, dj.ObjectState(pts, state.gripper_pos, state.gripper_rot)
            ),
        )

    cs = jax.jit(build_of(spec, state))(state.points)
    # A projection as the loop meets it: the command plus a gradient-sized step off it.
    step = 0.5 * float(cs.radius) * np.random.default_rng(3).standard_normal(12)
    x_proj = jax.numpy.asarray(np.asarray(q).reshape(-1) + step)
    evaluation_args = (spec, state, d_j, w)
    parts = {
        "build_constraints": (_in_loop_seconds(build_of, state.points, spec, state), 1),
        "objective": (
            _in_loop_seconds(objective_of, x0, *evaluation_args),
            int(info.model_evals),
        ),
        "value_and_gradient": (
            _in_loop_seconds(value_and_gradient_of, x0, *evaluation_args),
            int(info.gradient_evals),
        ),
        "projection": (
            _in_loop_seconds(lambda cs: lambda x: project_in_jit(x, cs, "dykstra").x, x_proj, cs),
            int(info.projections),
        ),
    }
    w_j = jax.numpy.asarray(w)
    z = jax.numpy.zeros(12)
    # The same call capped at one outer iteration: what a call costs before its search repeats.
    spec1 = dataclasses.replace(
        spec, optimizer=dataclasses.replace(spec.optimizer, max_iterations=1)
    )
    fns = {
        "call": lambda: c(state, desired)[0],
        "bare": lambda: _BARE(spec, state, d_j, w_j, z)[0],
        "one": lambda: _BARE(spec1, state, d_j, w_j, z)[0],
    }
    sequential = ctl._sequential_applies(state)
    if sequential:  # the program NewController runs for this object on the CPU
        fns["bare_sequential"] = lambda: ctl._new_control_sequential(spec, state, d_j, w_j, z)[0]
    t = _timing.round_robin(fns, 21, inner=1)
    call, bare = float(np.median(t["call"])), float(np.median(t["bare"]))
    one = float(np.median(t["one"]))
    run = float(np.median(t["bare_sequential"])) if sequential else bare
    out = {f"{k}_ms_each": t * 1e3 for k, (t, _) in parts.items()}
    out.update({f"{k}_count": n for k, (_, n) in parts.items()})
    out.update({f"{k}_ms": t * n * 1e3 for k, (t, n) in parts.items()})
    explained = sum(t * n for t, n in parts.values()) * 1e3
    out["call_ms"] = call * 1e3
    out["bare_jitted_ms"] = bare * 1e3
    if sequential:
        out["bare_sequential_ms"] = run * 1e3
        out["sequential_over_default"] = run / bare
    out["dispatch_and_checks_ms"] = (call - run) * 1e3
    out["rest_ms"] = bare * 1e3 - explained
    out["one_iteration_ms"] = one * 1e3
    iters = int(info.iterations)
    out["per_further_iteration_ms"] = (bare - one) * 1e3 / (iters - 1) if iters > 1 else None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    reps = 5 if args.quick else 21
    obstacles = (ob.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),)
    cases = []
    specs = [
        ("rope", 29, 1.10),
        ("rope", 39, 1.15),
        ("cloth", (20, 20), 1.25),
        ("cloth", (30, 50), 1.1667),
    ]
    for kind, size, gamma_s in specs:
        rest_pos, obj, pairs, edges = make_scene(kind, size, gamma_s)
        settings = ConstraintSettings(gamma_s=gamma_s)
        controllers = {
            ("new", "jax"): ctl.NewController(
                obj, pairs, obstacles=obstacles, settings=settings, backend="jax"
            ),
            ("new", "clarabel"): ctl.NewController(
                obj, pairs, obstacles=obstacles, settings=settings, backend="clarabel"
            ),
            ("numerical", "jax"): ctl.NewController(
                obj,
                pairs,
                obstacles=obstacles,
                settings=settings,
                backend="jax",
                optimizer=ctl.OptimizerSettings(gradient="central"),
            ),
            ("benchmark", None): ctl.BenchmarkController(
                obj,
                edges,
                rest_pos,
                dj.DiminishingRigidity(14.0, 14.0) if kind == "cloth" else None,
                obstacles=obstacles,
                settings=ctl.BenchmarkSettings(gamma_s=gamma_s),
            ),
        }
        for stretched in (False, True):
            state = state_for(rest_pos, obj.grasp, stretched, gamma_s)
            desired = desired_for(state)
            row_ms = {}
            for (name, backend), c in controllers.items():
                if name == "numerical" and args.quick and kind == "cloth" and size == (30, 50):
                    continue
                q, info = c(state, desired)
                jax.block_until_ready(q)
                ms = _timing.median_seconds(lambda c=c: c(state, desired)[0], reps, warmup=1) * 1e3
                evals = (
                    int(info.model_evals) + int(info.gradient_evals) if name != "benchmark" else 1
                )
                row = {
                    "object": kind,
                    "points": int(obj.num_points),
                    "controller": name,
                    "backend": backend,
                    "stretch_active": bool(getattr(info, "stretching_active", stretched)),
                    "ms_per_call": ms,
                    "model_evals_per_call": evals,
                }
                if name != "benchmark":
                    row.update(
                        iterations=int(info.iterations),
                        status=int(info.status),
                        objective_start=float(info.objective_start),
                        objective_end=float(info.objective_end),
                        projections=int(info.projections),
                    )
                if (name, backend) == ("new", "jax"):
                    row["profile"] = profile(c, state, desired, q, info)
                    pf = row["profile"]
                    print(
                        "      profile ms: "
                        + ", ".join(
                            f"{k} {pf[k + '_ms']:.3f} ({pf[k + '_count']}x)"
                            for k in (
                                "build_constraints",
                                "objective",
                                "value_and_gradient",
                                "projection",
                            )
                        )
                        + f"; call {pf['call_ms']:.3f}, bare jitted {pf['bare_jitted_ms']:.3f}"
                        + (
                            f", sequential {pf['bare_sequential_ms']:.3f}"
                            f" ({pf['sequential_over_default']:.2f}x)"
                            if "bare_sequential_ms" in pf
                            else ""
                        )
                        + f", dispatch+checks {pf['dispatch_and_checks_ms']:.3f}"
                        + f", rest {pf['rest_ms']:.3f}; one iteration {pf['one_iteration_ms']:.3f}"
                    )
                cases.append(row)
                row_ms[(name, backend)] = ms
                print(
                    f"{kind:5s} P={obj.num_points:5d} stretch={stretched!s:5s} {name:9s} {backend!s:8s} "
                    f"{ms:9.3f} ms  evals {evals}"
                )
            if ("numerical", "jax") in row_ms:
                ratio = row_ms[("numerical", "jax")] / row_ms[("new", "jax")]
                cases.append(
                    {
                        "object": kind,
                        "points": int(obj.num_points),
                        "stretch_active": stretched,
                        "numerical_over_new_jax": ratio,
                    }
                )
                print(f"      numerical / new(jax) = {ratio:.1f}x")
    _timing.write_json(
        args.out,
        {
            "benchmark": "controller_time",
            "machine": _timing.machine(),
            "cases": cases,
            "paper_table_i_s": PAPER_TABLE_I_S,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
