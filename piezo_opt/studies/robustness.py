"""Robustness over unit-to-unit stage variation: Table III on perturbed stages.

A lab builds many stages and each differs (resonance, damping, hysteresis, creep, amplifier
lag, load). This study designs and trains every Table III controller **once on the nominal
stage** (:func:`nominal_bundle`: the designed loop, the identified IFF and IFF+FB
feedforwards, the offline RBF network, and one robust learning filter per online frequency,
``L = γ·(P̂·Ŝ)⁻¹`` and ``Q`` designed over the nominal loop's model set, docs/design.md §8)
and evaluates them unchanged on N stages drawn by :func:`piezo_opt.plant.variation.draw_stage`.

Optionally each unit also learns run to run, as a unit in the field would:
``OnlineRBFNN+FB`` (the network learner with the filtered target, from the nominal network
re-placed on the trajectory at its first learning run) and ``ILC+FB`` (plain periodic ILC of
``u_ff``), both through the bundle's filter. At the highest online frequency the same unit
also runs under the paper's target (``OnlineRBFNN+FB, paper target``, Algorithm 2) and with
the filter's γ replaced by :data:`REJECTED_GAMMA` (``OnlineRBFNN+FB, γ=2``, same ``Q``).
Every learning row carries a predicted verdict from the unit's own linear models at its
slope extremes (:func:`~piezo_opt.control.robust.slope_extreme_models`): for the filtered
rows the filter's check ``max |Q|·|1 − γ·P·S/(P̂·Ŝ)|`` over harmonics and models
(:func:`~piezo_opt.learning.ilc.predicted_contraction`, 'contracts' below 1), for the paper
row the convergence check of :mod:`piezo_opt.learning.convergence`; and a measured verdict
(:func:`learning_verdict`). :func:`confusion_matrix` compares them.

One case is one stage; its rows (one per controller × frequency) carry the drawn stage
parameters. :func:`run_robustness` maps the cases with :func:`piezo_opt.sweep.runner.run_sweep`
(process pool or Dask, journal, resume), then writes the tidy table ``robustness.csv``,
``robustness_summary.json`` (median / 95th percentile / max e_rms per controller and
frequency, the stage parameter that matters most, the learners' success rates, the
confusion matrix of the verdicts) and the figures.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import FeedbackDesign
from piezo_opt.control.loop import analyse_loop
from piezo_opt.control.robust import slope_extreme_models
from piezo_opt.io import save_figure, write_json
from piezo_opt.learning.curve import LearningCurve
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import (
    PeriodicILC,
    filter_for_trajectory,
    predicted_contraction,
)
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.measured import predict_and_measure
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.stage import PiezoStage, StageParams
from piezo_opt.plant.variation import StageVariation, draw_stage
from piezo_opt.plotting.robustness import (
    plot_error_distributions,
    plot_error_vs_parameter,
    plot_online_recovery,
)
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce import prepare, table3, table3_metrics
from piezo_opt.sweep.journal import Case, code_fingerprint
from piezo_opt.sweep.results import SweepResult
from piezo_opt.sweep.runner import run_sweep

__all__ = [
    "CONFUSION_CONTROLLERS",
    "CONTROLLERS",
    "ILC_CONTROLLER",
    "LEARNING_CONTROLLERS",
    "ONLINE_CONTROLLER",
    "PAPER_CONTROLLER",
    "REJECTED_CONTROLLER",
    "REJECTED_GAMMA",
    "NominalBundle",
    "RobustnessConfig",
    "confusion_matrix",
    "evaluate_stage",
    "learning_verdict",
    "markdown_summary",
    "nominal_bundle",
    "robustness_sweep",
    "run_robustness",
    "stage_cases",
    "summarise",
]


#: Table III controllers evaluated on every stage (designed once, on the nominal stage).
CONTROLLERS = ("PID", "IFF", "IFF+FB", "OfflineRBFNN+FB")


#: Rows of each unit's own network learner (filtered target, the bundle's learning filter).
ONLINE_CONTROLLER = "OnlineRBFNN+FB"

#: Rows of each unit's plain periodic ILC + feedback (the bundle's learning filter).
ILC_CONTROLLER = "ILC+FB"

#: Rows of the unit's network learner under the paper's target (highest online frequency).
PAPER_CONTROLLER = "OnlineRBFNN+FB, paper target"

#: Learning gain of the rows whose filter keeps ``Q`` but has a γ the check rejects.
REJECTED_GAMMA = 2.0

#: Rows of the unit's filtered network learner with γ = :data:`REJECTED_GAMMA`.
REJECTED_CONTROLLER = "OnlineRBFNN+FB, γ=2"

#: Learning rows at every online frequency.
LEARNING_CONTROLLERS = (ONLINE_CONTROLLER, ILC_CONTROLLER)

#: Learning rows of the confusion matrix (the highest online frequency).
CONFUSION_CONTROLLERS = (ONLINE_CONTROLLER, PAPER_CONTROLLER, REJECTED_CONTROLLER)

#: Measured verdict: a session contracts when its last run's e_rms is at most this fraction
#: of run 1's ...
VERDICT_CUT = 0.5

#: ... and no run's e_rms exceeds the previous run's by more than this fraction (-).
VERDICT_RISE_TOL = 0.02


#: Controllers whose feedforward is a fixed signal computed on the nominal stage.
_FEEDFORWARD = {"IFF": False, "IFF+FB": True, "OfflineRBFNN+FB": True}


#: Drawn stage quantities the summary ranks by their influence on the error.
_RANKED_PARAMETERS = (
    "mode_freq_hz",
    "mode_damping",
    "hysteresis_weight_scale_mean",
    "creep_gamma",
    "amplifier_bandwidth_hz",
    "load_mass_ratio",
    "stroke_um",
)


def _fkey(freq_hz: float) -> str:
    return f"{float(freq_hz):g}"


@dataclass(frozen=True)
class RobustnessConfig:
    """Settings of a robustness sweep (everything but the nominal controllers).

    Attributes
    ----------
    n_stages : int
        Perturbed stages drawn (cases).
    seed : int
        Seed of the stage draws, the nominal design and training, and the noise.
    freqs_hz : tuple of float
        Table III sine frequencies (Hz).
    variation : StageVariation
        Ranges of the stage variation.
    online_runs : int
        Runs of each unit's own online learning (0: no online variant).
    online_freqs_hz : tuple of float
        Sine frequencies (Hz) at which each unit learns online; the paper-target and γ = 2
        rows of the confusion matrix are at the highest.
    online_periods : int
        Sine periods per online run.
    online_epochs : int
        Learning epochs per online run.
    quick : bool
        Reduced nominal training (smoke runs, tests).
    """

    n_stages: int = 200
    seed: int = 0
    freqs_hz: tuple[float, ...] = TABLE3_FREQS_HZ
    variation: StageVariation = field(default_factory=StageVariation)
    online_runs: int = 10
    online_freqs_hz: tuple[float, ...] = (50.0, 100.0)
    online_periods: int = 5
    online_epochs: int = 300
    quick: bool = False

    def __post_init__(self) -> None:
        for name in ("n_stages", "online_periods", "online_epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if isinstance(self.online_runs, bool) or not isinstance(self.online_runs, int):
            raise ValueError(f"online_runs must be an integer >= 0, got {self.online_runs!r}")
        if self.online_runs < 0 or self.online_runs == 1:
            raise ValueError(
                f"online_runs must be 0 (no online variant) or >= 2, got {self.online_runs}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        for name in ("freqs_hz", "online_freqs_hz"):
            values = tuple(float(v) for v in getattr(self, name))
            if not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError(f"{name} must be finite frequencies > 0 Hz, got {values}")
            if name == "freqs_hz" and not values:
                raise ValueError("freqs_hz must hold at least one frequency (Hz)")
            object.__setattr__(self, name, values)
        if not isinstance(self.variation, StageVariation):
            raise TypeError(f"variation must be a StageVariation, got {self.variation!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON), e.g. the sweep journal's configuration."""
        data = asdict(self)
        data["variation"] = self.variation.to_dict()
        data["freqs_hz"] = list(self.freqs_hz)
        data["online_freqs_hz"] = list(self.online_freqs_hz)
        return data


