"""Hidden-node sweep: k-fold cross-validated SSE of the RBF network over 7–17 nodes (eq. 2).

A thin script over the library. It runs the default training set (closed-loop runs of the
built-in stage with the designed PID tracking the Table III sines at 1, 10, 50, 100 Hz),
selects the node count with :func:`piezo_opt.training.selection.select_hidden_nodes` and
writes ``node_sweep.csv`` (one row per node count) and ``node_sweep.png`` (validation and
training SSE per sample against the node count) to ``--out``.

Run: ``python studies/node_sweep.py [--quick] [--out results/node_sweep]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from matplotlib.figure import Figure

from piezo_opt.control.design import design_for_stage
from piezo_opt.io import save_figure
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.progress import task
from piezo_opt.training.dataset import FEATURE_SOURCES, dataset_from_runs, training_runs
from piezo_opt.training.selection import NodeSelection, select_hidden_nodes

#: Settings of the full sweep and of ``--quick``.
FULL = {"candidates": tuple(range(7, 18)), "k_folds": 5, "max_iter": 200, "samples": 5000}
QUICK = {"candidates": (7, 9), "k_folds": 2, "max_iter": 15, "samples": 300}


def _candidates(text: str) -> tuple[int, ...]:
    """Parse ``'7-17'`` or ``'7,9,15'``."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-"))
            values = tuple(range(lo, hi + 1))
        else:
            values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected e.g. 7-17 or 7,9,15, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"node counts must be >= 1, got {text!r}")
    return values


def plot_selection(sel: NodeSelection, title: str) -> Figure:
    """Plot validation (mean ± std over folds) and training SSE per sample against nodes."""
    fig = Figure(figsize=(5.0, 3.4), layout="constrained")
    ax = fig.subplots()
    n = [s.n_hidden for s in sel.scores]
    ax.errorbar(
        n,
        [s.val_sse_per_sample_mean for s in sel.scores],
        yerr=[s.val_sse_per_sample_std for s in sel.scores],
        fmt="o-",
        capsize=3,
        label=f"validation ({sel.k_folds}-fold mean ± std)",
    )
    ax.plot(n, [s.train_sse_per_sample_mean for s in sel.scores], "s--", label="training")
    ax.axvline(sel.best_n_hidden, color="0.5", ls=":", label=f"best: {sel.best_n_hidden} nodes")
    ax.set_yscale("log")
    ax.set_xlabel("hidden nodes J")
    ax.set_ylabel("SSE per sample (V²)")
    ax.set_xticks(n)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    """Run the sweep; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/node_sweep", help="output folder")
    parser.add_argument(
        "--quick", action="store_true", help="2 candidates, 2 folds, 15 iterations, 300 samples"
    )
    parser.add_argument("--candidates", type=_candidates, default=None, help="e.g. 7-17")
    parser.add_argument("--k-folds", type=int, default=None, help="folds (default 5)")
    parser.add_argument("--max-iter", type=int, default=None, help="IPOPT iterations per fit")
    parser.add_argument(
        "--samples-per-freq", type=int, default=None, help="training samples per frequency"
    )
    parser.add_argument("--features", choices=FEATURE_SOURCES, default="reference")
    parser.add_argument("--seed", type=int, default=0, help="noise, fold and init seed")
    args = parser.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    for key, value in (
        ("candidates", args.candidates),
        ("k_folds", args.k_folds),
        ("max_iter", args.max_iter),
        ("samples", args.samples_per_freq),
    ):
        if value is not None:
            cfg[key] = value
    out = Path(args.out)

    stage = PiezoStage(seed=args.seed)
    with task("designing the feedback loop"):
        pid = design_for_stage(stage).controller()
    with task("closed-loop training runs at 1, 10, 50, 100 Hz"):
        runs = training_runs(stage, pid, samples_per_freq=cfg["samples"], seed=args.seed)
        data = dataset_from_runs(runs, samples_per_run=cfg["samples"], features=args.features)

    def progress(j: int, fold: int, report: object) -> None:
        done = "failed" if report is None else f"{report.wall_time_s:.1f} s"
        print(f"  {j} nodes, fold {fold + 1}/{cfg['k_folds']}: {done}", file=sys.stderr)

    with task(
        f"{cfg['k_folds']}-fold CV over {len(cfg['candidates'])} node counts, "
        f"{data.n_samples} samples, ≤ {cfg['max_iter']} IPOPT iterations per fit"
    ):
        print(file=sys.stderr)
        sel = select_hidden_nodes(
            data.X,
            data.U,
            candidates=cfg["candidates"],
            k_folds=cfg["k_folds"],
            seed=args.seed,
            max_iter=cfg["max_iter"],
            progress=progress,
        )
    csv_path = sel.to_csv(out / "node_sweep.csv")
    title = (
        f"{data.n_samples} samples ({args.features} features), "
        f"≤ {cfg['max_iter']} IPOPT iterations per fit"
    )
    png_path = save_figure(plot_selection(sel, title), out / "node_sweep.png")
    head = f"{'val SSE/sample (V²)':>20} {'± std':>10} {'train (V²)':>11} {'fit (s)':>8}"
    print(f"{'nodes':>5} {head}")
    for s in sel.scores:
        print(
            f"{s.n_hidden:>5} {s.val_sse_per_sample_mean:>20.4g} {s.val_sse_per_sample_std:>10.2g} "
            f"{s.train_sse_per_sample_mean:>11.4g} {s.fit_time_s:>8.2f}"
        )
    print(
        f"best: {sel.best_n_hidden} nodes (one-standard-error rule: {sel.best_n_hidden_1se}); "
        f"{sel.wall_time_s:.1f} s; wrote {csv_path} and {png_path}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
