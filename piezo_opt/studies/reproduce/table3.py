"""Table III: every controller on the Table III sines, its metrics and its Markdown table."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import PeriodicILC
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.sessions import run_sessions
from piezo_opt.paper import PAPER_TABLE3, TABLE3_FREQS_HZ
from piezo_opt.signals import trajectories
from piezo_opt.studies.generalisation import MEMORY_ROW
from piezo_opt.studies.reproduce.context import StudyContext, table3_reference
from piezo_opt.studies.reproduce.learning import Filters, online_learning, online_session

__all__ = [
    "PAPER_NETWORK_ROW",
    "Runner",
    "Table3Metrics",
    "ilc_then_track",
    "markdown_table3",
    "metrics_of",
    "online_then_track",
    "saturated_fractions",
    "table3",
    "table3_metrics",
]

#: Table III row of the paper's network size beside the chosen one.
PAPER_NETWORK_ROW = "OfflineRBFNN(4-15-1)+FB"

#: A Table III controller: ``run(trajectory) -> TrackingResult``.
Runner = Callable[[trajectories.Trajectory], TrackingResult]


def metrics_of(result: TrackingResult) -> dict[str, float]:
    """``{e_max_um, e_rms_um}`` of a run (true position where the plant knows it)."""
    return {"e_max_um": result.e_max_um, "e_rms_um": result.e_rms_um}


@dataclass(frozen=True)
class Table3Metrics:
    """Table III's errors: ``cells[controller][f"{f:g}"] = {e_max_um, e_rms_um}`` (µm).

    Attributes
    ----------
    cells : dict
        Per controller (in the order they ran) and frequency key, the maximum and rms
        tracking error over the last period (µm).
    """

    cells: dict[str, dict[str, dict[str, float]]]

    def to_dict(self) -> dict[str, Any]:
        """Return the ``table3`` entry of ``metrics.json`` (a copy)."""
        return {c: {f: dict(m) for f, m in per.items()} for c, per in self.cells.items()}


def table3(
    ctx: StudyContext,
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ,
    *,
    extra: dict[str, Runner] | None = None,
) -> dict[str, dict[str, TrackingResult]]:
    """Track the Table III sines with every controller.

    Parameters
    ----------
    ctx : StudyContext
        From :func:`~piezo_opt.studies.reproduce.context.prepare`.
    freqs_hz : sequence of float
        Sine frequencies (Hz).
    extra : dict, optional
        More controllers: name → ``run(trajectory) -> TrackingResult``.

    Returns
    -------
    dict
        ``results[controller][f"{freq:g}"]`` = TrackingResult.
    """
    runners = {**_offline_runners(ctx), **(extra or {})}
    out: dict[str, dict[str, TrackingResult]] = {name: {} for name in runners}
    for f in freqs_hz:
        traj = table3_reference(ctx, f)
        for name, run in runners.items():
            out[name][f"{f:g}"] = run(traj)
    return out


def _offline_runners(ctx: StudyContext) -> dict[str, Runner]:
    """Return the Table III rows that need no learning: PID, IFF, IFF+FB and the offline models."""
    plant = ctx.plant

    def with_pid(feedforward: Any) -> Runner:
        return lambda tr: simulate(plant, tr, feedforward, ctx.pid(), seed=ctx.seed)

    runners: dict[str, Runner] = {
        "PID": with_pid(None),
        "IFF": lambda tr: simulate(
            plant, tr, ctx.baselines.iff.feedforward(tr), None, seed=ctx.seed
        ),
        "IFF+FB": lambda tr: simulate(
            plant, tr, ctx.baselines.iff_fb.feedforward(tr), ctx.pid(), seed=ctx.seed
        ),
        "OfflineRBFNN+FB": with_pid(ctx.network),
    }
    if ctx.paper_network is not None:
        runners[PAPER_NETWORK_ROW] = with_pid(ctx.paper_network)
    if ctx.memory_network is not None:
        runners[MEMORY_ROW] = with_pid(ctx.memory_network)
    return runners


def table3_metrics(results: dict[str, dict[str, TrackingResult]]) -> Table3Metrics:
    """Return Table III's errors (µm) from :func:`table3` results."""
    return Table3Metrics(
        {c: {f: metrics_of(r) for f, r in runs.items()} for c, runs in results.items()}
    )


