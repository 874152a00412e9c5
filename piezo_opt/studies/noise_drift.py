"""Learning on an honest stage: fresh noise every run, mode steps and a ramp after identification.

The study of docs/design.md §8 ("Learning in noise and under drift") on the built-in stage:
the loop is identified once on the unit as delivered (``identify_loop``, mode set ±1 %); then

- at each Table III frequency plain ILC+FB learns for ``n_runs`` runs, every run with its own
  sensor noise, and its feedforward is scored once more on a realisation no run saw; beside
  it the floor ``|T|·σ`` that sensor noise alone leaves (:func:`noise_floor_um`) and the fixed
  filter of the previous releases (``method='filter'``) on the same protocol;
- at ``drift_freq_hz`` the stage's mode steps by each of ``mode_steps`` after identification,
  and the same session runs for ``drift_runs`` runs: the learning curve, the monitor's
  events (the refitted mode) and the score;
- a slow ramp of the mode by ``ramp`` over ``ramp_runs`` runs
  (:class:`~piezo_opt.plant.drift.DriftingStage`).

Every number is the true position's e_rms over the last period (µm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.compiled import run_tasks, worker_count
from piezo_opt.control.design import design_for_stage
from piezo_opt.control.identification import identify_loop
from piezo_opt.learning.harmonic import noise_floor_um
from piezo_opt.learning.harmonic_session import HarmonicRule
from piezo_opt.learning.ilc import LEARNING_MODE_SHIFT, PeriodicILC
from piezo_opt.learning.periodic import period_samples
from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.plant.drift import DriftingStage, StageDrift
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plant.variation import StageVariation, draw_stages
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce.references import reference_sine

__all__ = [
    "DriftCase",
    "DriftSweep",
    "NoiseDriftResult",
    "NoiseRow",
    "SweepUnit",
    "drift_sweep",
    "noise_drift_study",
    "sweep_unit",
]


@dataclass(frozen=True)
class NoiseRow:
    """One Table III frequency with fresh noise: the floor and the two learning rules (µm)."""

    freq_hz: float
    floor_um: float
    harmonic_runs_um: tuple[float, ...]
    harmonic_scored_um: float
    filter_scored_um: float

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "freq_hz": self.freq_hz,
            "floor_um": self.floor_um,
            "harmonic_runs_um": list(self.harmonic_runs_um),
            "harmonic_scored_um": self.harmonic_scored_um,
            "filter_scored_um": self.filter_scored_um,
        }


@dataclass(frozen=True)
class DriftCase:
    """A learning session on a stage that moved after identification (µm)."""

    name: str
    drift: StageDrift
    runs_um: tuple[float, ...]
    scored_um: float
    events: tuple[dict[str, Any], ...]

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "name": self.name,
            "drift": self.drift.to_dict(),
            "runs_um": list(self.runs_um),
            "scored_um": self.scored_um,
            "events": list(self.events),
        }


@dataclass(frozen=True)
class NoiseDriftResult:
    """The study's rows, drift cases and settings."""

    rows: tuple[NoiseRow, ...]
    drift_freq_hz: float
    cases: tuple[DriftCase, ...]
    settings: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (the benchmark's JSON)."""
        return {
            "rows": [r.to_dict() for r in self.rows],
            "drift_freq_hz": self.drift_freq_hz,
            "cases": [c.to_dict() for c in self.cases],
            "settings": dict(self.settings),
        }


def _session(
    plant: Any, traj: Any, fb: Any, seed: int, n_runs: int, **kw: Any
) -> tuple[PeriodicILC, tuple[float, ...], float]:
    ilc = PeriodicILC(n_runs, **kw)
    curve = ilc.run(plant, traj, fb, seed=seed)
    scored = ilc.score(plant, traj, fb, seed=seed).e_rms_um
    return ilc, tuple(r.e_rms_um for r in curve.runs), float(scored)


def noise_drift_study(
    *,
    params: StageParams | None = None,
    freqs_hz: tuple[float, ...] = TABLE3_FREQS_HZ,
    n_runs: int = 10,
    drift_freq_hz: float = 100.0,
    mode_steps: tuple[float, ...] = (-0.05, 0.05, -0.10, 0.10),
    drift_runs: int = 20,
    ramp: float = -0.10,
    ramp_runs: int = 50,
    seed: int = 0,
) -> NoiseDriftResult:
    """Run the study (module docstring) on the built-in stage.

    Parameters
    ----------
    params : StageParams, optional
        The unit as identified; default the built-in stage.
    freqs_hz : tuple of float
        Table III frequencies (Hz).
    n_runs : int, default 10
        Runs per Table III session.
    drift_freq_hz : float, default 100
        Frequency of the drift sessions (Hz).
    mode_steps : tuple of float
        Relative mode steps after identification.
    drift_runs : int, default 20
        Runs per mode-step session.
    ramp : float, default −0.10
        Relative mode change of the ramp; 0 skips it.
    ramp_runs : int, default 50
        Runs of the ramp (the session runs ``ramp_runs + 5``).
    seed : int, default 0
        The study's seed (identification, noise of every run).

    Returns
    -------
    NoiseDriftResult
    """
    base = params if params is not None else StageParams()
    stage = PiezoStage(base, seed=seed)
    fb = design_for_stage(stage).controller()
    loop = identify_loop(stage, seed=seed, min_mode_shift=LEARNING_MODE_SHIFT)
    rule = HarmonicRule(loop=loop)
    sigma = stage.params.sensor_noise_um
    rows = []
    for f in freqs_hz:
        traj = reference_sine(stage, f, n_periods=table3_periods(f))
        floor = noise_floor_um(loop.nominal.model(), fb, stage.fs, period_samples(traj), sigma)
        _, runs, scored = _session(stage, traj, fb, seed, n_runs, rule=rule)
        models = list(loop.models().values())
        _, _, fixed = _session(stage, traj, fb, seed, n_runs, method="filter", loop_models=models)
        rows.append(NoiseRow(float(f), floor, runs, scored, fixed))
    traj = reference_sine(stage, drift_freq_hz, n_periods=table3_periods(drift_freq_hz))
    cases = []
    drifts = [(f"mode step {s:+.0%}", StageDrift(mode_step=s), drift_runs) for s in mode_steps]
    if ramp:
        drifts.append(
            (
                f"mode ramp {ramp:+.0%} over {ramp_runs} runs",
                StageDrift(mode_ramp=ramp, ramp_runs=ramp_runs),
                ramp_runs + 5,
            )
        )
    for name, drift, runs_n in drifts:
        plant = DriftingStage(base, drift, seed=seed)
        ilc, runs, scored = _session(plant, traj, fb, seed, runs_n, rule=rule)
        events = tuple(e.to_dict() for e in ilc.learning_.events)
        cases.append(DriftCase(name, drift, runs, scored, events))
    settings = {
        "seed": seed,
        "n_runs": n_runs,
        "drift_runs": drift_runs,
        "identified_mode_hz": float(loop.nominal.modes[0][0]) if loop.nominal.modes else None,
        "true_mode_hz": base.mode_freq_hz,
        "sensor_noise_um": sigma,
    }
    return NoiseDriftResult(tuple(rows), float(drift_freq_hz), tuple(cases), settings)


@dataclass(frozen=True)
class SweepUnit:
    """One drawn unit of :func:`drift_sweep`: its mode, its step and its learning curve (µm)."""

    index: int
    mode_hz: float
    mode_step: float
    runs_um: tuple[float, ...]
    n_events: int

    @property
    def halved(self) -> bool:
        """Whether the last run's e_rms is at most half run 1's."""
        return self.runs_um[-1] <= 0.5 * self.runs_um[0]

    @property
    def diverged(self) -> bool:
        """Whether some run's e_rms exceeds twice run 1's."""
        return max(self.runs_um) > 2.0 * self.runs_um[0]

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "index": self.index,
            "mode_hz": self.mode_hz,
            "mode_step": self.mode_step,
            "runs_um": list(self.runs_um),
            "n_events": self.n_events,
            "halved": self.halved,
            "diverged": self.diverged,
        }


