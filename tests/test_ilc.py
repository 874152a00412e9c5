"""Filtered run-to-run learning (docs/design.md §8): plain ILC and the network learner.

Values measured on the built-in stage (seed 0, default robust loop, 100 Hz sine of 5
periods; the same under OPENBLAS_CORETYPE = default / Sandybridge): ILC+FB 17.20 → 0.0107 µm
rms in 10 runs (each run × 0.37–0.60); the network learner with the filtered target from
PID only 17.20 → 0.278 µm (stops on its 1 % rule at run 8); the paper's total-control
target stops on its divergence guard (best 3.59 µm).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import stage_model_set
from piezo_opt.learning import PeriodicILC, RunToRunLearner, filter_for_trajectory
from piezo_opt.learning.ilc import filtered_target, identified_loop_models
from piezo_opt.learning.learner import hidden_candidates
from piezo_opt.learning.periodic import period_samples, tile_period
from piezo_opt.models.memory import MemoryRBFNetwork, MemoryTail
from piezo_opt.plant.protocol import FunctionPlant
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.seeding import run_seed
from piezo_opt.signals import trajectories


def _monotone(e: np.ndarray, factor: float = 1.02) -> bool:
    return bool(np.all(e[1:] <= factor * e[:-1]))


def test_period_samples_and_tiling():
    traj = trajectories.sine(100.0, n_periods=3, fs_hz=20_000.0)
    assert period_samples(traj) == 200
    with pytest.raises(ValueError, match="not a whole number"):
        period_samples(trajectories.sine(70.0, n_periods=3, fs_hz=20_000.0))
    flat = trajectories.from_samples(np.arange(50) / 1000.0, np.linspace(10, 20, 50))
    with pytest.raises(ValueError, match="periodic"):
        period_samples(flat)
    p = np.arange(4.0)
    out = tile_period(p, 10)
    np.testing.assert_array_equal(out[-4:], p)
    np.testing.assert_array_equal(out, [2, 3, 0, 1, 2, 3, 0, 1, 2, 3])


def test_filtered_target_is_the_filter_update_plus_the_feedback_dc(stage_loop, sine100):
    stage, design = stage_loop
    filt, _ = filter_for_trajectory(sine100, list(stage_model_set(stage).values()), design.gains)
    res = simulate(stage, sine100, None, design.controller(), seed=0)
    n = filt.n_period
    expected = filt.update(res.u_ff[-n:], (res.r - res.y)[-n:]) + res.u_fb[-n:].mean()
    got = filtered_target(filt, res)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    clipped = filtered_target(filt, res, u_range_v=(0.0, 1.0))
    assert clipped.min() >= 0.0 and clipped.max() <= 1.0
    # the mean of the next feedforward is the mean total control of the run (L = 0 at DC)
    assert got.mean() == pytest.approx((res.u_ff[-n:] + res.u_fb[-n:]).mean(), abs=1e-9)


def test_plain_ilc_converges_monotonically_at_100hz(stage_loop, sine100):
    stage, design = stage_loop
    ilc = PeriodicILC(10, method="filter")
    curve = ilc.run(stage, sine100, design.controller(), seed=0)
    e = curve.e_rms_um
    print("\nILC+FB", np.round(e, 4), ilc.filter_.gamma, ilc.filter_.q_cutoff_hz)
    assert len(curve.runs) == 10 and curve.mode == "ilc"
    assert _monotone(e)
    # measured 0.0107 µm after 10 runs (6.2e-4 of run 1): a filter or target that stops
    # halving the error per run crosses 2×
    assert e[-1] < 0.025
    # the check the filter was chosen by: a contraction on every model of the set
    assert ilc.filter_report_["max_contraction"] <= 0.9
    assert ilc.feedforward_.shape == (sine100.n_samples,)
    lo, hi = stage.u_range_v
    assert ilc.feedforward_.min() >= lo and ilc.feedforward_.max() <= hi


def test_filtered_network_learner_is_monotone_where_the_paper_target_diverges(stage_loop, sine100):
    stage, design = stage_loop
    filtered = RunToRunLearner(n_runs=10, seed=0).run(stage, sine100, design.controller(), seed=0)
    e = filtered.e_rms_um
    print("\nfiltered", np.round(e, 4), filtered.stop_reason)
    assert filtered.settings["target"] == "filtered"
    assert _monotone(e)
    assert filtered.stop_reason != "diverging"
    # measured 0.278 µm (1.6e-2 of run 1, stopped on the 1 % rule): bound 0.4 µm, 1.4×
    assert e[-1] < 0.4
    paper = RunToRunLearner(target="paper", n_runs=10, seed=0).run(
        stage, sine100, design.controller(), seed=0
    )
    print("paper", np.round(paper.e_rms_um, 4), paper.stop_reason)
    assert paper.stop_reason == "diverging"
    assert paper.e_rms_um.min() > 5 * e[-1]


def test_refit_places_the_nodes_on_the_trajectory(stage_loop, sine100):
    stage, design = stage_loop
    start = RunToRunLearner(n_hidden=10, n_runs=1, seed=0)
    start.run(stage, sine100, design.controller(), seed=0)
    net = start.network_
    learner = RunToRunLearner(network=net, init="refit", n_runs=3, seed=0)
    curve = learner.run(stage, sine100, design.controller(), seed=0)
    assert curve.settings["init"] == "refit"
    assert learner.network_.scaler_ is not net.scaler_
    assert curve.e_rms_um[2] < curve.e_rms_um[0]


def test_filtered_learning_checks_its_inputs(stage_loop, sine100):
    stage, design = stage_loop
    with pytest.raises(ValueError, match="features='reference'"):
        RunToRunLearner(features="output").run(stage, sine100, design.controller())
    with pytest.raises(ValueError, match="refit"):
        RunToRunLearner(init="refit").run(stage, sine100, design.controller())
    with pytest.raises(ValueError, match="needs the feedback"):
        RunToRunLearner().run(stage, sine100, None)
    odd = trajectories.sine(70.0, n_periods=3, fs_hz=stage.fs)
    with pytest.raises(ValueError, match="whole number"):
        RunToRunLearner().run(stage, odd, design.controller())
    other = trajectories.sine(50.0, n_periods=3, fs_hz=stage.fs)
    filt, _ = filter_for_trajectory(other, list(stage_model_set(stage).values()), design.gains)
    with pytest.raises(ValueError, match="samples per period"):
        RunToRunLearner(learning_filter=filt).run(stage, sine100, design.controller())
    with pytest.raises(ValueError, match="samples per period"):
        PeriodicILC(2, learning_filter=filt).run(stage, sine100, design.controller())
    with pytest.raises(ValueError, match="target"):
        RunToRunLearner(target="total").run(stage, sine100, design.controller())
    with pytest.raises(ValueError, match="n_runs"):
        PeriodicILC(0).run(stage, sine100, design.controller())


def test_candidate_node_counts_are_chosen_by_the_tracking_error_they_cost(stage_loop, sine100):
    stage, design = stage_loop
    learner = RunToRunLearner((15, 60), n_runs=2, seed=0)
    curve = learner.run(stage, sine100, design.controller(), seed=0)
    choice = curve.settings["hidden_choice"]
    errors = choice["predicted_e_rms_um"]
    assert set(errors) == {"15", "60"}
    assert all(e > 0 for e in errors.values())
    best = min(errors.values())
    # the smallest J within the tolerance of the best predicted error
    expected = min(int(j) for j, e in errors.items() if e <= 1.2 * best)
    assert choice["n_hidden"] == expected == learner.network_.n_hidden
    # what the choice must be: no rejected smaller candidate was within the tolerance (it
    # could not carry the first target: measured 15 nodes 0.109 µm against 60 nodes'
    # 0.0676, the 21st harmonic on the mode), and none kept costs more than 1.2× the best
    chosen = choice["n_hidden"]
    assert errors[str(chosen)] <= 1.2 * best
    assert all(e > 1.2 * best for j, e in errors.items() if int(j) < chosen)
    # at 100 Hz (200 samples per period) both candidates are tried at their own size
    assert choice["candidates"] == [15, 60]
    with pytest.raises(ValueError, match="target='filtered'"):
        RunToRunLearner((15, 30), target="paper").run(stage, sine100, design.controller())
    with pytest.raises(ValueError, match="positive integer"):
        RunToRunLearner((15, 2.5)).run(stage, sine100, design.controller())


def test_a_black_box_plant_gets_its_loop_identified_for_the_filter(stage_loop, sine100):
    stage, design = stage_loop
    box = FunctionPlant(lambda u: 15.0 * u, fs=stage.fs)  # 15 µm/V, no dynamics
    ilc = PeriodicILC(3, method="filter")
    curve = ilc.run(box, sine100, design.controller(), seed=0)
    assert ilc.filter_report_["max_contraction"] <= 0.9
    # measured 11.3 µm → 1.13e-7 µm after one learning run (the same on the default and
    # Sandybridge kernels): the identified 15 µm/V makes L the plant's exact inverse, so the
    # error falls to the identification's precision; a filter off by 1 % would leave 1e-2
    assert curve.e_rms_um[1] < 1e-6 * curve.e_rms_um[0]
    assert curve.e_rms_um[2] < 1e-6 * curve.e_rms_um[0]


def test_plain_ilc_guard_restores_the_best_table_outside_the_check(stage_loop, sine100):
    """A filter identified on one unit, used on a unit whose mode is 10 % lower, diverges
    (bench_learning: 17.1, 6.8, 3.2, 6.0, 17.9 … µm); the guard stops and replays the best."""
    stage, design = stage_loop
    filt, _ = filter_for_trajectory(sine100, identified_loop_models(stage), design.gains)
    low = PiezoStage(
        params=dataclasses.replace(stage.params, mode_freq_hz=0.9 * stage.params.mode_freq_hz),
        seed=0,
    )
    free = PeriodicILC(6, learning_filter=filt, rise_tol=None).run(
        low, sine100, design.controller(), seed=0
    )
    guarded = PeriodicILC(6, learning_filter=filt).run(low, sine100, design.controller(), seed=0)
    print("\nfree", np.round(free.e_rms_um, 3), "guarded", np.round(guarded.e_rms_um, 3))
    assert free.e_rms_um[-1] > free.e_rms_um.min() * 2  # the iteration outside its check
    assert guarded.stop_reason == "diverging"
    k = guarded.stopped_at_run
    assert not any(r.learned for r in guarded.runs[k - 1 :])
    # after the stop the best run's table is replayed: the error returns to the best run's
    np.testing.assert_allclose(guarded.e_rms_um[-1], guarded.e_rms_um.min(), rtol=1e-9)


def test_candidates_larger_than_a_period_are_reduced_to_one_node_per_phase(stage_loop):
    stage, design = stage_loop
    short = trajectories.sine(1000.0, n_periods=6, fs_hz=stage.fs)  # 20 samples per period
    curve = RunToRunLearner((15, 60), n_runs=2, seed=0).run(
        stage, short, design.controller(), seed=0
    )
    choice = curve.settings["hidden_choice"]
    assert choice["candidates"] == [15, 20]
    assert set(choice["predicted_e_rms_um"]) == {"15", "20"}
    # 20 nodes on 20 phases carry the target exactly: nothing left to move the error
    assert choice["predicted_e_rms_um"]["20"] < 1e-6 * choice["predicted_e_rms_um"]["15"]
    assert choice["n_hidden"] == 20
    both = RunToRunLearner((30, 60), n_runs=2, seed=0)
    curve = both.run(stage, short, design.controller(), seed=0)
    assert curve.settings["hidden_choice"]["candidates"] == [20]
    assert both.network_.n_hidden == 20


def test_hidden_candidates_reduce_keep_order_and_drop_duplicates():
    assert hidden_candidates((15, 30, 60, 90), 50) == (15, 30, 50)
    assert hidden_candidates((90, 15, 60), 200) == (90, 15, 60)
    assert hidden_candidates((30, 60), 20) == (20,)
    with pytest.raises(ValueError, match="n_phases"):
        hidden_candidates((15,), 0)


def _static_tail(stage, traj):
    """A memory tail that is the stage's mean static inverse, u = r / slope (V)."""
    slope = stage.stroke_um() / (stage.params.u_max_v - stage.params.u_min_v)
    coef = np.zeros(7 + 3 * 2)
    coef[1] = 1.0 / slope
    return MemoryTail((2.0, 8.0), 50.0, 40.0, float(np.max(np.abs(traj.v))), tuple(coef))