@dataclass(frozen=True)
class NominalBundle:
    """The Table III controllers, designed and trained once on the nominal stage.

    Plain data that pickles cheaply to every worker: fixed feedforward signals are
    precomputed per frequency because the nominal controllers do not change per unit.

    Attributes
    ----------
    nominal : StageParams
        The nominal stage.
    design : FeedbackDesign
        The loop designed on the nominal stage (:func:`~piezo_opt.control.design.design_for_stage`).
    freqs_hz : tuple of float
        Frequencies of the precomputed feedforwards (Hz).
    feedforward_v : dict
        ``feedforward_v[controller][f"{f:g}"]``: the feedforward signal (V) of IFF, IFF+FB and
        OfflineRBFNN+FB on the Table III sine at f.
    network : dict
        The offline network, :meth:`RBFNetwork.to_dict` form.
    nominal_metrics : dict
        ``[controller][f"{f:g}"] = {e_max_um, e_rms_um}`` on the nominal stage (µm).
    seed : int
        Seed the bundle was made with.
    learning_filters : dict
        ``learning_filters[f"{f:g}"]``: the robust learning filter for one period of the
        online sine at f, designed once over the nominal loop's model set, in
        :meth:`LearningFilter.to_dict` form (workers do not redesign it).
    filter_reports : dict
        ``filter_reports[f"{f:g}"]``: its γ, ``Q`` cut-off (Hz) and the largest predicted
        contraction over the model set (-).
    """

    nominal: StageParams
    design: FeedbackDesign
    freqs_hz: tuple[float, ...]
    feedforward_v: dict[str, dict[str, np.ndarray]]
    network: dict[str, Any]
    nominal_metrics: dict[str, dict[str, dict[str, float]]]
    seed: int
    learning_filters: dict[str, dict[str, Any]] = field(default_factory=dict)
    filter_reports: dict[str, dict[str, float]] = field(default_factory=dict)

    def fingerprint(self) -> str:
        """SHA-256 of the controllers' data: a resumed sweep must use the same controllers.

        Covers what determines the results (the network's parameters, the loop design, the
        feedforward signals), not the training's fit report (it holds a wall time).
        """
        h = hashlib.sha256()
        network = {k: v for k, v in self.network.items() if k != "fit_report"}
        h.update(json.dumps(network, sort_keys=True).encode())
        h.update(json.dumps(self.design.to_dict(), sort_keys=True, default=str).encode())
        h.update(json.dumps(self.learning_filters, sort_keys=True).encode())
        for name in sorted(self.feedforward_v):
            for f in sorted(self.feedforward_v[name]):
                h.update(f"{name}/{f}".encode())
                h.update(np.ascontiguousarray(self.feedforward_v[name][f]).tobytes())
        return h.hexdigest()

    def network_model(self) -> RBFNetwork:
        """Return a fresh copy of the nominal offline network."""
        return RBFNetwork.from_dict(self.network)

    def learning_filter(self, freq_hz: float) -> LearningFilter:
        """Return the robust learning filter of the online sine at ``freq_hz`` (Hz).

        Raises
        ------
        ValueError
            If the bundle has no filter for that frequency.
        """
        key = _fkey(freq_hz)
        if key not in self.learning_filters:
            have = ", ".join(self.learning_filters) or "none"
            raise ValueError(f"the bundle has no learning filter for {key} Hz (has: {have})")
        return LearningFilter.from_dict(self.learning_filters[key])


