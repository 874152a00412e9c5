import numpy as np
import pytest

from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.io import RecordedRun
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories
from piezo_opt.training.dataset import (
    Dataset,
    dataset_from_runs,
    learning_samples,
    output_features,
    period_phases,
    training_runs,
)


@pytest.fixture(scope="module")
def runs():
    pid = DiscretePID(PIDGains(kp=0.005, ki=12.0, notch_hz=2100.0))
    return training_runs(PiezoStage(), pid, freqs_hz=(10.0, 100.0), samples_per_freq=1000)


def test_reference_dataset_targets_are_the_total_control(runs):
    res = runs[0]
    ds = Dataset.from_result(res, max_samples=None)
    keep = res.t >= 0.1 - 0.5 / 20_000  # first period (10 Hz) skipped
    np.testing.assert_array_equal(ds.U, res.u[keep])
    np.testing.assert_array_equal(ds.X, res.trajectory.features()[keep])
    assert ds.features == "reference"


def test_default_training_set_balances_frequencies(runs):
    ds = dataset_from_runs(runs, samples_per_run=1000)
    assert ds.n_samples == 2000 and ds.n_runs == 2
    assert np.all(np.isfinite(ds.X))


def test_groups_number_the_runs_of_a_training_set(runs):
    ds = dataset_from_runs(runs, samples_per_run=300)
    # whole periods: 300 of the 10 Hz run's 2000-sample period (every 7th), one 100 Hz period
    np.testing.assert_array_equal(ds.groups, np.repeat([0, 1], [286, 200]))
    both = Dataset.concatenate([ds, ds])
    np.testing.assert_array_equal(np.unique(both.groups), [0, 1, 2, 3])
    with pytest.raises(ValueError, match="groups"):
        Dataset(ds.X, ds.U, groups=np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match="groups"):
        Dataset(ds.X, ds.U, groups=np.zeros(ds.n_samples))
    few = ds.per_group(50)  # a regular stride: every 6th of 286, every 4th of 200
    np.testing.assert_array_equal(few.groups, np.repeat([0, 1], [48, 50]))
    np.testing.assert_array_equal(few.X[:48], ds.X[0:286:6])
    np.testing.assert_array_equal(few.X[48:], ds.X[286::4])
    assert ds.per_group(1000).n_samples == 486
    with pytest.raises(ValueError, match="positive"):
        ds.per_group(0)


def test_output_features_follow_the_measured_position(runs):
    res = runs[1]  # 100 Hz
    ds = Dataset.from_result(res, features="output", max_samples=None, skip_periods=0)
    # u[k] is paired with the position it produced, y[k + 1]
    diff = ds.X[200:, 0] - res.y[201:]  # after the start-up; the filter removes mode ringing
    assert np.sqrt(np.mean(diff**2)) < 0.1 and np.max(np.abs(diff)) < 0.5
    assert ds.U.size == res.y.size - 1


def test_output_features_of_a_known_sine():
    fs = 20_000.0
    traj = trajectories.sine(50.0, n_periods=4, fs_hz=fs)
    noisy = traj.r + np.random.default_rng(0).normal(0, 0.0025, traj.n_samples)
    f = output_features(noisy, fs, 1000.0)
    mid = slice(2000, 6000)
    np.testing.assert_allclose(f[mid, 1], traj.v[mid], atol=0.01 * np.abs(traj.v).max())
    np.testing.assert_allclose(f[mid, 2], traj.a[mid], atol=0.02 * np.abs(traj.a).max())
    with pytest.raises(ValueError, match="filter_hz"):
        output_features(noisy, fs, 15_000.0)


def test_recorded_run_gives_the_same_targets(runs):
    res = runs[0]
    run = RecordedRun.from_result(res)
    ds = Dataset.from_recorded(run)
    np.testing.assert_array_equal(ds.U, res.u_ff + res.u_fb)
    # numerical derivatives of the recorded reference agree with the analytic ones
    mid = slice(100, -100)
    np.testing.assert_allclose(
        ds.X[mid, 1], res.trajectory.v[mid], atol=1e-3 * np.abs(res.trajectory.v).max()
    )


def test_bad_datasets():
    with pytest.raises(ValueError, match="non-finite"):
        Dataset(np.full((3, 4), np.nan), np.ones(3))
    with pytest.raises(ValueError, match="features"):
        Dataset(np.ones((3, 4)), np.ones(3), features="model")
    a = Dataset(np.ones((3, 4)), np.ones(3))
    b = Dataset(np.ones((3, 4)), np.ones(3), features="output")
    with pytest.raises(ValueError, match="mix"):
        Dataset.concatenate([a, b])


def test_learning_samples_weight_every_phase_equally():
    fs = 2000.0
    traj = trajectories.sine(4.0, n_periods=7, fs_hz=fs)  # 500 samples per period
    idx = learning_samples(traj, skip_periods=1, max_samples=2000)
    # the last four whole periods: every phase exactly four times
    np.testing.assert_array_equal(idx, np.arange(7 * 500 - 2000, 7 * 500))
    assert np.all(np.bincount(idx % 500) == 4)
    # a period longer than max_samples: every 3rd sample of the last period
    idx = learning_samples(traj, skip_periods=1, max_samples=200)
    np.testing.assert_array_equal(idx, np.arange(3000, 3500)[::3])
    # all samples after the transient when they fit
    np.testing.assert_array_equal(learning_samples(traj, 1, 10_000), np.arange(500, 3500))
    np.testing.assert_array_equal(learning_samples(traj, 0, None), np.arange(3500))
    # a period that is not a whole number of samples: evenly spread
    odd = trajectories.sine(70.0, n_periods=20, fs_hz=20_000.0)
    idx = learning_samples(odd, skip_periods=1, max_samples=1000)
    assert idx.size == 1000 and idx[0] >= round(20_000 / 70) and idx[-1] == odd.t.size - 1
    assert np.all(np.diff(idx) > 0)
    with pytest.raises(ValueError, match="no samples after skip_periods=8"):
        learning_samples(traj, skip_periods=8)
    with pytest.raises(ValueError, match="max_samples must be >= 1"):
        learning_samples(traj, max_samples=0)


def test_run_dataset_keeps_the_learning_samples(runs):
    res = runs[0]
    data = Dataset.from_result(res, skip_periods=1, max_samples=1500)
    idx = learning_samples(res.trajectory, 1, 1500)
    np.testing.assert_array_equal(data.X, res.trajectory.features()[idx])
    np.testing.assert_array_equal(data.U, res.u[idx])


def test_period_phases_weight_every_phase_alike():
    long = period_phases(1000, 300)  # every 4th sample of a long period
    assert np.array_equal(long, np.arange(0, 1000, 4))
    short = period_phases(100, 350)  # a short period repeated whole
    assert short.size == 300 and np.array_equal(np.bincount(short), np.full(100, 3))
    assert np.array_equal(period_phases(5, 5), np.arange(5))
    with pytest.raises(ValueError, match="n_samples"):
        period_phases(10, 0)
