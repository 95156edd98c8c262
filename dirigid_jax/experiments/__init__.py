"""The paper's experiments (Section V) on MuJoCo ground truth, one module per kind:

* :mod:`~dirigid_jax.experiments.accuracy` -- model accuracy (Fig. 4/5): ``accuracy-rope``,
  ``accuracy-cloth``;
* :mod:`~dirigid_jax.experiments.closed_loop` -- stretching avoidance (Fig. 7): ``stretch-rope``,
  ``stretch-cloth``; task performance (Fig. 8/9): ``task-rope-zig``,
  ``task-cloth-two-cylinders``;
* :mod:`~dirigid_jax.experiments.fitting` -- parameter fitting on MuJoCo logs: ``fit-rope``,
  ``fit-cloth``;
* :mod:`~dirigid_jax.experiments.online` -- online refits in the loop against fixed
  parameters: ``online-fitting``;
* :mod:`~dirigid_jax.experiments.timing` -- computation time (Tables I/II): ``timing``;
* :mod:`~dirigid_jax.experiments.report` -- ``RESULTS.md`` from an output folder.

:func:`run_experiment` runs one by name (the ``dirigid experiment`` command).
"""

from __future__ import annotations

from typing import Any

__all__ = ["EXPERIMENTS", "run_experiment"]

EXPERIMENTS = (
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


def run_experiment(
    name: str,
    out_dir: str,
    quick: bool = False,
    arms: bool = False,
    params: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the experiment ``name`` and write its JSON, plots and logs into ``out_dir``."""
    if name not in EXPERIMENTS:
        raise ValueError(f"name: expected one of {', '.join(EXPERIMENTS)}, got {name!r}")
    kw = {"quick": quick, "arms": arms, "params": params, "progress": progress}
    if name.startswith("accuracy-"):
        from dirigid_jax.experiments.accuracy import run_accuracy

        return run_accuracy(name.split("-", 1)[1], out_dir, **kw)
    if name.startswith("stretch-"):
        from dirigid_jax.experiments.closed_loop import run_stretch

        return run_stretch(name, out_dir, **kw)
    if name.startswith("task-"):
        from dirigid_jax.experiments.closed_loop import run_task

        return run_task(name, out_dir, **kw)
    if name.startswith("fit-"):
        from dirigid_jax.experiments.fitting import run_fitting

        return run_fitting(name.split("-", 1)[1], out_dir, **kw)
    if name == "online-fitting":
        from dirigid_jax.experiments.online import run_online

        return run_online(out_dir, **kw)
    from dirigid_jax.experiments.timing import run_timing

    return run_timing(out_dir, **kw)