def nominal_bundle(
    config: RobustnessConfig, *, progress: Callable[[str], None] | None = None
) -> NominalBundle:
    """Design, identify and train every Table III controller on the nominal stage.

    Parameters
    ----------
    config : RobustnessConfig
        Uses ``seed``, ``freqs_hz``, ``quick`` and, with online learning, ``online_freqs_hz``
        and ``online_periods`` (one learning filter per online frequency).
    progress : callable, optional
        Receives one line per step.

    Returns
    -------
    NominalBundle
        Same seed, same bundle (the fingerprint is compared on resume).
    """
    ctx = prepare(
        None, freqs_hz=config.freqs_hz, seed=config.seed, quick=config.quick, progress=progress
    )
    stage = ctx.plant
    ff: dict[str, dict[str, np.ndarray]] = {name: {} for name in _FEEDFORWARD}
    for f in config.freqs_hz:
        traj = trajectories.sine(f, fs_hz=stage.fs)
        ff["IFF"][_fkey(f)] = np.asarray(ctx.baselines.iff.feedforward(traj), dtype=float)
        ff["IFF+FB"][_fkey(f)] = np.asarray(ctx.baselines.iff_fb.feedforward(traj), dtype=float)
        ff["OfflineRBFNN+FB"][_fkey(f)] = np.asarray(ctx.network.feedforward(traj), dtype=float)
    metrics = table3_metrics(table3(ctx, config.freqs_hz)).to_dict()
    filters: dict[str, dict[str, Any]] = {}
    reports: dict[str, dict[str, float]] = {}
    for f in config.online_freqs_hz if config.online_runs else ():
        traj = trajectories.sine(f, n_periods=config.online_periods, fs_hz=stage.fs)
        # one robust filter over the loop design's model set (the unit-to-unit variation,
        # mode ±20 %): a filter identified on the nominal unit (reproduce's) does not hold on
        # units whose mode is 10 % away (docs/design.md §8)
        filt, report = filter_for_trajectory(traj, ctx.models, ctx.pid())
        filters[_fkey(f)] = filt.to_dict()
        reports[_fkey(f)] = {
            "gamma": float(filt.gamma),
            "q_cutoff_hz": float(filt.q_cutoff_hz),
            "max_contraction": float(report["max_contraction"]),
        }
    return NominalBundle(
        nominal=stage.params,
        design=ctx.design,
        freqs_hz=tuple(config.freqs_hz),
        feedforward_v=ff,
        network=ctx.network.to_dict(),
        nominal_metrics=metrics,
        seed=config.seed,
        learning_filters=filters,
        filter_reports=reports,
    )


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
            ff = bundle.feedforward_v[name][_fkey(f)] if name in _FEEDFORWARD else None
            fb = bundle.design.controller() if _FEEDFORWARD.get(name, True) else None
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
        ilc = PeriodicILC(config.online_runs, learning_filter=filt)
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
        first = cmp.get("predicted_first_ratio")
    except (ValueError, RuntimeError) as exc:  # e.g. this unit's linear loop is unstable
        curve = learner.run(stage, traj, pid, seed=config.seed)
        predicted, first = (f"not predicted: {exc}", math.nan), None
    first = math.nan if first is None else float(first)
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