@dataclass(frozen=True)
class DriftSweep:
    """Learning on drawn units whose mode stepped after their identification."""

    units: tuple[SweepUnit, ...]
    freq_hz: float
    n_runs: int
    max_step: float
    seed: int

    @property
    def halved_fraction(self) -> float:
        """Fraction of units whose last run is at most half their run 1 (-)."""
        return sum(u.halved for u in self.units) / max(len(self.units), 1)

    @property
    def n_diverged(self) -> int:
        """Units with a run above twice their run 1."""
        return sum(u.diverged for u in self.units)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "freq_hz": self.freq_hz,
            "n_runs": self.n_runs,
            "max_step": self.max_step,
            "seed": self.seed,
            "halved_fraction": self.halved_fraction,
            "n_diverged": self.n_diverged,
            "units": [u.to_dict() for u in self.units],
        }


def sweep_unit(
    index: int, params: StageParams, step: float, feedback: Any, freq_hz: float, n_runs: int,
    seed: int,
) -> SweepUnit:  # fmt: skip
    """Identify one unit's loop, step its mode by ``step`` and learn ``n_runs`` runs.

    The loop is identified on the unit as drawn (mode set ±1 %); the unit's mode then moves
    by ``step`` (relative) and plain ILC+FB learns the Table III sine at ``freq_hz`` (from
    10 µm to 90 µm or 90 % of the unit's stroke, whichever is lower) with fresh noise every
    run (µm).
    """
    unit = PiezoStage(params, seed=seed)
    loop = identify_loop(unit, seed=seed, min_mode_shift=LEARNING_MODE_SHIFT)
    plant = DriftingStage(params, StageDrift(mode_step=step), seed=seed)
    # the Table III sine within the unit's reach: a unit whose stroke falls short of 90 µm
    # (the variation draws strokes from ~86 µm) runs 10 µm to 90 % of its stroke
    top = min(90.0, 0.9 * unit.stroke_um())
    traj = trajectories.sine(
        freq_hz,
        offset_um=0.5 * (10.0 + top),
        amplitude_um=0.5 * (top - 10.0),
        n_periods=table3_periods(freq_hz),
        fs_hz=unit.fs,
    )
    ilc, runs, _ = _session(plant, traj, feedback, seed, n_runs, rule=HarmonicRule(loop=loop))
    return SweepUnit(index, params.mode_freq_hz, step, runs, len(ilc.learning_.events))


