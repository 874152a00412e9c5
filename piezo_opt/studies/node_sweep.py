"""Hidden-node sweep: k-fold cross-validated SSE of the RBF network over 7–17 nodes (eq. 2).

:func:`node_sweep` records the default training set (closed-loop runs of the built-in stage
with the designed PID tracking the Table III sines at 1, 10, 50, 100 Hz) and selects the node
count with :func:`piezo_opt.training.selection.select_hidden_nodes`;
:func:`run_node_sweep` writes ``node_sweep.csv`` (one row per node count) and
``node_sweep.png`` (validation and training SSE per sample against the node count);
:func:`format_node_sweep` is the printed table.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from piezo_opt.control.design import design_for_stage
from piezo_opt.io import save_figure
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.hyper import plot_node_selection
from piezo_opt.progress import task
from piezo_opt.training.dataset import dataset_from_runs, training_runs
from piezo_opt.training.selection import NodeSelection, select_hidden_nodes

__all__ = [
    "FULL",
    "QUICK",
    "NodeSweep",
    "format_node_sweep",
    "node_sweep",
    "run_node_sweep",
]

#: Settings of the full sweep ...
FULL: dict[str, Any] = {
    "candidates": tuple(range(7, 18)),
    "k_folds": 5,
    "max_iter": 200,
    "samples": 5000,
}

#: ... and of a quick one (smoke runs).
QUICK: dict[str, Any] = {"candidates": (7, 9), "k_folds": 2, "max_iter": 15, "samples": 300}


@dataclass(frozen=True)
class NodeSweep:
    """What :func:`node_sweep` measured.

    Attributes
    ----------
    selection : NodeSelection
        The cross-validated scores per node count and the choice.
    n_samples : int
        Training samples.
    features : str
        Feature source of the training set (``'reference'`` or ``'output'``).
    max_iter : int
        IPOPT iterations per fit.
    """

    selection: NodeSelection
    n_samples: int
    features: str
    max_iter: int

    @property
    def title(self) -> str:
        """Title of the figure: the training set and the fits."""
        return (
            f"{self.n_samples} samples ({self.features} features), "
            f"≤ {self.max_iter} IPOPT iterations per fit"
        )


def node_sweep(
    *,
    candidates: Sequence[int] = FULL["candidates"],
    k_folds: int = FULL["k_folds"],
    max_iter: int = FULL["max_iter"],
    samples_per_freq: int = FULL["samples"],
    features: str = "reference",
    seed: int = 0,
    quiet: bool = False,
) -> NodeSweep:
    """Record the default training set and cross-validate every node count.

    Parameters
    ----------
    candidates : sequence of int, default 7–17
        Hidden node counts.
    k_folds : int, default 5
        Folds.
    max_iter : int, default 200
        IPOPT iterations per fit.
    samples_per_freq : int, default 5000
        Training samples per Table III frequency.
    features : {'reference', 'output'}, default 'reference'
        Feature source (:data:`~piezo_opt.training.dataset.FEATURE_SOURCES`).
    seed : int, default 0
        Noise, fold and initialisation seed.
    quiet : bool, default False
        No progress messages on standard error.

    Returns
    -------
    NodeSweep
        The selection and the sizes of the training set and fits.
    """
    stage = PiezoStage(seed=seed)
    with task("designing the feedback loop", quiet=quiet):
        pid = design_for_stage(stage).controller()
    with task("closed-loop training runs at 1, 10, 50, 100 Hz", quiet=quiet):
        runs = training_runs(stage, pid, samples_per_freq=samples_per_freq, seed=seed)
        data = dataset_from_runs(runs, samples_per_run=samples_per_freq, features=features)

    def progress(j: int, fold: int, report: object) -> None:
        if not quiet:
            done = "failed" if report is None else f"{report.wall_time_s:.1f} s"
            print(f"  {j} nodes, fold {fold + 1}/{k_folds}: {done}", file=sys.stderr)

    with task(
        f"{k_folds}-fold CV over {len(candidates)} node counts, "
        f"{data.n_samples} samples, ≤ {max_iter} IPOPT iterations per fit",
        quiet=quiet,
    ):
        if not quiet:
            print(file=sys.stderr)
        sel = select_hidden_nodes(
            data.X,
            data.U,
            candidates=candidates,
            k_folds=k_folds,
            seed=seed,
            max_iter=max_iter,
            progress=progress,
        )
    return NodeSweep(sel, data.n_samples, features, max_iter)


def run_node_sweep(out_dir: str | Path, **kwargs: Any) -> tuple[NodeSweep, Path, Path]:
    """Run :func:`node_sweep` and write ``node_sweep.csv`` and ``node_sweep.png``.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder.
    **kwargs
        As in :func:`node_sweep`.

    Returns
    -------
    sweep : NodeSweep
        What was measured.
    csv_path, png_path : pathlib.Path
        The files written.
    """
    out = Path(out_dir)
    sweep = node_sweep(**kwargs)
    csv_path = sweep.selection.to_csv(out / "node_sweep.csv")
    figure = plot_node_selection(sweep.selection, sweep.title)
    png_path = save_figure(figure, out / "node_sweep.png")
    return sweep, csv_path, png_path


def format_node_sweep(sweep: NodeSweep) -> str:
    """Return the scores per node count (V², s) and the choice as a text table."""
    sel = sweep.selection
    head = f"{'val SSE/sample (V²)':>20} {'± std':>10} {'train (V²)':>11} {'fit (s)':>8}"
    lines = [f"{'nodes':>5} {head}"]
    for s in sel.scores:
        lines.append(
            f"{s.n_hidden:>5} {s.val_sse_per_sample_mean:>20.4g} {s.val_sse_per_sample_std:>10.2g} "
            f"{s.train_sse_per_sample_mean:>11.4g} {s.fit_time_s:>8.2f}"
        )
    lines.append(
        f"best: {sel.best_n_hidden} nodes (one-standard-error rule: {sel.best_n_hidden_1se}); "
        f"{sel.wall_time_s:.1f} s"
    )
    return "\n".join(lines)