# -- summary ---------------------------------------------------------------------------------
def _spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman rank correlation, None where it is undefined (< 3 points or a constant)."""
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
        return None
    return float(spearmanr(x[ok], y[ok]).statistic)


def summarise(rows: Sequence[dict[str, Any]], bundle: NominalBundle | None = None) -> dict:
    """Statistics of a robustness table.

    Parameters
    ----------
    rows : sequence of dict
        The sweep's rows (failed cases included; they are counted, not used).
    bundle : NominalBundle, optional
        Adds the nominal-stage errors for reference.

    Returns
    -------
    dict
        ``controllers[name][f"{f:g}"]``: n, median / p95 / max of e_rms_um and e_max_um (µm),
        the nominal e_rms_um, and the stage parameter with the largest |Spearman ρ| against
        e_rms, of the parameter or of its distance from the median (which catches errors
        growing both ways from the nominal); ``online[f"{f:g}"][name]`` per learning
        controller: units, units with a stable loop, the fraction of those that halved
        e_rms from run 1 by the last run (``halved_fraction``, the robustness target),
        improved, monotone, the median first / last e_rms (µm), predicted and measured
        verdict counts; ``confusion``: :func:`confusion_matrix` of the
        :data:`CONFUSION_CONTROLLERS` rows at the highest online frequency;
        ``learning_filter``: the bundle's γ, ``Q`` cut-off (Hz) and nominal-set contraction
        per online frequency; ``loop``: units on which the nominal loop is unstable,
        5th-percentile margins (dB, deg); ``n_stages``, ``n_failed``.
    """
    ok = [r for r in rows if r.get("status", "ok") == "ok"]
    failed = {r["case_id"] for r in rows if r.get("status") == "failed"}
    out: dict[str, Any] = {
        "n_stages": len({r.get("case_id") for r in rows}),
        "n_failed": len(failed),
        "failures": sorted(
            {f"{r['case_id']}: {r['error']}" for r in rows if r.get("status") == "failed"}
        ),
        "controllers": {},
        "online": {},
    }
    stages = list({r["case_id"]: r for r in ok}.values())
    if stages and "loop_stable" in stages[0]:
        out["loop"] = _loop_summary(stages)
    freqs = sorted({float(r["freq_hz"]) for r in ok})
    names = [*CONTROLLERS, *LEARNING_CONTROLLERS, PAPER_CONTROLLER, REJECTED_CONTROLLER]
    for name in names:
        for f in freqs:
            sel = [r for r in ok if r["controller"] == name and float(r["freq_hz"]) == f]
            if not sel:
                continue
            key = _fkey(f)
            out["controllers"].setdefault(name, {})[key] = _error_summary(sel, bundle, name, key)
            if name not in CONTROLLERS:
                out["online"].setdefault(key, {})[name] = _online_summary(sel, bundle, key)
    learned = [r for r in ok if r["controller"] in CONFUSION_CONTROLLERS]
    if learned:
        top = max(float(r["freq_hz"]) for r in learned)
        out["confusion"] = confusion_matrix([r for r in learned if float(r["freq_hz"]) == top])
    if bundle is not None and bundle.filter_reports:
        out["learning_filter"] = dict(bundle.filter_reports)
    return out


def _loop_summary(stages: list[dict]) -> dict[str, Any]:
    """Units on which the nominal loop is unstable; 5th-percentile margins (dB, deg)."""
    stable = [bool(r["loop_stable"]) for r in stages]
    gm = np.array([r["loop_gain_margin_db"] for r in stages], dtype=float)
    pm = np.array([r["loop_phase_margin_deg"] for r in stages], dtype=float)
    return {
        "unstable_stages": int(len(stable) - sum(stable)),
        "gain_margin_db_p5": float(np.nanpercentile(gm, 5)),
        "phase_margin_deg_p5": float(np.nanpercentile(pm, 5)),
    }


def _error_summary(
    sel: list[dict], bundle: NominalBundle | None, name: str, key: str
) -> dict[str, Any]:
    """Error statistics (µm) of one controller at one frequency, and what drives them."""
    e_rms = np.array([r["e_rms_um"] for r in sel], dtype=float)
    e_max = np.array([r["e_max_um"] for r in sel], dtype=float)
    params = {
        p: np.array([r[p] for r in sel], dtype=float) for p in _RANKED_PARAMETERS if p in sel[0]
    }
    ranks = {p: _spearman(x, e_rms) for p, x in params.items()}
    # |x - median| catches errors that grow both ways from the nominal (a V shape)
    ranks_dev = {p: _spearman(np.abs(x - np.median(x)), e_rms) for p, x in params.items()}
    influence = {
        p: max(abs(v) for v in (ranks[p], ranks_dev[p]) if v is not None)
        for p in params
        if ranks[p] is not None or ranks_dev[p] is not None
    }
    entry = {
        "n": len(sel),
        "e_rms_um_median": float(np.median(e_rms)),
        "e_rms_um_p95": float(np.percentile(e_rms, 95)),
        "e_rms_um_max": float(np.max(e_rms)),
        "e_max_um_median": float(np.median(e_max)),
        "e_max_um_p95": float(np.percentile(e_max, 95)),
        "most_influential_parameter": max(influence, key=influence.get) if influence else None,
        "spearman_rho": ranks,
        "spearman_rho_abs_deviation": ranks_dev,
    }
    if bundle is not None:
        nominal = "OfflineRBFNN+FB" if name in CONFUSION_CONTROLLERS else name
        ref = bundle.nominal_metrics.get(nominal, {}).get(key)
        entry["nominal_e_rms_um"] = ref["e_rms_um"] if ref else None
    return entry


def _online_summary(sel: list[dict], bundle: NominalBundle | None, key: str) -> dict:
    """Success rates of one learning controller at one frequency (over stable-loop units)."""
    first = np.array([r["e_rms_first_um"] for r in sel], dtype=float)
    final = np.array([r["e_rms_um"] for r in sel], dtype=float)
    stable = [r for r in sel if r.get("loop_stable", True)]
    predicted = [r["predicted_verdict"] for r in sel]
    measured = [r["measured_verdict"] for r in sel]
    summary: dict[str, Any] = {
        "n": len(sel),
        "n_stable_loop": len(stable),
        "halved_fraction": (
            float(np.mean([bool(r["halved"]) for r in stable])) if stable else None
        ),
        "improved_fraction": float(np.mean(final < first)),
        "monotone_fraction": float(
            np.mean([r["max_run_ratio"] <= 1.0 + VERDICT_RISE_TOL for r in sel])
        ),
        "e_rms_first_um_median": float(np.median(first)),
        "e_rms_final_um_median": float(np.median(final)),
        "verdict_agreement": float(
            np.mean([p == m for p, m in zip(predicted, measured, strict=True)])
        ),
        "first_ratio_abs_error_median": _median_abs_diff(sel),
        "first_ratio_sign_agreement": _sign_agreement(sel),
        "predicted": {v: predicted.count(v) for v in sorted(set(predicted))},
        "measured": {v: measured.count(v) for v in sorted(set(measured))},
    }
    ref = None if bundle is None else bundle.nominal_metrics["OfflineRBFNN+FB"].get(key)
    if ref is not None:
        summary["nominal_offline_e_rms_um"] = ref["e_rms_um"]
        summary["recovered_fraction"] = float(np.mean(final <= 1.1 * ref["e_rms_um"]))
    return summary


_CLASSES = ("contracts", "diverges")


def confusion_matrix(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Predicted × measured learning verdicts of learning rows, with balanced accuracy.

    Rows on a unit whose nominal loop is unstable (``loop_stable`` False) or without a
    prediction (``predicted_verdict`` not 'contracts' / 'diverges') are left out and
    counted.

    Parameters
    ----------
    rows : sequence of dict
        Learning rows (``controller``, ``predicted_verdict``, ``measured_verdict``,
        optionally ``loop_stable``).

    Returns
    -------
    dict
        ``n`` (cases used), ``n_excluded``, ``matrix[predicted][measured]`` counts,
        ``per_controller[name]`` the same matrix per controller, ``class_fractions``
        (measured classes over the cases used), ``recall`` per measured class,
        ``balanced_accuracy`` (their mean; None when a class is empty) and ``accuracy``.

    Raises
    ------
    ValueError
        For a measured verdict that is not 'contracts' or 'diverges'.
    """
    used, excluded = [], 0
    for r in rows:
        if r["measured_verdict"] not in _CLASSES:
            raise ValueError(
                f"measured_verdict must be one of {_CLASSES}, got {r['measured_verdict']!r}"
            )
        if r.get("loop_stable", True) and r["predicted_verdict"] in _CLASSES:
            used.append(r)
        else:
            excluded += 1

    def matrix(sel: list[dict]) -> dict[str, dict[str, int]]:
        return {
            p: {
                m: sum(r["predicted_verdict"] == p and r["measured_verdict"] == m for r in sel)
                for m in _CLASSES
            }
            for p in _CLASSES
        }

    total = matrix(used)
    n = len(used)
    per_class = {m: sum(total[p][m] for p in _CLASSES) for m in _CLASSES}
    recall = {m: (total[m][m] / per_class[m] if per_class[m] else None) for m in _CLASSES}
    names = list(dict.fromkeys(r["controller"] for r in used))
    return {
        "n": n,
        "n_excluded": excluded,
        "matrix": total,
        "per_controller": {c: matrix([r for r in used if r["controller"] == c]) for c in names},
        "class_fractions": {m: (per_class[m] / n if n else None) for m in _CLASSES},
        "recall": recall,
        "balanced_accuracy": (
            None if None in recall.values() else float(np.mean(list(recall.values())))
        ),
        "accuracy": (sum(total[m][m] for m in _CLASSES) / n) if n else None,
    }


