"""Robustness over unit-to-unit stage variation: Table III on perturbed stages.

A lab builds many stages and each differs (resonance, damping, hysteresis, creep, amplifier
lag, load). This study designs and trains every Table III controller **once on the nominal
stage** (:func:`nominal_bundle`: the designed loop, the identified IFF and IFF+FB
feedforwards, the offline RBF network) and evaluates them unchanged on N stages drawn by
:func:`piezo_opt.plant.variation.draw_stage`. Optionally each unit also runs its own
run-to-run online learning from the nominal network (:class:`RunToRunLearner`, divergence
guard on, as a unit in the field would), and the convergence check of
:mod:`piezo_opt.learning.convergence` predicts, for that unit's linearised loop, whether the
learning contracts; the prediction is recorded beside the measured verdict.

One case is one stage; its rows (one per controller × frequency) carry the drawn stage
parameters. :func:`run_robustness` maps the cases with :func:`piezo_opt.sweep.runner.run_sweep`
(process pool or Dask, journal, resume), then writes the tidy table ``robustness.csv``,
``robustness_summary.json`` (median / 95th percentile / max e_rms per controller and
frequency, the stage parameter that matters most, online recovery) and the figures.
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
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.measured import measured_verdict, predict_and_measure
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.stage import PiezoStage, StageParams
from piezo_opt.plant.variation import StageVariation, draw_stage
from piezo_opt.plotting.robustness import (
    plot_error_distributions,
    plot_error_vs_parameter,
    plot_online_recovery,
)
from piezo_opt.rbf.network import RBFNetwork
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce import prepare, table3, table3_metrics
from piezo_opt.sweep.journal import Case, code_fingerprint
from piezo_opt.sweep.results import SweepResult
from piezo_opt.sweep.runner import run_sweep

__all__ = [
    "CONTROLLERS",
    "ONLINE_CONTROLLER",
    "NominalBundle",
    "RobustnessConfig",
    "evaluate_stage",
    "nominal_bundle",
    "run_robustness",
    "stage_cases",
    "summarise",
]


#: Table III controllers evaluated on every stage (designed once, on the nominal stage).
CONTROLLERS = ("PID", "IFF", "IFF+FB", "OfflineRBFNN+FB")


#: Name of the rows of the per-unit online learning variant.
ONLINE_CONTROLLER = "OnlineRBFNN+FB"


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
        Sine frequencies (Hz) at which each unit learns online.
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
    online_runs: int = 5
    online_freqs_hz: tuple[float, ...] = (10.0, 50.0, 100.0)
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
    """

    nominal: StageParams
    design: FeedbackDesign
    freqs_hz: tuple[float, ...]
    feedforward_v: dict[str, dict[str, np.ndarray]]
    network: dict[str, Any]
    nominal_metrics: dict[str, dict[str, dict[str, float]]]
    seed: int

    def fingerprint(self) -> str:
        """SHA-256 of the controllers' data: a resumed sweep must use the same controllers.

        Covers what determines the results (the network's parameters, the loop design, the
        feedforward signals), not the training's fit report (it holds a wall time).
        """
        h = hashlib.sha256()
        network = {k: v for k, v in self.network.items() if k != "fit_report"}
        h.update(json.dumps(network, sort_keys=True).encode())
        h.update(json.dumps(self.design.to_dict(), sort_keys=True, default=str).encode())
        for name in sorted(self.feedforward_v):
            for f in sorted(self.feedforward_v[name]):
                h.update(f"{name}/{f}".encode())
                h.update(np.ascontiguousarray(self.feedforward_v[name][f]).tobytes())
        return h.hexdigest()

    def network_model(self) -> RBFNetwork:
        """Return a fresh copy of the nominal offline network."""
        return RBFNetwork.from_dict(self.network)


