import numpy as np
import pytest

from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.plant.protocol import FunctionPlant, OpenLoopPlant
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories


@pytest.fixture(scope="module")
def stage():
    return PiezoStage(seed=3)


@pytest.fixture
def pid():
    return DiscretePID(PIDGains(kp=0.005, ki=12.0, notch_hz=2100.0))


def test_compiled_and_step_paths_agree_on_the_stage(stage, pid):
    traj = trajectories.sine(100.0, n_periods=3)
    u_ff = traj.r / 10.0
    a = simulate(stage, traj, u_ff, pid, seed=1)
    b = simulate(stage, traj, u_ff, pid, seed=1, path="step")
    assert (a.path, b.path) == ("compiled", "step")
    for name in ("y", "y_true", "u_fb", "u"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-9, rtol=0)
    assert a.n_saturated == b.n_saturated
    assert a.e_rms_um == pytest.approx(b.e_rms_um, abs=1e-9)


def test_pid_tracks_a_slow_sine(stage, pid):
    traj = trajectories.sine(1.0, n_periods=2)
    res = simulate(stage, traj, feedback=pid)
    # a slow loop (≈ 20 Hz crossover) keeps the 1 Hz error within 10 % of the 40 µm amplitude
    assert res.e_max_um < 4.0
    assert res.e_rms_um < 2.5
    fast = simulate(stage, trajectories.sine(10.0, n_periods=2), feedback=pid)
    assert fast.e_rms_um > 3 * res.e_rms_um
    assert res.n_saturated == 0
    # measured and true metrics differ by about the sensor noise
    assert abs(res.e_rms_measured_um - res.e_rms_um) < 0.01


def test_result_signals_and_window(stage, pid):
    traj = trajectories.sine(50.0, n_periods=4)
    res = simulate(stage, traj, feedback=pid)
    assert isinstance(res, TrackingResult)
    n = traj.n_samples
    for name in ("y", "y_true", "u_ff", "u_fb", "u", "e"):
        assert getattr(res, name).shape == (n,)
    assert res.window.sum() == 400  # one period of 50 Hz at 20 kHz
    assert res.window[-1] and not res.window[0]
    np.testing.assert_allclose(res.e, traj.r - res.y_true)
    assert res.y[0] == 0.0  # measurement before the first sample
    assert np.all((res.u >= 0.0) & (res.u <= 10.0))
    m = res.metrics()
    assert set(m) == {
        "e_max_um",
        "e_rms_um",
        "e_max_measured_um",
        "e_rms_measured_um",
        "n_saturated",
    }
    full = simulate(stage, traj, feedback=pid, window="all")
    assert full.e_max_um >= res.e_max_um


def test_saturation_is_counted_in_the_loop(stage):
    traj = trajectories.sine(10.0, n_periods=2)
    u_ff = np.full(traj.n_samples, 12.0)
    a = simulate(stage, traj, u_ff)
    b = simulate(stage, traj, u_ff, path="step")
    assert a.n_saturated == b.n_saturated == traj.n_samples
    assert np.all(a.u == 10.0)


def test_open_loop_feedforward_and_callable(stage):
    traj = trajectories.sine(10.0, n_periods=2)
    a = simulate(stage, traj, lambda tr: tr.r / 10.0)
    b = simulate(stage, traj, traj.r / 10.0)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.u_fb, 0.0)


def test_any_plant_runs_in_the_step_loop(pid):
    """A user's first-order plant: the loop runs and the integrator removes the error."""
    state = {"y": 0.0}

    def step(u):
        state["y"] = 0.9 * state["y"] + 0.1 * 10.0 * u
        return state["y"]

    plant = FunctionPlant(step, fs=20_000.0, reset=lambda: state.update(y=0.0))
    traj = trajectories.sine(1.0, n_periods=2)
    res = simulate(plant, traj, feedback=pid)
    assert res.path == "step"
    assert res.y_true is None
    assert res.e_max_um < 4.0


def test_bad_inputs(stage, pid):
    traj = trajectories.sine(10.0, n_periods=2)
    with pytest.raises(ValueError, match="10000 Hz"):
        simulate(stage, trajectories.sine(10.0, fs_hz=10_000.0), feedback=pid)
    with pytest.raises(ValueError, match="feedforward has 3 samples"):
        simulate(stage, traj, np.ones(3))
    bad = traj.r / 10.0
    bad[5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        simulate(stage, traj, bad)
    with pytest.raises(ValueError, match="path"):
        simulate(stage, traj, path="fast")
    with pytest.raises(ValueError, match="compiled path"):
        simulate(FunctionPlant(lambda u: u, fs=20_000.0), traj, path="compiled")
    with pytest.raises(TypeError, match="open loop only"):
        simulate(OpenLoopPlant(lambda u, fs: u, fs=20_000.0), traj, feedback=pid)
    with pytest.raises(ValueError, match="window"):
        simulate(stage, traj, window="first")


def test_open_loop_plant_runs_feedforward_only():
    """A whole-run simulator tracks with feedforward alone; y[k] is the measurement at k."""
    plant = OpenLoopPlant(lambda u, fs: 10.0 * u, fs=20_000.0)
    traj = trajectories.sine(10.0, n_periods=2)
    res = simulate(plant, traj, traj.r / 10.0)
    np.testing.assert_allclose(res.y[1:], traj.r[:-1])
    assert res.y[0] == 0.0
    assert res.n_saturated == 0


def test_the_input_range_comes_from_the_plant(stage):
    """A plant's own u_range_v saturates the control; without one the paper's 0-10 V."""
    traj = trajectories.sine(10.0)

    class Gain:
        fs = 20_000.0
        u_range_v = (0.0, 5.0)

        def reset(self, seed=None):
            pass

        def step(self, u):
            return 10.0 * u

    res = simulate(Gain(), traj, feedforward=np.full(traj.n_samples, 8.0))
    assert np.max(res.u) == 5.0 and res.n_saturated == traj.n_samples
    plain = FunctionPlant(lambda u: 10.0 * u, fs=20_000.0)
    res = simulate(plain, traj, feedforward=np.full(traj.n_samples, 12.0))
    assert np.max(res.u) == 10.0
    res = simulate(plain, traj, feedforward=np.full(traj.n_samples, 12.0), u_limits_v=(0, 3))
    assert np.max(res.u) == 3.0
    # the built-in stage saturates at its own StageParams range: another one is an error
    with pytest.raises(ValueError, match="differs from the plant's own input range"):
        simulate(stage, traj, u_limits_v=(0.0, 5.0))