def _median_abs_diff(sel: list[dict]) -> float | None:
    """Median |predicted − measured| first-run error ratio over the predicted units."""
    d = np.array([r["predicted_first_ratio"] - r["measured_first_ratio"] for r in sel], float)
    d = d[np.isfinite(d)]
    return float(np.median(np.abs(d))) if d.size else None


def _sign_agreement(sel: list[dict]) -> float | None:
    """Fraction of predicted units where predicted and measured first ratios agree on < 1."""
    p = np.array([r["predicted_first_ratio"] for r in sel], float)
    m = np.array([r["measured_first_ratio"] for r in sel], float)
    ok = np.isfinite(p) & np.isfinite(m)
    return float(np.mean((p[ok] < 1) == (m[ok] < 1))) if ok.any() else None


def markdown_summary(summary: dict, freqs_hz: Sequence[float] | None = None) -> str:
    """Return the summary as Markdown: e_rms per controller and frequency, learning, confusion.

    Median and 95th-percentile e_rms (µm) per controller and frequency; with online
    learning, per online frequency the learning filter and the fraction of stable-loop units
    on which each learner halved e_rms from run 1; and the confusion matrix of the
    predicted against the measured verdicts with its balanced accuracy and class fractions.
    """
    freqs = (
        [_fkey(f) for f in freqs_hz]
        if freqs_hz
        else sorted({f for c in summary["controllers"].values() for f in c}, key=float)
    )
    lines = [
        "| controller | " + " | ".join(f"{f} Hz median / p95 (µm)" for f in freqs) + " |",
        "|---|" + "---|" * len(freqs),
    ]
    for name, per_f in summary["controllers"].items():
        cells = []
        for f in freqs:
            e = per_f.get(f)
            cells.append(
                "–" if e is None else f"{e['e_rms_um_median']:.3g} / {e['e_rms_um_p95']:.3g}"
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if summary.get("online"):
        lines += ["", *_markdown_online(summary)]
    if summary.get("confusion"):
        lines += ["", *_markdown_confusion(summary["confusion"])]
    return "\n".join(lines)


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100.0 * x:.1f} %"


