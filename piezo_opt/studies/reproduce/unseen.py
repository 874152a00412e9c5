"""The generalisation study on a study context: references absent from the training.

The references and their scoring live in :mod:`piezo_opt.studies.generalisation`; this module
runs them on a :class:`~piezo_opt.studies.reproduce.context.StudyContext` and returns a
:class:`~piezo_opt.studies.generalisation.GeneralisationResult`.
"""

from __future__ import annotations

from collections.abc import Sequence

from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.studies.generalisation import (
    GeneralisationResult,
    check_trajectories,
    evaluate_unseen,
    unseen_trajectories,
)
from piezo_opt.studies.reproduce.context import StudyContext, settled_periods
from piezo_opt.studies.reproduce.settings import Progress, say

__all__ = ["generalisation_study"]


def generalisation_study(
    ctx: StudyContext,
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ,
    *,
    n_runs: int | None = None,
    check: bool = False,
    progress: Progress | None = None,
) -> GeneralisationResult:
    """Track references the offline network never saw, at run 1, with every controller.

    The references of :func:`~piezo_opt.studies.generalisation.unseen_trajectories` (fewer in
    quick mode), each run for :func:`~piezo_opt.studies.reproduce.context.settled_periods`
    cycles (at least 2 covering 0.1 s), are scored by
    :func:`~piezo_opt.studies.generalisation.evaluate_unseen`: PID, IFF+FB, OfflineRBFNN+FB
    and ILC+FB at run 1, ILC+FB after ``n_runs`` runs (default ``settings.online_runs``) on
    each, and the targets' verdicts.

    Parameters
    ----------
    ctx : StudyContext
        From :func:`~piezo_opt.studies.reproduce.context.prepare`.
    freqs_hz : sequence of float
        The training (Table III) frequencies (Hz): the sine variants run at their median.
    n_runs : int, optional
        ILC runs per reference.
    check : bool, default False
        Run the second set, :func:`~piezo_opt.studies.generalisation.check_trajectories`,
        instead (``freqs_hz`` and quick mode do not change it).
    progress : callable, optional
        Receives one line per reference.

    Returns
    -------
    GeneralisationResult
        The metrics (``to_dict()``: ``trajectories``, ``targets``, ``ilc_runs``,
        ``line_fraction``, ``skipped``).
    """

    def periods(f: float) -> int:
        return settled_periods(ctx, f, table3_periods(f))

    if check:
        cases, skipped = check_trajectories(ctx.plant, periods=periods)
    else:
        cases, skipped = unseen_trajectories(
            ctx.plant, freqs_hz=freqs_hz, periods=periods, quick=ctx.quick
        )
    runs = ctx.settings.online_runs if n_runs is None else n_runs
    say(progress, f"generalisation: {len(cases)} unseen references (ILC+FB: {runs} runs)")
    return evaluate_unseen(ctx, cases, n_runs=runs, skipped=skipped, progress=progress)
