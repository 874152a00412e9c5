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

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.control.identification import identify_loop
from piezo_opt.learning.harmonic import HarmonicRule, noise_floor_um
from piezo_opt.learning.ilc import LEARNING_MODE_SHIFT, PeriodicILC
from piezo_opt.learning.periodic import period_samples
from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.plant.drift import DriftingStage, StageDrift
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.seeding import scoring_seed
from piezo_opt.signals import trajectories

__all__ = ["DriftCase", "NoiseDriftResult", "NoiseRow", "noise_drift_study"]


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


def _sine(fs_hz: float, freq_hz: float) -> trajectories.Trajectory:
    return trajectories.sine(
        freq_hz, offset_um=50.0, amplitude_um=40.0, n_periods=table3_periods(freq_hz), fs_hz=fs_hz
    )


def _session(
    plant: Any, traj: Any, fb: Any, seed: int, n_runs: int, **kw: Any
) -> tuple[PeriodicILC, tuple[float, ...], float]:
    ilc = PeriodicILC(n_runs, **kw)
    curve = ilc.run(plant, traj, fb, seed=seed)
    scored = simulate(plant, traj, ilc.feedforward_, fb, seed=scoring_seed(seed)).e_rms_um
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
        traj = _sine(stage.fs, f)
        floor = noise_floor_um(loop.nominal.model(), fb, stage.fs, period_samples(traj), sigma)
        _, runs, scored = _session(stage, traj, fb, seed, n_runs, rule=rule)
        models = list(loop.models().values())
        _, _, fixed = _session(stage, traj, fb, seed, n_runs, method="filter", loop_models=models)
        rows.append(NoiseRow(float(f), floor, runs, scored, fixed))
    traj = _sine(stage.fs, drift_freq_hz)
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