def nominal_bundle(
    config: RobustnessConfig, *, progress: Callable[[str], None] | None = None
) -> NominalBundle:
    """Design, identify and train every Table III controller on the nominal stage.

    Parameters
    ----------
    config : RobustnessConfig
        Uses ``seed``, ``freqs_hz`` and ``quick``.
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
    metrics = table3_metrics(table3(ctx, config.freqs_hz))
    return NominalBundle(
        nominal=stage.params,
        design=ctx.design,
        freqs_hz=tuple(config.freqs_hz),
        feedforward_v=ff,
        network=ctx.network.to_dict(),
        nominal_metrics=metrics,
        seed=config.seed,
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


def _measured_verdict(e_rms_um: np.ndarray, tol: float) -> str:
    """Verdict of a guarded learning curve: its ratios up to the first rise (the guard)."""
    ratios = e_rms_um[1:] / e_rms_um[:-1]
    rises = np.flatnonzero(ratios > 1.0 + tol)
    if rises.size:
        ratios = ratios[: rises[0] + 1]
    return measured_verdict(ratios, tol=tol)


def _loop_columns(stage: PiezoStage, bundle: NominalBundle) -> dict[str, Any]:
    """Return the nominal loop's stability and margins on this unit, worse slope extreme.

    The unit's discrete linear models at its smallest and largest hysteresis slope
    (:func:`~piezo_opt.control.robust.slope_extreme_models`) are analysed with
    :func:`analyse_loop`; stable means stable at both, the margins are the smaller and the
    |S| peak the larger of the two.
    """
    reps = [analyse_loop(m, bundle.design.gains) for m in slope_extreme_models(stage.params)]
    return {
        "loop_stable": all(r.stable for r in reps),
        "loop_gain_margin_db": float(min(r.gain_margin_db for r in reps)),
        "loop_phase_margin_deg": float(min(r.phase_margin_deg for r in reps)),
        "loop_sensitivity_peak_db": float(max(r.sensitivity_peak_db for r in reps)),
    }


def _online_rows(
    stage: PiezoStage, bundle: NominalBundle, config: RobustnessConfig
) -> list[dict[str, Any]]:

    rows = []
    for f in config.online_freqs_hz:
        traj = trajectories.sine(f, n_periods=config.online_periods, fs_hz=stage.fs)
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
            predicted, rho = check.verdict, float(check.contraction)
            predicted_ratio, tol = cmp.get("predicted_first_ratio"), check.tol
        except (ValueError, RuntimeError) as exc:  # e.g. this unit's linear loop is unstable
            curve = learner.run(stage, traj, pid, seed=config.seed)
            predicted, rho, predicted_ratio, tol = f"not predicted: {exc}", math.nan, None, 1e-3
        e_rms = np.asarray(curve.e_rms_um, dtype=float)
        rows.append(
            {
                "controller": ONLINE_CONTROLLER,
                "freq_hz": float(f),
                "e_max_um": float(curve.e_max_um[-1]),
                "e_rms_um": float(e_rms[-1]),
                "e_rms_first_um": float(e_rms[0]),
                "e_rms_best_um": float(e_rms.min()),
                "online_runs": int(e_rms.size),
                "online_stop_reason": str(curve.stop_reason),
                "predicted_verdict": predicted,
                "predicted_contraction": rho,
                "predicted_first_ratio": math.nan if predicted_ratio is None else predicted_ratio,
                "measured_first_ratio": float(e_rms[1] / e_rms[0]) if e_rms.size > 1 else math.nan,
                "measured_verdict": _measured_verdict(e_rms, tol),
            }
        )
    return rows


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
        position), saturated_fraction, the drawn stage parameters (units in their names)
        and the nominal loop's stability and margins on this unit (dB, deg); online rows
        also carry the first / best e_rms (µm), the predicted and measured first-run error
        ratio and learning verdicts.
    """
    params, drawn = draw_stage(
        config.variation, bundle.nominal, config.seed, int(case.params["stage_index"])
    )
    stage = PiezoStage(params=params, seed=config.seed)
    drawn = {**drawn, **_loop_columns(stage, bundle)}
    rows = _tracking_rows(stage, bundle, config)
    if config.online_runs:
        rows += _online_rows(stage, bundle, config)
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
        growing both ways from the nominal); ``online[f"{f:g}"]``: units that improved,
        that recovered the nominal offline error (within 10 %), the agreement of predicted
        and measured learning verdicts and first-run error ratios; ``loop``: units on which
        the nominal loop is unstable, 5th-percentile margins (dB, deg); ``n_stages``,
        ``n_failed``.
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
    for name in [*CONTROLLERS, ONLINE_CONTROLLER]:
        for f in freqs:
            sel = [r for r in ok if r["controller"] == name and float(r["freq_hz"]) == f]
            if not sel:
                continue
            key = _fkey(f)
            out["controllers"].setdefault(name, {})[key] = _error_summary(sel, bundle, name, key)
            if name == ONLINE_CONTROLLER:
                out["online"][key] = _online_summary(sel, bundle, key)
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
        nominal = "OfflineRBFNN+FB" if name == ONLINE_CONTROLLER else name
        ref = bundle.nominal_metrics.get(nominal, {}).get(key)
        entry["nominal_e_rms_um"] = ref["e_rms_um"] if ref else None
    return entry


def _online_summary(sel: list[dict], bundle: NominalBundle | None, key: str) -> dict:
    first = np.array([r["e_rms_first_um"] for r in sel], dtype=float)
    final = np.array([r["e_rms_um"] for r in sel], dtype=float)
    predicted = [r["predicted_verdict"] for r in sel]
    measured = [r["measured_verdict"] for r in sel]
    summary: dict[str, Any] = {
        "n": len(sel),
        "improved_fraction": float(np.mean(final < first)),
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
    """Median and 95th-percentile e_rms (µm) per controller and frequency, as Markdown."""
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
    return "\n".join(lines)


# -- the study -------------------------------------------------------------------------------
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
    sweep_config = {
        "study": "robustness",
        **config.to_dict(),
        "controllers": bundle.fingerprint(),
        "code": code_fingerprint(),
    }
    func = functools.partial(evaluate_stage, bundle=bundle, config=config)
    result = run_sweep(
        func,
        stage_cases(config),
        out / "robustness_journal.jsonl",
        workers=workers,
        scheduler=scheduler,
        resume=resume,
        config=sweep_config,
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
    if any(r["controller"] == ONLINE_CONTROLLER for r in rows):
        save_figure(plot_online_recovery(rows, nominal), out / "robustness_online.png")
