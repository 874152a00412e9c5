"""One unit of the robustness study: the stage drawn, its tracking and learning rows."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.loop import analyse_loop
from piezo_opt.control.robust import slope_extreme_models
from piezo_opt.learning.curve import LearningCurve
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import PeriodicILC, predicted_contraction
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.measured import predict_and_measure
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plant.variation import draw_stage
from piezo_opt.signals import trajectories
from piezo_opt.studies.robustness.bundle import NominalBundle
from piezo_opt.studies.robustness.config import (
    CONTROLLERS,
    FIXED_FEEDFORWARD,
    ILC_CONTROLLER,
    ONLINE_CONTROLLER,
    PAPER_CONTROLLER,
    REJECTED_CONTROLLER,
    REJECTED_GAMMA,
    VERDICT_CUT,
    VERDICT_RISE_TOL,
    RobustnessConfig,
    freq_key,
)
from piezo_opt.sweep.journal import Case

__all__ = ["evaluate_stage", "learning_verdict", "stage_cases"]


def stage_cases(config: RobustnessConfig) -> list[Case]:
    """One case per perturbed stage: ``stage-0000`` … with its index as the only param."""
    width = max(4, len(str(config.n_stages - 1)))
    return [Case(f"stage-{i:0{width}d}", {"stage_index": i}) for i in range(config.n_stages)]


def _tracking_rows(
    stage: PiezoStage, bundle: NominalBundle, config: RobustnessConfig
) -> list[dict[str, Any]]:
    rows = []
    for f in config.freqs_hz:
        traj = trajectories.sine(f, fs_hz=stage.fs)
        for name in CONTROLLERS:
            ff = bundle.feedforward_v[name][freq_key(f)] if name in FIXED_FEEDFORWARD else None
            fb = bundle.design.controller() if FIXED_FEEDFORWARD.get(name, True) else None
            res = simulate(stage, traj, ff, fb, seed=config.seed)
            rows.append(
                {
                    "controller": name,
                    "freq_hz": float(f),
                    "e_max_um": res.e_max_um,
                    "e_rms_um": res.e_rms_um,
                    "saturated_fraction": res.n_saturated / res.u.size,
                }
            )
    return rows


def learning_verdict(
    e_rms_um: Sequence[float] | np.ndarray,
    *,
    cut: float = VERDICT_CUT,
    rise_tol: float = VERDICT_RISE_TOL,
) -> str:
    """Measured verdict of a learning session from its e_rms per run (µm).

    'contracts' when the last run's e_rms is at most ``cut`` × run 1's and no run exceeds
    the previous one by more than ``rise_tol`` (a monotone session that at least halved the
    error by default); else 'diverges' (the error rose — typically just before a divergence
    guard restored the best run — or did not fall enough).

    Raises
    ------
    ValueError
        For fewer than two runs or e_rms values that are not finite and > 0.
    """
    e = np.asarray(e_rms_um, dtype=float)
    if e.ndim != 1 or e.size < 2:
        raise ValueError(f"a verdict needs the e_rms of at least 2 runs, got {e.size}")
    if not (np.all(np.isfinite(e)) and np.all(e > 0)):
        raise ValueError("e_rms_um must be finite and > 0 µm")
    monotone = bool(np.all(e[1:] <= (1.0 + rise_tol) * e[:-1]))
    return "contracts" if monotone and e[-1] <= cut * e[0] else "diverges"


def _loop_columns(models: Sequence[Any], bundle: NominalBundle) -> dict[str, Any]:
    """Return the nominal loop's stability and margins on this unit, worse slope extreme.

    The unit's discrete linear models at its smallest and largest hysteresis slope
    (:func:`~piezo_opt.control.robust.slope_extreme_models`) are analysed with
    :func:`analyse_loop`; stable means stable at both, the margins are the smaller and the
    |S| peak the larger of the two.
    """
    reps = [analyse_loop(m, bundle.design.gains) for m in models]
    return {
        "loop_stable": all(r.stable for r in reps),
        "loop_gain_margin_db": float(min(r.gain_margin_db for r in reps)),
        "loop_phase_margin_deg": float(min(r.phase_margin_deg for r in reps)),
        "loop_sensitivity_peak_db": float(max(r.sensitivity_peak_db for r in reps)),
    }


def _learning_row(
    name: str,
    freq_hz: float,
    curve: LearningCurve,
    predicted: tuple[str, float],
    filt: LearningFilter | None,
    predicted_first_ratio: float = math.nan,
) -> dict[str, Any]:
    """One learning row: errors per run (µm), verdicts, the filter used."""
    e_rms = np.asarray(curve.e_rms_um, dtype=float)
    ratios = e_rms[1:] / e_rms[:-1]
    return {
        "controller": name,
        "freq_hz": float(freq_hz),
        "e_max_um": float(curve.e_max_um[-1]),
        "e_rms_um": float(e_rms[-1]),
        "e_rms_first_um": float(e_rms[0]),
        "e_rms_best_um": float(e_rms.min()),
        "online_runs": int(e_rms.size),
        "online_stop_reason": str(curve.stop_reason),
        "halved": bool(e_rms[-1] <= VERDICT_CUT * e_rms[0]),
        "max_run_ratio": float(ratios.max()),
        "predicted_verdict": predicted[0],
        "predicted_contraction": predicted[1],
        "predicted_first_ratio": predicted_first_ratio,
        "measured_first_ratio": float(ratios[0]),
        "measured_verdict": learning_verdict(e_rms),
        "filter_gamma": math.nan if filt is None else float(filt.gamma),
        "filter_q_cutoff_hz": math.nan if filt is None else float(filt.q_cutoff_hz),
    }


def _filter_prediction(
    filt: LearningFilter, models: Sequence[Any], feedback: Any
) -> tuple[str, float]:
    """Verdict of the filter's check on the unit's models: ('contracts' | 'diverges', max)."""
    try:
        _, worst = predicted_contraction(filt, models, feedback)
    except ValueError as exc:  # this unit's linear loop is unstable
        return f"not predicted: {exc}", math.nan
    return ("contracts" if worst < 1.0 else "diverges"), worst


def _online_rows(
    stage: PiezoStage, models: Sequence[Any], bundle: NominalBundle, config: RobustnessConfig
) -> list[dict[str, Any]]:
    """Return the unit's learning rows.

    The filtered learner and ILC+FB at every online frequency; at the highest also the
    paper's target and the filter with γ = :data:`REJECTED_GAMMA`.
    """
    rows = []
    gains = bundle.design.gains
    for f in config.online_freqs_hz:
        traj = trajectories.sine(f, n_periods=config.online_periods, fs_hz=stage.fs)
        filt = bundle.learning_filter(f)
        filters = [(ONLINE_CONTROLLER, filt)]
        if f == max(config.online_freqs_hz):
            filters.append((REJECTED_CONTROLLER, filt.with_gamma(REJECTED_GAMMA)))
        for name, flt in filters:
            learner = RunToRunLearner(
                fresh_noise=False,  # release 0.2's protocol: one noise realisation
                target="filtered",
                learning_filter=flt,
                network=bundle.network_model(),
                init="refit",
                n_runs=config.online_runs,
                seed=config.seed,
                epochs=config.online_epochs,
            )
            curve = learner.run(stage, traj, bundle.design.controller(), seed=config.seed)
            predicted = _filter_prediction(flt, models, gains)
            rows.append(_learning_row(name, f, curve, predicted, flt))
        ilc = PeriodicILC(config.online_runs, learning_filter=filt, fresh_noise=False)
        curve = ilc.run(stage, traj, bundle.design.controller(), seed=config.seed)
        predicted = _filter_prediction(filt, models, gains)
        rows.append(_learning_row(ILC_CONTROLLER, f, curve, predicted, filt))
        if f == max(config.online_freqs_hz):
            rows.append(_paper_row(stage, traj, bundle, config))
    return rows


def _paper_row(
    stage: PiezoStage, traj: Any, bundle: NominalBundle, config: RobustnessConfig
) -> dict[str, Any]:
    """Return the row of the unit's network learner under the paper's target.

    The prediction is the convergence check's
    (:func:`~piezo_opt.learning.measured.predict_and_measure`): its 'contracts' is
    'contracts', its 'diverges' and 'stalls' are 'diverges' (not a contraction) for the
    two-class confusion matrix.
    """
    f = 1.0 / traj.period_s
    learner = RunToRunLearner(
        fresh_noise=False,  # release 0.2's protocol: one noise realisation
        target="paper",
        network=bundle.network_model(),
        n_runs=config.online_runs,
        seed=config.seed,
        epochs=config.online_epochs,
    )
    pid = bundle.design.controller()
    try:
        check, curve, cmp = predict_and_measure(
            stage, pid, traj, learner, controller=bundle.design.gains, seed=config.seed
        )
        verdict = "contracts" if check.verdict == "contracts" else "diverges"
        predicted = (verdict, float(check.contraction))
        first = cmp.predicted_first_ratio
    except (ValueError, RuntimeError) as exc:  # e.g. this unit's linear loop is unstable
        curve = learner.run(stage, traj, pid, seed=config.seed)
        predicted, first = (f"not predicted: {exc}", math.nan), None
    first = float(first) if first is not None and math.isfinite(first) else math.nan
    return _learning_row(PAPER_CONTROLLER, f, curve, predicted, None, first)


def evaluate_stage(case: Case, bundle: NominalBundle, config: RobustnessConfig) -> list[dict]:
    """Evaluate the nominal controllers (and per-unit online learning) on one drawn stage.

    Parameters
    ----------
    case : Case
        ``params["stage_index"]`` selects the draw.
    bundle : NominalBundle
        The nominal controllers.
    config : RobustnessConfig
        Study settings.

    Returns
    -------
    list of dict
        One row per controller × frequency: e_max_um, e_rms_um (µm, last period, true
        position; of the last run for a learner), saturated_fraction, the drawn stage
        parameters (units in their names) and the nominal loop's stability and margins on
        this unit (dB, deg); learning rows (:data:`LEARNING_CONTROLLERS` per online
        frequency, :data:`PAPER_CONTROLLER` and :data:`REJECTED_CONTROLLER` at the highest)
        also carry the first / best e_rms (µm), ``halved`` (last ≤ half of run 1), the
        largest run-to-run ratio, the predicted verdict and contraction, the measured verdict
        (:func:`learning_verdict`), the first-run error ratios (predicted for the paper row
        only) and the filter's γ and ``Q`` cut-off (Hz).
    """
    params, drawn = draw_stage(
        config.variation, bundle.nominal, config.seed, int(case.params["stage_index"])
    )
    stage = PiezoStage(params=params, seed=config.seed)
    models = slope_extreme_models(stage.params)
    drawn = {**drawn, **_loop_columns(models, bundle)}
    rows = _tracking_rows(stage, bundle, config)
    if config.online_runs:
        rows += _online_rows(stage, models, bundle, config)
    return [{**drawn, **row} for row in rows]
