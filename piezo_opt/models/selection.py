"""Choice of the memory feedforward's residual size by held-out trajectories.

:func:`select_memory_capacity` fits :class:`~piezo_opt.models.memory.MemoryRBFNetwork`
folds, each without one training trajectory, and scores them on it (closed loop or V²),
docs/design.md §9. It is the memory model's counterpart of
:func:`piezo_opt.training.selection.select_capacity`; it sits beside the estimator it fits,
one floor above :mod:`piezo_opt.training`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from piezo_opt.blas import single_threaded_blas
from piezo_opt.compiled import run_tasks, worker_count
from piezo_opt.metrics import geometric_mean
from piezo_opt.models.memory import MemoryRBFNetwork, last_rows
from piezo_opt.training.solve import FitError

__all__ = ["MEMORY_CANDIDATES", "MemorySelection", "select_memory_capacity"]


#: Residual node counts of :func:`select_memory_capacity` (0: the tail alone).
MEMORY_CANDIDATES = (0, 7, 15, 30)


@dataclass(frozen=True)
class MemorySelection:
    """Leave-one-trajectory-out cross-validation of the residual network's size.

    Attributes
    ----------
    candidates : tuple of int
        Residual node counts tried (0: the tail alone).
    held_out : tuple of int
        Indices of the trajectories held out, one fold each.
    val_sse_per_sample : tuple of tuple of float
        Per candidate, per fold: mean squared error of the feedforward on the held-out
        trajectory's table (V²); NaN where the fit failed.
    held_out_e_rms_um : tuple of tuple of float, or None
        Per candidate, per fold: the closed-loop e_rms of the held-out trajectory tracked
        with the fold's model (µm), when a tracking function was given.
    criterion : str
        ``'closed-loop'`` (geometric mean of ``held_out_e_rms_um``) or ``'V2'`` (mean of
        ``val_sse_per_sample``).
    best_n_hidden : int
        The candidate of lowest criterion (the smaller on a tie).
    wall_time_s : float
        Time of the selection (s).
    """

    candidates: tuple[int, ...]
    held_out: tuple[int, ...]
    val_sse_per_sample: tuple[tuple[float, ...], ...]
    held_out_e_rms_um: tuple[tuple[float, ...], ...] | None
    criterion: str
    best_n_hidden: int
    wall_time_s: float

    def scores(self) -> tuple[float, ...]:
        """Return the criterion per candidate (µm or V²; inf where a fold failed)."""
        if self.held_out_e_rms_um is not None:
            return tuple(geometric_mean(row) for row in self.held_out_e_rms_um)
        return tuple(_mean(row) for row in self.val_sse_per_sample)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON; NaN and inf as None)."""

        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        def table(rows: Any) -> Any:
            return None if rows is None else [[num(v) for v in row] for row in rows]

        return {
            "candidates": list(self.candidates),
            "held_out": list(self.held_out),
            "criterion": self.criterion,
            "val_sse_per_sample_v2": table(self.val_sse_per_sample),
            "val_sse_per_sample_mean_v2": [num(_mean(r)) for r in self.val_sse_per_sample],
            "held_out_e_rms_um": table(self.held_out_e_rms_um),
            "scores": [num(v) for v in self.scores()],
            "best_n_hidden": self.best_n_hidden,
            "wall_time_s": self.wall_time_s,
        }


def _mean(values: Sequence[float]) -> float:
    v = np.asarray(values, dtype=float)
    return float(np.mean(v)) if np.all(np.isfinite(v)) else math.inf