def drift_sweep(
    n_units: int = 200,
    *,
    freq_hz: float = 100.0,
    n_runs: int = 10,
    max_step: float = 0.05,
    seed: int = 0,
    workers: int | None = 1,
    variation: StageVariation | None = None,
) -> DriftSweep:
    """Learn on ``n_units`` drawn units whose mode steps after identification.

    Each unit is drawn from ``variation`` (default the built-in stage's unit variation,
    :func:`~piezo_opt.plant.variation.draw_stages`), runs the feedback loop designed once on
    the nominal stage (``design_for_stage``: robust over the variation), has its own loop
    identified, then its mode moves by a step drawn uniformly in ±``max_step``
    (``default_rng([seed, index])``) and :func:`sweep_unit` learns on it.

    Parameters
    ----------
    n_units : int, default 200
        Units drawn.
    freq_hz : float, default 100
        Reference frequency (Hz).
    n_runs : int, default 10
        Runs per unit.
    max_step : float, default 0.05
        Largest relative mode step.
    seed : int, default 0
        The study's seed.
    workers : int or None, default 1
        Processes (:func:`~piezo_opt.compiled.run_tasks`); None the idle CPUs.
    variation : StageVariation, optional
        The unit variation.
    """
    variation = variation if variation is not None else StageVariation()
    feedback = design_for_stage(PiezoStage(seed=seed)).controller()
    tasks = {}
    for i, (params, _) in enumerate(draw_stages(variation, n_units, seed)):
        step = float(np.random.default_rng([seed, i]).uniform(-max_step, max_step))
        tasks[i] = (i, params, step, feedback, freq_hz, n_runs, seed)
    results = run_tasks(sweep_unit, tasks, worker_count(workers, len(tasks)))
    units = tuple(results[i] for i in range(n_units))
    return DriftSweep(units, float(freq_hz), int(n_runs), float(max_step), int(seed))