def _markdown_online(summary: dict) -> list[str]:
    """Per online frequency: the filter and each learner's success rate."""
    lines = [
        "| f (Hz) | filter γ, Q cut-off | learner | stable-loop units | halved e_rms "
        "| monotone | median e_rms run 1 → last (µm) |",
        "|---|---|---|---|---|---|---|",
    ]
    filters = summary.get("learning_filter", {})
    for key in sorted(summary["online"], key=float):
        flt = filters.get(key)
        fcell = "–" if flt is None else f"{flt['gamma']:g}, {flt['q_cutoff_hz']:.0f} Hz"
        for name, s in summary["online"][key].items():
            lines.append(
                f"| {key} | {fcell} | {name} | {s['n_stable_loop']} / {s['n']} "
                f"| {_pct(s['halved_fraction'])} | {_pct(s['monotone_fraction'])} "
                f"| {s['e_rms_first_um_median']:.3g} → {s['e_rms_final_um_median']:.3g} |"
            )
    return lines


def _markdown_confusion(c: dict) -> list[str]:
    """Return the confusion matrix, its balanced accuracy and class fractions as lines."""
    m = c["matrix"]
    lines = [
        f"Confusion matrix ({c['n']} cases, {c['n_excluded']} excluded): predicted × measured",
        "",
        "| predicted \\ measured | contracts | diverges |",
        "|---|---|---|",
    ]
    for p in _CLASSES:
        lines.append(f"| {p} | {m[p]['contracts']} | {m[p]['diverges']} |")
    fr = c["class_fractions"]
    lines += [
        "",
        f"balanced accuracy {_pct(c['balanced_accuracy'])}, accuracy {_pct(c['accuracy'])}; "
        f"measured classes: contracts {_pct(fr['contracts'])}, diverges {_pct(fr['diverges'])}",
    ]
    for name, mm in c["per_controller"].items():
        cells = ", ".join(f"{p}→{q} {mm[p][q]}" for p in _CLASSES for q in _CLASSES)
        lines.append(f"- {name}: {cells}")
    return lines


