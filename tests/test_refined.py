"""Offline training data refined by filtered learning, and the held-out tracking check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage, stage_model_set
from piezo_opt.learning.ilc import filter_for_trajectory
from piezo_opt.learning.refined import held_out_tracking, refined_training_data
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories


@pytest.fixture(scope="module")
def case():
    stage = PiezoStage(seed=0)
    design = design_for_stage(stage)
    models = list(stage_model_set(stage).values())
    trajs = [trajectories.sine(f, n_periods=3, fs_hz=stage.fs) for f in (50.0, 100.0)]
    return stage, design, models, trajs


@pytest.fixture(scope="module")
def refined(case):
    stage, design, models, trajs = case
    return refined_training_data(
        stage, trajs, design.controller(), models, n_iterations=4, samples_per_trajectory=500
    )


def test_refined_data_shapes_groups_and_learning_curve(case, refined):
    stage, _, _, trajs = case
    d = refined.dataset
    # every phase weighted the same: one 50 Hz period (400 samples), the 100 Hz period twice
    assert d.n_samples == 800 and d.X.shape == (800, 4) and d.features == "reference"
    assert np.all(np.isfinite(d.X)) and np.all(np.isfinite(d.U))
    np.testing.assert_array_equal(d.groups, np.repeat([0, 1], 400))
    lo, hi = stage.u_range_v
    assert d.U.min() >= lo and d.U.max() <= hi
    assert refined.names == tuple(t.name for t in trajs)
    for curve, table, traj in zip(refined.e_rms_um, refined.feedforward_v, trajs, strict=True):
        assert len(curve) == 5  # feedback only, then after each of 4 updates
        assert curve[-1] < 0.2 * curve[0]  # the filter halves the error per run (γ = 0.5)
        assert table.shape == (round(traj.period_s * traj.fs_hz),)
    # the samples pair the reference's features with the converged table, phase by phase
    np.testing.assert_array_equal(d.U[:400], refined.feedforward_v[0])
    np.testing.assert_array_equal(d.X[:400], trajs[0].features()[-400:])
    np.testing.assert_array_equal(d.U[400:], np.tile(refined.feedforward_v[1], 2))
    np.testing.assert_array_equal(d.X[400:], np.tile(trajs[1].features()[-200:], (2, 1)))
    summary = refined.to_dict()
    assert summary["n_iterations"] == 4 and len(summary["e_rms_um_per_iteration"]) == 2
    assert refined.sources == ("learned", "learned")
    assert summary["table_source"] == {t.name: "learned" for t in trajs}


def test_a_trajectory_learning_cannot_improve_gets_the_feedback_control(case):
    """A filter whose L has the wrong sign learns the wrong way: run 2 is worse, the guard
    keeps feedback only, and the data are that run's total control, not its 0 V table."""
    stage, design, models, trajs = case
    traj = trajs[1]
    good = filter_for_trajectory(traj, models, design.controller())[0]
    filt = dataclasses.replace(good, l_gain=-good.l_gain)
    out = refined_training_data(
        stage,
        [traj],
        design.controller(),
        learning_filters=[filt],
        n_iterations=3,
        samples_per_trajectory=200,
    )
    curve = out.e_rms_um[0]
    assert curve[1] > 1.1 * curve[0]  # the wrong-way update, stopped by the guard
    assert out.sources == ("feedback",)
    fb_only = simulate(stage, traj, None, design.controller(), seed=0)
    np.testing.assert_allclose(out.feedforward_v[0], fb_only.u[-200:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.dataset.U, fb_only.u[-200:], rtol=0, atol=1e-12)
    assert np.ptp(out.feedforward_v[0]) > 1.0  # the stage's control, not 0 V
    assert out.to_dict()["table_source"] == {traj.name: "feedback"}


def test_refined_data_from_the_measured_output_and_given_filters(case):
    stage, design, models, trajs = case
    filters = [filter_for_trajectory(t, models, design.controller())[0] for t in trajs]
    out = refined_training_data(
        stage,
        trajs,
        design.controller(),
        learning_filters=filters,
        n_iterations=2,
        features="output",
        samples_per_trajectory=100,
    )
    assert out.dataset.features == "output" and out.dataset.n_samples == 200
    assert np.all(np.isfinite(out.dataset.X)) and out.filters[0] is filters[0]


def test_refined_data_rejects_bad_input(case):
    stage, design, models, trajs = case
    pid = design.controller()
    with pytest.raises(ValueError, match="trajectories"):
        refined_training_data(stage, [], pid, models)
    with pytest.raises(ValueError, match="loop_models"):
        refined_training_data(stage, trajs, pid)
    with pytest.raises(ValueError, match="one filter per trajectory"):
        refined_training_data(stage, trajs, pid, learning_filters=[])
    with pytest.raises(ValueError, match="n_iterations"):
        refined_training_data(stage, trajs, pid, models, n_iterations=0)
    with pytest.raises(ValueError, match="features"):
        refined_training_data(stage, trajs, pid, models, features="input")
    short = trajectories.sine(100.0, n_periods=1, fs_hz=stage.fs)
    with pytest.raises(ValueError, match="two"):
        refined_training_data(stage, [short], pid, models)


def test_held_out_tracking_runs_each_network_on_the_trajectory_it_did_not_see(case, refined):
    stage, design, _, trajs = case
    e = held_out_tracking(
        stage, refined.dataset, trajs, design.controller(), n_hidden=5, max_iter=20
    )
    assert len(e) == 2 and all(np.isfinite(v) and v > 0 for v in e)
    one = held_out_tracking(
        stage, refined.dataset, trajs, design.controller(), held_out=[1], n_hidden=5, max_iter=20
    )
    assert one == [e[1]]  # the same fit and run, seeded
    with pytest.raises(ValueError, match="held_out"):
        held_out_tracking(stage, refined.dataset, trajs, design.controller(), held_out=[2])
    with pytest.raises(ValueError, match="groups"):
        held_out_tracking(stage, refined.dataset, trajs[:1], design.controller(), n_hidden=5)