def test_learning_on_a_base_feedforward_learns_what_it_leaves(stage_loop, sine100):
    stage, design = stage_loop
    tail = _static_tail(stage, sine100)
    learner = RunToRunLearner(n_hidden=15, base=tail, n_runs=4, seed=0)
    curve = learner.run(stage, sine100, design.controller(), seed=0)
    e = curve.e_rms_um
    # run 1 plays the base alone, saturated to the stage's input range
    lo, hi = stage.u_range_v
    alone = simulate(
        stage,
        sine100,
        np.clip(tail.predict(sine100), lo, hi),
        design.controller(),
        seed=run_seed(0, 1),  # run 1's own noise
    )
    assert e[0] == pytest.approx(alone.e_rms_um, rel=1e-12)
    # measured 2.69 → 1.15 → 0.539 → 0.336 µm (0.125 of run 1; the same on the default and
    # Sandybridge kernels): bound at 2×
    assert e[-1] < 0.25 * e[0]
    # the residual network's bounds are symmetric; the session's feedforward adds the base
    assert learner.network_.output_bounds == (-10.0, 10.0)
    ff = learner.feedforward_
    assert isinstance(ff, MemoryRBFNetwork) and ff.tail_ is tail and ff.network_ is learner.network_
    by_hand = np.clip(tail.predict(sine100) + learner.network_.predict(sine100.features()), lo, hi)
    np.testing.assert_allclose(ff.feedforward(sine100), by_hand, rtol=0, atol=1e-12)
    assert learner.get_params()["base"] is tail
    assert learner.curve_.settings["base"] == tail.to_dict()


def test_a_base_needs_the_filtered_target_and_no_start_network(stage_loop, sine100):
    stage, design = stage_loop
    tail = _static_tail(stage, sine100)
    with pytest.raises(ValueError, match="base"):
        RunToRunLearner(base=tail, target="paper").run(stage, sine100, design.controller())
    net = RunToRunLearner(n_hidden=5, n_runs=2, seed=0)
    net.run(stage, sine100, design.controller(), seed=0)
    with pytest.raises(ValueError, match="no start network"):
        RunToRunLearner(base=tail, network=net.network_).run(stage, sine100, design.controller())
    with pytest.raises(TypeError, match="MemoryTail"):
        RunToRunLearner(base="tail").run(stage, sine100, design.controller())