# -- the study -------------------------------------------------------------------------------
def robustness_sweep(
    bundle: NominalBundle,
    config: RobustnessConfig,
    journal_path: str | Path,
    *,
    workers: int | None = None,
    scheduler: Any = None,
    resume: bool = False,
    progress: Callable[[int, int, str, str], None] | None = None,
) -> SweepResult:
    """Evaluate the bundle on every drawn stage with the sweep runner, journalled.

    Maps :func:`evaluate_stage` over :func:`stage_cases` with
    :func:`~piezo_opt.sweep.runner.run_sweep`; the journal's configuration is the study's
    settings, the bundle's fingerprint and the code's, so a resumed sweep uses the same
    controllers and code.

    Parameters
    ----------
    bundle : NominalBundle
        The nominal controllers (:func:`nominal_bundle`).
    config : RobustnessConfig
        Study settings.
    journal_path : str or pathlib.Path
        The sweep's journal.
    workers, scheduler, resume, progress
        As in :func:`~piezo_opt.sweep.runner.run_sweep`.

    Returns
    -------
    SweepResult
        All rows, counts and wall time (s).
    """
    sweep_config = {
        "study": "robustness",
        **config.to_dict(),
        "controllers": bundle.fingerprint(),
        "code": code_fingerprint(),
    }
    return run_sweep(
        functools.partial(evaluate_stage, bundle=bundle, config=config),
        stage_cases(config),
        journal_path,
        workers=workers,
        scheduler=scheduler,
        resume=resume,
        config=sweep_config,
        progress=progress,
    )