def saturated_fractions(results: dict[str, dict[str, TrackingResult]]) -> dict[str, Any]:
    """``[controller][f"{f:g}"]`` fraction of saturated samples (-) of :func:`table3` results."""
    return {
        c: {f: r.n_saturated / r.u.size for f, r in runs.items()} for c, runs in results.items()
    }


def markdown_table3(metrics: dict[str, Any]) -> str:
    """Table III as Markdown: ours beside the paper's (µm), from ``Table3Metrics.to_dict()``."""
    freqs = list(next(iter(metrics.values())))
    lines = [
        "| f (Hz) | controller | e_max (µm) | e_rms (µm) | paper e_max | paper e_rms |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for f in freqs:
        for c, per in metrics.items():
            m = per[f]
            paper = PAPER_TABLE3.get(c, {}).get(f)
            p = f"{paper[0]:.4f} | {paper[1]:.4f}" if paper else "– | –"
            lines.append(f"| {f} | {c} | {m['e_max_um']:.4f} | {m['e_rms_um']:.4f} | {p} |")
    return "\n".join(lines)


def _for_period(filters: Filters, traj: trajectories.Trajectory) -> LearningFilter:
    return filters[f"{1.0 / traj.period_s:g}"][0]


def ilc_then_track(ctx: StudyContext, filters: Filters) -> Runner:
    """Table III runner of ILC+FB: plain periodic ILC run to run, then track with its table.

    Parameters
    ----------
    ctx : StudyContext
        The study.
    filters : dict
        Learning filters by frequency key (:data:`~piezo_opt.studies.reproduce.learning.Filters`).

    Returns
    -------
    callable
        ``run(trajectory) -> TrackingResult``.
    """

    def run(traj: trajectories.Trajectory) -> TrackingResult:
        ilc = PeriodicILC(
            ctx.settings.online_runs,
            learning_filter=_for_period(filters, traj),
            fresh_noise=False,  # release 0.2's protocol (docs/design.md §8)
        )
        ilc.run(ctx.plant, traj, ctx.pid(), seed=ctx.seed)
        return simulate(ctx.plant, traj, ilc.feedforward_, ctx.pid(), seed=ctx.seed)

    return run


def online_then_track(ctx: StudyContext, filters: Filters, freqs_hz: Sequence[float]) -> Runner:
    """Table III runner of OnlineRBFNN+FB: learn run to run, then track with the best network.

    The first call learns on the Table III sine of every frequency of ``freqs_hz`` (Hz; the
    keys of ``filters`` are their ``:g`` text, which rounds them) at once
    (:func:`~piezo_opt.learning.sessions.run_sessions`: on the idle CPUs, the same bits as one
    session after the other).

    Parameters
    ----------
    ctx : StudyContext
        The study.
    filters : dict
        Learning filters by frequency key (:data:`~piezo_opt.studies.reproduce.learning.Filters`).
    freqs_hz : sequence of float
        The Table III frequencies (Hz).

    Returns
    -------
    callable
        ``run(trajectory) -> TrackingResult``.
    """
    learned: dict[str, RunToRunLearner] = {}

    def run(traj: trajectories.Trajectory) -> TrackingResult:
        if not learned:
            keys = [f"{f:g}" for f in freqs_hz]
            jobs = [
                online_session(
                    ctx,
                    table3_reference(ctx, float(f)),
                    n_runs=ctx.settings.online_runs,
                    learning_filter=filters[key][0],
                )
                for f, key in zip(freqs_hz, keys, strict=True)
            ]
            learned.update(zip(keys, run_sessions(jobs, workers=ctx.workers), strict=True))
        learner = learned[f"{1.0 / traj.period_s:g}"]
        if not np.array_equal(learner.last_result_.trajectory.r, traj.r):
            _, learner = online_learning(
                ctx,
                traj,
                n_runs=ctx.settings.online_runs,
                learning_filter=_for_period(filters, traj),
            )
        return simulate(ctx.plant, traj, learner.feedforward_, ctx.pid(), seed=ctx.seed)

    return run
