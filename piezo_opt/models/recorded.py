"""Offline fit of the RBF network to recorded closed-loop runs (CSV files).

Each file is a CSV as read by :func:`piezo_opt.io.read_run_csv` (columns ``t_s, r_um,
u_ff_v, u_fb_v, y_um``). The targets are the applied control U = u_ff + u_fb (V); the
features are the reference's [r, v, a, jerk] (the paper) or those of the measured position
(direct inverse learning), see :class:`piezo_opt.training.dataset.Dataset`. The network is
fitted by IPOPT (:meth:`piezo_opt.models.network.RBFNetwork.fit`).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from typing import TextIO

from piezo_opt.io import read_run_csv
from piezo_opt.models.network import RBFNetwork
from piezo_opt.progress import task
from piezo_opt.training.dataset import Dataset

__all__ = [
    "PROGRESS_EVERY",
    "fit_logger",
    "fit_recorded_runs",
    "ipopt_progress_printer",
]


#: IPOPT iterations between two progress lines.
PROGRESS_EVERY = 10


def ipopt_progress_printer(
    stream: TextIO, every: int = PROGRESS_EVERY
) -> Callable[[int, float], None]:
    """Return an IPOPT progress callback that prints every ``every`` iterations.

    Parameters
    ----------
    stream : file-like
        Where to print.
    every : int, default 10
        Iterations between two lines.

    Returns
    -------
    callable
        ``show(iteration, objective)`` with the objective in V².
    """

    def show(iteration: int, objective: float) -> None:
        if iteration % every == 0:
            print(
                f"  IPOPT iteration {iteration:4d}: objective ½SSE + ½λ‖θ‖² = {objective:.6g} V²",
                file=stream,
                flush=True,
            )

    return show


def fit_logger(stream: TextIO) -> Callable[[str], None]:
    """Return a ``log(message)`` callback printing the fit's messages, indented.

    The messages name the refinement rounds, the feasibility step (violations in V, SSE in
    V²) and interrupts.
    """

    def show(message: str) -> None:
        print(f"  {message}", file=stream, flush=True)

    return show


def fit_recorded_runs(
    paths: Sequence[str | os.PathLike],
    *,
    n_hidden: int = 15,
    features: str = "reference",
    max_iter: int = 500,
    hessian: str = "least-squares",
    seed: int = 0,
    init: str | os.PathLike | None = None,
    quiet: bool = False,
) -> RBFNetwork:
    """Read recorded runs and fit an RBF network to them with IPOPT.

    Parameters
    ----------
    paths : sequence of str or os.PathLike
        Recorded run CSV files.
    n_hidden : int, default 15
        Hidden nodes (the paper's 15).
    features : {'reference', 'output'}, default 'reference'
        Features from the reference r or from the measured output y.
    max_iter : int, default 500
        IPOPT iteration limit.
    hessian : str, default 'least-squares'
        Hessian given to IPOPT (one of :data:`piezo_opt.models.network.HESSIANS`).
    seed : int, default 0
        Initialisation seed.
    init : str or os.PathLike, optional
        A model saved by :meth:`RBFNetwork.save` to start from (same ``n_hidden``; its
        feature scaling is kept).
    quiet : bool, default False
        No progress messages (reading, fitting, IPOPT iterations) on standard error.

    Returns
    -------
    RBFNetwork
        The fitted network (not saved); its output is within 0–10 V on every sample.

    Raises
    ------
    piezo_opt.training.solve.FitInterrupted
        On Ctrl-C, carrying the network with the best model so far (feasible).
    """
    parts = []
    for path in paths:
        with task(f"reading {path}", quiet=quiet):
            run = read_run_csv(path)
            parts.append(Dataset.from_recorded(run, features=features))
        if not quiet:
            print(f"  {run.clock.describe()}", file=sys.stderr, flush=True)
    data = Dataset.concatenate(parts)
    net = RBFNetwork(n_hidden, max_iter=max_iter, seed=seed, hessian=hessian)
    if not quiet:
        print(
            f"fitting {n_hidden} nodes to {data.n_samples} samples from {len(parts)} "
            f"run(s), {features} features (IPOPT, {hessian} Hessian, at most "
            f"{max_iter} iterations)",
            file=sys.stderr,
            flush=True,
        )
    start = None
    if init is not None:
        with task(f"reading the starting model {init}", quiet=quiet):
            start = RBFNetwork.load(init)
    progress = None if quiet else ipopt_progress_printer(sys.stderr)
    log = None if quiet else fit_logger(sys.stderr)
    return net.fit(data.X, data.U, init=start, progress=progress, log=log)