def select_memory_capacity(
    trajectories: Sequence[Any],
    tables: Sequence[Any],
    *,
    held_out: Sequence[int] | None = None,
    candidates: Sequence[int] = MEMORY_CANDIDATES,
    track: Callable[[MemoryRBFNetwork, int], float] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    workers: int | None = 1,
    **params: Any,
) -> MemorySelection:
    """Choose the residual network's size by holding out whole trajectories.

    For each held-out trajectory the tail *and* the residual network are fitted to the
    others only (:meth:`MemoryRBFNetwork.fit`) and scored on it: by the closed-loop error
    when ``track`` is given (the geometric mean over the folds, so that each fold counts
    the same whatever its error's scale), else by the mean squared difference between the
    feedforward and the held-out table (V²). A fold whose fit fails scores inf.

    Parameters
    ----------
    trajectories, tables : sequence
        As :meth:`MemoryRBFNetwork.fit` (at least two).
    held_out : sequence of int, optional
        Trajectories to hold out, one fold each (default all).
    candidates : sequence of int, default :data:`MEMORY_CANDIDATES`
        Residual node counts (≥ 0).
    track : callable, optional
        ``track(model, index) -> e_rms`` (µm): the held-out trajectory ``index`` tracked in
        closed loop with the fold's model as feedforward.
    progress : callable, optional
        ``progress(n_hidden, fold, score)`` after each fold (µm or V²), in the order of
        the candidates and folds.
    workers : int or None, default 1
        Processes: 1 fits the folds here, one after the other; more fit them in the
        process-wide pool of that many spawned processes
        (:func:`~piezo_opt.compiled.worker_pool`; ``track`` and the data are pickled to
        it: ``track`` must then be a picklable object, e.g. an instance of a module-level
        class; a fold that cannot run there is fitted here); None takes the CPUs the
        other processes leave idle now. Each fold runs with one BLAS thread, so the
        result is the same bits with any number of workers.
    **params
        Other :class:`MemoryRBFNetwork` hyper-parameters (``samples_per_trajectory``,
        ``max_iter``, ``compress``, …).

    Returns
    -------
    MemorySelection
        The curve and the choice.

    Raises
    ------
    ValueError
        For fewer than two trajectories, bad folds or candidates, or every fit failing.
    """
    t0 = time.perf_counter()
    trajs, tabs = list(trajectories), list(tables)
    if len(trajs) < 2 or len(tabs) != len(trajs):
        raise ValueError(
            f"cross-validation needs at least two trajectories with one table each, got "
            f"{len(trajs)} and {len(tabs)}"
        )
    folds = list(range(len(trajs))) if held_out is None else [int(i) for i in held_out]
    if not folds or any(not 0 <= i < len(trajs) for i in folds):
        raise ValueError(f"held_out must index the {len(trajs)} trajectories, got {held_out}")
    cands = [int(c) for c in candidates]
    if not cands or any(c < 0 for c in cands):
        raise ValueError(f"candidates must be node counts >= 0, got {list(candidates)}")
    tasks = [(j, g) for j in cands for g in folds]
    results = _run_folds(trajs, tabs, tasks, track, params, workers)
    v2_rows, cl_rows = [], []
    for j in cands:
        v2, cl = [], []
        for g in folds:
            v2_g, cl_g = results[j, g]
            v2.append(v2_g)
            cl.append(cl_g)
            if progress is not None and math.isfinite(v2_g):
                progress(j, g, cl_g if track is not None else v2_g)
        v2_rows.append(tuple(v2))
        cl_rows.append(tuple(cl))
    sel = MemorySelection(
        tuple(cands),
        tuple(folds),
        tuple(v2_rows),
        tuple(cl_rows) if track is not None else None,
        "closed-loop" if track is not None else "V2",
        cands[0],
        0.0,
    )
    scores = sel.scores()
    if not np.isfinite(scores).any():
        raise ValueError("every cross-validation fit of the memory network failed")
    best = min(range(len(cands)), key=lambda k: (scores[k], cands[k]))
    return replace(sel, best_n_hidden=cands[best], wall_time_s=time.perf_counter() - t0)


def _memory_fold(
    trajs: list[Any],
    tabs: list[Any],
    j: int,
    g: int,
    track: Callable[[MemoryRBFNetwork, int], float] | None,
    params: dict[str, Any],
) -> tuple[float, float]:
    """Fit the fold without trajectory ``g`` (residual of ``j`` nodes) and score it.

    Returns (held-out V², closed-loop e_rms µm or NaN without ``track``); (NaN, NaN) if the
    fit fails. Runs with one BLAS thread: the same bits here and in a pool's process.
    """
    keep = [i for i in range(len(trajs)) if i != g]
    with single_threaded_blas():
        model = MemoryRBFNetwork(j, **params)
        try:
            model.fit([trajs[i] for i in keep], [tabs[i] for i in keep])
        except FitError:
            return math.nan, math.nan
        idx, u = last_rows(trajs[g], tabs[g], f"table {g}")
        e = u - model.predict(trajs[g].features())[idx]
        cl = float(track(model, g)) if track is not None else math.nan
    return float(e @ e) / e.size, cl


def _run_folds(
    trajs: list[Any],
    tabs: list[Any],
    tasks: list[tuple[int, int]],
    track: Callable[[MemoryRBFNetwork, int], float] | None,
    params: dict[str, Any],
    workers: int | None,
) -> dict[tuple[int, int], tuple[float, float]]:
    """Every fold ``(j, g)`` of ``tasks``, here or in the worker pool, by key."""
    n = worker_count(workers, len(tasks))
    # in the pool the largest residuals first (the longest fits: the processes finish
    # together); here in the order given
    order = list(tasks) if n == 1 else sorted(tasks, key=lambda t: -t[0])
    calls = {t: (trajs, tabs, *t, track, params) for t in order}
    return run_tasks(_memory_fold, calls, n)
