"""The generalisation study on a study context: references absent from the training.

The references and their scoring live in :mod:`piezo_opt.studies.generalisation`; this module
runs them on a :class:`~piezo_opt.studies.reproduce.context.StudyContext` and returns a
:class:`GeneralisationResult`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.studies.generalisation import (
    check_trajectories,
    evaluate_unseen,
    unseen_trajectories,
)
from piezo_opt.studies.reproduce.context import StudyContext
from piezo_opt.studies.reproduce.references import settled_periods
from piezo_opt.studies.reproduce.settings import Progress, say

__all__ = [
    "GeneralisationResult",
    "generalisation_study",
]


@dataclass(frozen=True)
class GeneralisationResult:
    """Every controller on references the offline network never saw (e_rms, e_max in µm).

    Attributes
    ----------
    trajectories : dict
        Per reference key: ``controllers[name] = {e_rms_um, e_max_um, saturated_fraction}``
        (None for ``'ILC+FB learned'`` when the ILC cannot run, with ``ilc_note``),
        ``verdicts``, ``note``, ``period_samples``, ``periods_per_cycle``
        (:func:`~piezo_opt.studies.generalisation.evaluate_unseen`).
    targets : dict
        Each verdict over all references (bool).
    ilc_runs : int
        Runs of the ILC on each reference.
    line_fraction : float
        Central fraction of a raster line the metrics cover (-).
    skipped : dict
        ``{key: reason}`` of the references not run.
    """

    trajectories: dict[str, Any]
    targets: dict[str, bool]
    ilc_runs: int
    line_fraction: float
    skipped: dict[str, str]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GeneralisationResult:
        """Build from :func:`~piezo_opt.studies.generalisation.evaluate_unseen`'s dict."""
        return cls(
            data["trajectories"],
            data["targets"],
            data["ilc_runs"],
            data["line_fraction"],
            data["skipped"],
        )

    def to_dict(self) -> dict[str, Any]:
        """Return the ``generalisation`` entry of ``metrics.json``."""
        return {
            "trajectories": self.trajectories,
            "targets": self.targets,
            "ilc_runs": self.ilc_runs,
            "line_fraction": self.line_fraction,
            "skipped": self.skipped,
        }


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
    quick mode), each run for :func:`~piezo_opt.studies.reproduce.references.settled_periods`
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
    metrics = evaluate_unseen(ctx, cases, n_runs=runs, skipped=skipped, progress=progress)
    return GeneralisationResult.from_dict(metrics)
