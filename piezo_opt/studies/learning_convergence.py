"""Learning convergence: predicted against measured run-to-run contraction of the learner.

On the built-in stage with the designed PI + notch, :func:`learning_convergence` starts the
run-to-run learner from the network of its first run
(:func:`~piezo_opt.learning.measured.warm_start`) at each sine frequency and, for each
setting of the learning rate in :data:`CASES`, predicts the contraction ``ρ = |1 − L T|``
(and its harmonic-coupled form) with
:func:`~piezo_opt.learning.convergence.convergence_check`, then measures the learning curve
with the learner's stops switched off (:func:`~piezo_opt.learning.measured.predict_and_measure`):

* ``default``: η 'auto' (step fraction 0.5), 300 epochs per run;
* ``too large, 1 epoch``: step fraction 1.25 (2.5× the default rates), one epoch: the step
  overshoots the fit but lowers the run's loss, so the learner's loss check accepts it;
* ``far too large``: η = 1000 on every group, 300 epochs: the inner iteration diverges and
  the learner's loss check halves η six times and then keeps the network.

:func:`run_learning_convergence` writes ``convergence.json`` (every check and comparison) and
``convergence.png`` (ρ against frequency, the measured ratios at the fundamental);
:func:`format_case` is one line of the printed table (column n: the leading ratios made at
the predicted rates, before the learner's loss check halves η; the measured verdict uses
those).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from piezo_opt.control.design import FeedbackDesign, design_for_stage
from piezo_opt.io import save_figure, write_json
from piezo_opt.learning.convergence import ConvergenceCheck
from piezo_opt.learning.curve import LearningCurve
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.measured import (
    ContractionComparison,
    measured_contraction,
    predict_and_measure,
    warm_start,
)
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.learning import plot_convergence_panels
from piezo_opt.signals import trajectories

__all__ = [
    "CASES",
    "TABLE_HEADER",
    "ConvergenceCase",
    "ConvergenceStudy",
    "format_case",
    "learning_convergence",
    "run_learning_convergence",
]

#: Learner settings compared (besides network, n_runs and the switched-off stops).
CASES: dict[str, dict[str, Any]] = {
    "default": {},
    "too large, 1 epoch": {"epochs": 1, "step_fraction": 1.25},
    "far too large": {"eta": (1e3, 1e3, 1e3)},
}

#: Header of the table of :func:`format_case` lines.
TABLE_HEADER = (
    f"{'f (Hz)':>7}  {'case':<20} {'ρ max':>7} {'coupled':>8} {'predicted':>10} "
    f"{'1st ratio':>9} | {'measured ratios':<36} {'n':>2} {'measured':>10}"
)


@dataclass(frozen=True)
class ConvergenceCase:
    """One learner setting at one frequency: the prediction, the session and their comparison.

    Attributes
    ----------
    freq_hz : float
        Sine frequency (Hz).
    case : str
        Key of :data:`CASES`.
    settings : dict
        The learner settings of the case.
    check : ConvergenceCheck
        The prediction.
    curve : LearningCurve
        The measured session.
    comparison : ContractionComparison
        The two compared.
    """

    freq_hz: float
    case: str
    settings: dict[str, Any]
    check: ConvergenceCheck
    curve: LearningCurve
    comparison: ContractionComparison

    @property
    def measured_ratios(self) -> list[float]:
        """Run-to-run e_rms ratios of the session (-)."""
        return [float(r) for r in measured_contraction(self.curve)]

    def to_dict(self) -> dict[str, Any]:
        """Plain data (one entry of ``convergence.json``'s ``cases``)."""
        return {
            "freq_hz": self.freq_hz,
            "case": self.case,
            "settings": {
                k: list(v) if isinstance(v, tuple) else v for k, v in self.settings.items()
            },
            "comparison": self.comparison.to_dict(),
            "curve": self.curve.to_dict(),
            "check": self.check.to_dict(),
        }


@dataclass(frozen=True)
class ConvergenceStudy:
    """What :func:`learning_convergence` measured.

    Attributes
    ----------
    seed : int
        Seed of the learner and the noise.
    runs : int
        Runs per learning curve.
    periods : int
        Sine periods per run.
    freqs_hz : tuple of float
        Sine frequencies (Hz).
    design : FeedbackDesign
        The loop of the runs.
    cases : tuple of ConvergenceCase
        Per frequency, per :data:`CASES` entry, in that order.
    """

    seed: int
    runs: int
    periods: int
    freqs_hz: tuple[float, ...]
    design: FeedbackDesign
    cases: tuple[ConvergenceCase, ...]

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the content of ``convergence.json``)."""
        settings = {
            "seed": self.seed,
            "runs": self.runs,
            "periods": self.periods,
            "freqs_hz": list(self.freqs_hz),
            "feedback": self.design.to_dict(),
        }
        return {"settings": settings, "cases": [c.to_dict() for c in self.cases]}

    def figure(self) -> Any:
        """Return ρ against frequency with the measured ratios, one panel per frequency."""
        panels = []
        for f in self.freqs_hz:
            sel = [c for c in self.cases if c.freq_hz == f]
            panels.append(
                (
                    f"{f:g} Hz sine, {self.periods} periods",
                    {c.case: c.check for c in sel},
                    {c.case: c.measured_ratios for c in sel},
                )
            )
        return plot_convergence_panels(panels)


def _check_sizes(runs: int, periods: int, freqs_hz: Sequence[float]) -> tuple[float, ...]:
    if runs < 2:
        raise ValueError(f"runs must be >= 2 (a ratio needs two runs), got {runs}")
    if periods < 2:
        raise ValueError(
            f"periods must be >= 2 (the learner skips the first period), got {periods}"
        )
    freqs = tuple(freqs_hz)
    if not freqs or not all(math.isfinite(f) and f > 0 for f in freqs):
        raise ValueError(f"freqs_hz must be finite frequencies > 0 Hz, got {freqs}")
    return freqs


def learning_convergence(
    *,
    seed: int = 0,
    runs: int = 6,
    freqs_hz: Sequence[float] = (10.0, 100.0),
    periods: int = 3,
    progress: Callable[[ConvergenceCase], None] | None = None,
) -> ConvergenceStudy:
    """Predict and measure the learner's contraction for every case and frequency.

    Parameters
    ----------
    seed : int, default 0
        Seed of the stage noise, the learner and the runs.
    runs : int, default 6
        Runs per learning curve (≥ 2).
    freqs_hz : sequence of float, default (10, 100)
        Sine frequencies (Hz).
    periods : int, default 3
        Sine periods per run (≥ 2: the learner skips the first).
    progress : callable, optional
        Receives each :class:`ConvergenceCase` as it is measured.

    Returns
    -------
    ConvergenceStudy
        The loop, and per frequency and case the check, the curve and their comparison.
    """
    freqs = _check_sizes(runs, periods, freqs_hz)
    stage = PiezoStage(seed=seed)
    design = design_for_stage(stage)
    pid = design.controller()
    cases = []
    for f_hz in freqs:
        traj = trajectories.sine(f_hz, n_periods=periods, fs_hz=stage.fs)
        network, _ = warm_start(stage, traj, pid, seed=seed)
        for name, settings in CASES.items():
            learner = RunToRunLearner(
                fresh_noise=False,  # release 0.2's protocol: one noise realisation
                target="paper",
                network=network,
                n_runs=runs,
                rise_tol=1e9,  # the divergence guard off (finite: the curve stays JSON)
                rtol=0.0,
                seed=seed,
                **settings,
            )
            check, curve, comparison = predict_and_measure(stage, pid, traj, learner, seed=seed)
            case = ConvergenceCase(f_hz, name, settings, check, curve, comparison)
            cases.append(case)
            if progress is not None:
                progress(case)
    return ConvergenceStudy(seed, runs, periods, freqs, design, tuple(cases))


def format_case(case: ConvergenceCase) -> str:
    """One line of the table under :data:`TABLE_HEADER`: predicted against measured."""
    check, comparison = case.check, case.comparison
    ratios = " ".join(f"{r:.3f}" for r in case.measured_ratios)
    return (
        f"{case.freq_hz:>7g}  {case.case:<20} {check.contraction:>7.3f} "
        f"{check.coupled_contraction:>8.3f} {check.verdict:>10} "
        f"{comparison.predicted_first_ratio:>9.3f} | "
        f"{ratios:<36} "
        f"{comparison.ratios_at_predicted_rates:>2} {comparison.measured_verdict:>10}"
    )


def run_learning_convergence(out_dir: str | Path, **kwargs: Any) -> ConvergenceStudy:
    """Run :func:`learning_convergence` and write ``convergence.json`` and ``convergence.png``.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder.
    **kwargs
        As in :func:`learning_convergence`.

    Returns
    -------
    ConvergenceStudy
        What was written.
    """
    out = Path(out_dir)
    study = learning_convergence(**kwargs)
    write_json(out / "convergence.json", study.to_dict(), kind="convergence")
    save_figure(study.figure(), out / "convergence.png")
    return study