def run_robustness(
    out_dir: str | Path,
    config: RobustnessConfig | None = None,
    *,
    workers: int | None = None,
    scheduler: Any = None,
    resume: bool = False,
    progress: Callable[[int, int, str, str], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> tuple[SweepResult, dict]:
    """Run the robustness sweep and write its table, summary and figures.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder: ``robustness_journal.jsonl`` (append-only, for ``resume``),
        ``robustness.csv``, ``robustness_summary.json``, ``robustness_errors.png``,
        ``robustness_vs_parameter.png`` and, with online learning, ``robustness_online.png``.
    config : RobustnessConfig, optional
        Default ``RobustnessConfig()`` (200 stages).
    workers : int, optional
        Local worker processes (default all cores).
    scheduler : str or dask.distributed.Client, optional
        Dask scheduler address (``tcp://host:port``) instead of local processes.
    resume : bool, default False
        Continue an interrupted sweep with the same configuration.
    progress : callable, optional
        Per-case progress, e.g. :class:`piezo_opt.sweep.ProgressBar`.
    say : callable, optional
        Receives one line per step of the nominal design and training.

    Returns
    -------
    result : SweepResult
        All rows, counts and wall time (s).
    summary : dict
        See :func:`summarise`.
    """
    config = RobustnessConfig() if config is None else config
    out = Path(out_dir)
    bundle = nominal_bundle(config, progress=say)
    result = robustness_sweep(
        bundle,
        config,
        out / "robustness_journal.jsonl",
        workers=workers,
        scheduler=scheduler,
        resume=resume,
        progress=progress,
    )
    result.write_csv(out / "robustness.csv")
    summary = summarise(result.rows, bundle)
    summary["wall_time_s"] = result.wall_time_s
    summary["n_resumed"] = result.n_skipped
    summary["config"] = config.to_dict()
    summary["nominal"] = bundle.nominal_metrics
    write_json(out / "robustness_summary.json", summary, kind="robustness_summary")
    _write_figures(out, [r for r in result.rows if r.get("status") == "ok"], summary, bundle)
    return result, summary


def _write_figures(out: Path, rows: list[dict], summary: dict, bundle: NominalBundle) -> None:
    """Write the figures of the ok rows (none when no case finished)."""
    if not rows:
        return
    nominal = bundle.nominal_metrics
    save_figure(plot_error_distributions(rows, nominal), out / "robustness_errors.png")
    save_figure(plot_error_vs_parameter(rows, summary), out / "robustness_vs_parameter.png")
    if any(r["controller"] in LEARNING_CONTROLLERS for r in rows):
        save_figure(plot_online_recovery(rows, nominal), out / "robustness_online.png")
