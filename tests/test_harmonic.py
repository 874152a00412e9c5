"""Learning in noise and under drift (docs/design.md §8): fresh noise, per-harmonic gains,
the contraction monitor and its mode refit, the ramp, the drifting stage.

Measured on the built-in stage (seed 0, robust loop, loop identified with a ±1 % mode set,
fresh noise every run, e_rms of the true position of the session's feedforward run once
more on a realisation no run saw): 1 Hz 0.62 nm with the harmonic rule against 11.1 nm with
the fixed filter (floor |T|·σ 0.345 nm); 100 Hz 2.48 nm after 10 runs; with the mode moved
−5 / +5 / −10 % after identification 2.14 / 2.08 / 2.83 nm after 10 learning runs, each with
one mode refit within 0.2 % of the true mode. Bounds at about 2× those.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.control.identification import identify_loop
from piezo_opt.learning.harmonic import HarmonicLearning, HarmonicSettings, noise_floor_um
from piezo_opt.learning.harmonic_session import HarmonicRule
from piezo_opt.learning.ilc import LEARNING_MODE_SHIFT, PeriodicILC
from piezo_opt.paper import table3_periods
from piezo_opt.plant.drift import DriftingStage, StageDrift
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.seeding import run_seed, scoring_seed
from piezo_opt.studies.noise_drift import drift_sweep
from piezo_opt.studies.reproduce.references import reference_sine


@pytest.fixture(scope="module")
def loop():
    stage = PiezoStage(seed=0)
    fb = design_for_stage(stage).controller()
    ident = identify_loop(stage, seed=0, min_mode_shift=LEARNING_MODE_SHIFT)
    return stage, fb, ident


def _sine(stage, f):
    return reference_sine(stage, f, n_periods=table3_periods(f))


def _session(plant, traj, fb, ident, n_runs, **kw):
    ilc = PeriodicILC(n_runs, rule=HarmonicRule(loop=ident), **kw)
    curve = ilc.run(plant, traj, fb, seed=0)
    return (
        ilc,
        np.array([r.e_rms_um for r in curve.runs]),
        ilc.score(plant, traj, fb, seed=0).e_rms_um,
    )


def test_run_seeds_are_fresh_and_reproducible():
    seeds = [run_seed(0, k) for k in range(50)]
    assert len(set(seeds)) == 50
    assert seeds == [run_seed(0, k) for k in range(50)]
    assert run_seed(1, 1) != run_seed(0, 1)
    assert scoring_seed(3) == run_seed(3, 0)
    assert run_seed(None, 2) == run_seed(0, 2)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="integer >= 0"):
            run_seed(bad, 1)


def test_every_learning_run_draws_its_own_noise(loop):
    stage, fb, ident = loop
    traj = _sine(stage, 100.0)
    ilc = PeriodicILC(2, rule=HarmonicRule(loop=ident))
    ilc.run(stage, traj, fb, seed=0)
    # the last run's measured noise is that of run 2's seed, not of the session seed
    again = simulate(stage, traj, ilc.last_result_.u_ff, fb, seed=run_seed(0, 2))
    np.testing.assert_array_equal(again.y, ilc.last_result_.y)
    other = simulate(stage, traj, ilc.last_result_.u_ff, fb, seed=0)
    assert not np.array_equal(other.y, ilc.last_result_.y)


def test_ilc_at_1hz_reaches_twice_its_noise_floor_with_fresh_noise(loop):
    stage, fb, ident = loop
    traj = _sine(stage, 1.0)
    n = round(traj.period_s * traj.fs_hz)
    floor = noise_floor_um(ident.nominal.model(), fb, stage.fs, n, stage.params.sensor_noise_um)
    assert 0.3e-3 < floor < 0.4e-3  # |T|·σ of the robust loop: 0.345 nm
    _, _, harmonic = _session(stage, traj, fb, ident, 10)
    assert harmonic < 2.0 * floor  # measured 0.62 nm (1.8× the floor)
    # the fixed filter (Q open to Nyquist) learns the noise of every run: 11 nm
    fixed = PeriodicILC(10, method="filter", loop_models=list(ident.models().values()))
    fixed.run(stage, traj, fb, seed=0)
    fixed_scored = fixed.score(stage, traj, fb, seed=0).e_rms_um
    assert fixed_scored > 5.0 * harmonic


def test_ilc_at_100hz_converges_to_a_few_nm_without_a_monitor_event(loop):
    stage, fb, ident = loop
    ilc, runs, scored = _session(stage, _sine(stage, 100.0), fb, ident, 10)
    assert scored < 5e-3  # measured 2.48 nm (IFF+FB 553 nm, the fixed filter 6.7 nm)
    assert np.all(runs[1:] < runs[0])
    assert ilc.learning_.events == []  # the nominal stage never triggers the monitor


@pytest.mark.parametrize("shift", [-0.05, 0.05, -0.10])
def test_a_mode_step_after_identification_is_refitted_and_converges(loop, shift):
    stage, fb, ident = loop
    drifted = PiezoStage(
        replace(stage.params, mode_freq_hz=stage.params.mode_freq_hz * (1 + shift)), seed=0
    )
    ilc, runs, scored = _session(drifted, _sine(stage, 100.0), fb, ident, 12)
    refits = [e for e in ilc.learning_.events if e.action.startswith("mode refit")]
    assert refits, "the monitor did not refit the mode of the drifted stage"
    true_mode = stage.params.mode_freq_hz * (1 + shift)
    assert refits[0].mode_hz == pytest.approx(true_mode, rel=0.01)  # measured within 0.2 %
    assert np.all(runs[1:] <= runs[0])  # no run above run 1
    assert scored < 4e-3  # measured 1.61 / 1.67 / 2.07 nm after 12 runs; undrifted 2.48 nm (10)


def test_a_slow_mode_ramp_is_followed(loop):
    stage, fb, ident = loop
    _, _, undrifted = _session(stage, _sine(stage, 100.0), fb, ident, 10)
    plant = DriftingStage(drift=StageDrift(mode_ramp=-0.10, ramp_runs=50), seed=0)
    _, runs, _ = _session(plant, _sine(stage, 100.0), fb, ident, 55)
    assert plant.run == 55 + 1  # every session run and the scoring run moved the stage
    # the bound: 3× the undrifted unit's score at every run after run 10 (measured:
    # undrifted 2.5 nm, the ramp's runs 11–55 at most 5.7 nm, mostly 1.3–2.7)
    assert runs[10:].max() < 3.0 * undrifted


def test_stage_drift_moves_the_parameters_per_run():
    base = StageParams()
    d = StageDrift(mode_step=-0.05, mode_ramp=-0.05, ramp_runs=10, damping_factor=0.5)
    assert d.params_at(base, 1).mode_freq_hz == pytest.approx(0.95 * base.mode_freq_hz)
    assert d.params_at(base, 11).mode_freq_hz == pytest.approx(0.90 * base.mode_freq_hz)
    assert d.params_at(base, 50).mode_freq_hz == pytest.approx(0.90 * base.mode_freq_hz)
    assert d.params_at(base, 6).mode_damping == pytest.approx(0.5 * base.mode_damping)
    for bad in ({"ramp_runs": 0}, {"gain_factor": 0.0}, {"mode_step": -1.0}):
        with pytest.raises(ValueError):
            StageDrift(**bad)
    plant = DriftingStage(base, d, use_compiler=False)
    assert plant.run == 0
    plant.reset()
    assert plant.run == 1 and plant.params.mode_freq_hz == pytest.approx(0.95 * 2100.0)


def test_harmonic_learning_checks_its_inputs(loop):
    stage, fb, ident = loop
    hl = HarmonicLearning(ident, fb, stage.fs, 200, 0.0025)
    with pytest.raises(ValueError, match="n_period"):
        hl.step(np.zeros(199), np.zeros(200), 1.0)
    with pytest.raises(ValueError, match="e_um"):
        hl.step(np.zeros(200), np.full(200, np.nan), 1.0)
    with pytest.raises(ValueError, match="noise_um"):
        HarmonicLearning(ident, fb, stage.fs, 200, 0.0)
    with pytest.raises(ValueError, match="margin"):
        HarmonicSettings(margin=1.5)
    with pytest.raises(ValueError, match="method='filter'"):
        PeriodicILC(2, method="harmonic", loop_models=[ident.nominal.model()]).run(
            stage, _sine(stage, 100.0), fb
        )


def test_a_noise_only_error_learns_nothing(loop):
    stage, fb, ident = loop
    n, sigma = 200, 0.0025
    hl = HarmonicLearning(ident, fb, stage.fs, n, sigma)
    rng = np.random.default_rng(1)
    table = np.full(n, 5.0)
    for _ in range(5):
        table = hl.step(table, sigma * rng.standard_normal(n), sigma)
    # the false-alarm threshold keeps every noise-only harmonic out (5 runs × 99 harmonics)
    assert hl.active.sum() <= 1
    assert np.ptp(table) < 1e-3  # V


def test_drawn_units_with_a_random_mode_step_all_halve_their_error():
    # measured on 40 units: all halve, none diverges, run 10 median 4.0 nm, worst 75 nm
    sweep = drift_sweep(3, workers=1, seed=1)
    assert len(sweep.units) == 3
    assert all(abs(u.mode_step) <= 0.05 for u in sweep.units)
    assert sweep.halved_fraction == 1.0 and sweep.n_diverged == 0
    assert json.loads(json.dumps(sweep.to_dict()))["n_diverged"] == 0


def test_the_noise_floor_takes_an_integrating_controller():
    import control

    ts = 1e-3
    plant = control.tf([0.5], [1.0, -0.5], ts)  # a first-order lag, DC gain 1 µm/V
    integral = control.tf([0.2, 0.0], [1.0, -1.0], ts)  # infinite at DC, where T = 1
    floor = noise_floor_um(plant, integral, 1.0 / ts, 100, 0.01)
    assert np.isfinite(floor)
    # T = 1 at DC alone already gives σ/√N; |T| ≤ 1.6 everywhere for this loop
    assert 0.01 / np.sqrt(100) < floor < 0.016
