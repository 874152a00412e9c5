import dataclasses
import json
import math
import pickle

import control
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rbf_cases import network_from

from piezo_opt.closed_loop import simulate
from piezo_opt.learning.curve import LearningCurve
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.harmonic_session import HarmonicRule
from piezo_opt.learning.ilc import identified_loop_models
from piezo_opt.learning.law import (
    STATUS_NONFINITE_INPUT,
    STATUS_NONFINITE_RESULT,
    STATUS_OK,
    feedforward_function,
    gradient_function,
    numpy_update,
    run_update_law,
    scaling_vector,
    update_law,
)
from piezo_opt.learning.law_evaluators import per_run_descent
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.sessions import _portable, run_sessions
from piezo_opt.learning.settings import LearnerSettings
from piezo_opt.models.memory import MemoryTail
from piezo_opt.plant.protocol import FunctionPlant
from piezo_opt.rbf.core import pack_theta, per_group, rbf_forward, unpack_theta
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.seeding import run_seed
from piezo_opt.signals import trajectories

J = 6
B_MIN, B_MAX = 0.05, 2.0


@pytest.fixture(scope="module")
def law():
    return update_law(J)


@pytest.fixture(scope="module")
def grad_fun():
    return gradient_function(J)


def _theta(seed=0, j=J):
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [rng.uniform(-1, 1, 4 * j), rng.uniform(0.4, 1.5, j), rng.uniform(-2, 2, j)]
    )


def _call(fun, theta, x, u, eta, lam):
    th, u_n, status = fun(theta, x, u, eta, lam)
    return np.array(th).ravel(), float(u_n), int(status)


# -- the law ---------------------------------------------------------------------------------
def test_ad_gradient_equals_finite_differences(grad_fun):
    theta = _theta(1)
    x = np.array([0.3, -0.2, 0.5, 0.1])
    u, lam = 2.5, np.array([0.01, 0.02, 0.03])
    _, g, _ = grad_fun(theta, x, u, lam)
    g = np.array(g).ravel()

    def loss(th):
        return float(grad_fun(th, x, u, lam)[0])

    h = 1e-6
    fd = np.array(
        [(loss(theta + h * e) - loss(theta - h * e)) / (2 * h) for e in np.eye(theta.size)]
    )
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
    # the hand-written gradient (eq. 10 with the factor h_j, eqs. 9, 11) agrees too
    th_np, _, _ = numpy_update(theta, x, u, np.ones(3), lam, n_hidden=J, width_bounds=(0, 1e9))
    np.testing.assert_allclose(theta - th_np, g, rtol=1e-12, atol=1e-14)


def test_step_is_descent_along_the_exact_gradient(law, grad_fun):
    theta = _theta(2)
    x = np.array([0.1, 0.4, -0.3, 0.2])
    u, eta, lam = 3.0, np.array([1e-3, 2e-3, 5e-3]), np.zeros(3)
    loss0, g, u_n0 = grad_fun(theta, x, u, lam)
    th, u_n, status = _call(law, theta, x, u, eta, lam)
    assert status == STATUS_OK
    # inside the width bounds the step is exactly θ − η ⊙ ∇E_l (descent, not eqs. 19–21's +)
    np.testing.assert_array_equal(th, theta - per_group(eta, J) * np.array(g).ravel())
    assert u_n == pytest.approx(min(max(float(u_n0), 0.0), 10.0), abs=1e-15)
    loss1 = float(grad_fun(th, x, u, lam)[0])
    assert loss1 < float(loss0)
    # with λ > 0 and no data error the step shrinks the parameters (regulariser descends)
    c, b, w = unpack_theta(theta, J)
    u_exact = float(rbf_forward(x[None, :], c, b, w)[0])
    th2, _, _ = _call(law, theta, x, u_exact, np.full(3, 0.1), np.full(3, 0.5))
    assert np.linalg.norm(th2) < np.linalg.norm(theta)


def test_widths_are_projected_and_output_saturated(law):
    theta = _theta(3)
    theta[4 * J : 5 * J] = [0.06, 1.99, 0.05, 2.0, 1.0, 0.5]
    x = np.zeros(4)
    th, _, status = _call(law, theta, x, 1e3, np.full(3, 10.0), np.zeros(3))
    assert status == STATUS_OK
    b = th[4 * J : 5 * J]
    assert np.all((b >= B_MIN) & (b <= B_MAX))
    assert np.any(b == B_MIN) or np.any(b == B_MAX)
    theta[5 * J :] = 100.0  # U_n far above 10 V
    assert _call(law, theta, x, 0.0, np.zeros(3), np.zeros(3))[1] == 10.0
    theta[5 * J :] = -100.0
    assert _call(law, theta, x, 0.0, np.zeros(3), np.zeros(3))[1] == 0.0


def test_numpy_reference_matches_the_casadi_law(law):
    rng = np.random.default_rng(4)
    theta = _theta(4)
    for _ in range(50):
        x = rng.uniform(-1, 1, 4)
        u = rng.uniform(0, 10)
        eta, lam = rng.uniform(0, 0.05, 3), rng.uniform(0, 0.01, 3)
        th_c, un_c, st_c = _call(law, theta, x, u, eta, lam)
        th_n, un_n, st_n = numpy_update(theta, x, u, eta, lam, n_hidden=J)
        np.testing.assert_allclose(th_c, th_n, rtol=1e-12, atol=1e-14)
        assert un_c == pytest.approx(un_n, rel=1e-12, abs=1e-14)
        assert st_c == st_n == STATUS_OK
        theta = th_c


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
any_finite = st.floats(allow_nan=False, allow_infinity=False)
vec = st.lists


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    c=vec(finite, min_size=4 * J, max_size=4 * J),
    b=vec(st.floats(-3.0, 5.0), min_size=J, max_size=J),
    w=vec(finite, min_size=J, max_size=J),
    x=vec(st.floats(-1e3, 1e3), min_size=4, max_size=4),
    u=finite,
    eta=vec(st.floats(0.0, 1e3), min_size=3, max_size=3),
    lam=vec(st.floats(0.0, 1e3), min_size=3, max_size=3),
)
def test_property_bounds_hold_for_finite_inputs(law, c, b, w, x, u, eta, lam):
    theta = np.array(c + b + w)
    th, u_n, status = _call(law, theta, x, u, eta, lam)
    assert 0.0 <= u_n <= 10.0
    if status == STATUS_OK:
        widths = th[4 * J : 5 * J]
        assert np.all((widths >= B_MIN) & (widths <= B_MAX))
        assert np.all(np.isfinite(th))
    else:  # only a non-finite step (overflow, b = 0) is refused; θ kept bit for bit
        assert status == STATUS_NONFINITE_RESULT
        assert th.tobytes() == theta.tobytes()


@settings(max_examples=100, deadline=None)
@given(
    theta=vec(any_finite, min_size=6 * J, max_size=6 * J),
    x=vec(any_finite, min_size=4, max_size=4),
    u=any_finite,
    eta=vec(st.floats(0.0, 1e300), min_size=3, max_size=3),
    lam=vec(st.floats(0.0, 1e300), min_size=3, max_size=3),
)
def test_property_any_finite_input_is_safe(law, theta, x, u, eta, lam):
    """Extreme but finite values: either a projected, finite step or θ unchanged."""
    theta = np.array(theta)
    th, u_n, status = _call(law, theta, x, u, eta, lam)
    assert 0.0 <= u_n <= 10.0
    assert status in (STATUS_OK, STATUS_NONFINITE_RESULT)
    if status == STATUS_OK:
        assert np.all(np.isfinite(th))
        assert np.all((th[4 * J : 5 * J] >= B_MIN) & (th[4 * J : 5 * J] <= B_MAX))
    else:
        assert th.tobytes() == theta.tobytes()


@settings(max_examples=150, deadline=None)
@given(
    where=st.integers(0, 6 * J + 4 + 1 + 3 + 3 - 1),
    bad=st.sampled_from([math.nan, math.inf, -math.inf]),
    seed=st.integers(0, 2**16),
    signed_zeros=st.booleans(),
)
def test_property_nonfinite_input_leaves_theta_bit_for_bit(law, where, bad, seed, signed_zeros):
    rng = np.random.default_rng(seed)
    theta = _theta(seed)
    if signed_zeros:
        theta[rng.integers(0, 6 * J, 5)] = -0.0
    flat = np.concatenate([theta, rng.uniform(-1, 1, 4), [5.0], [0.01] * 3, [0.001] * 3])
    flat[where] = bad
    th_in, x, u = flat[: 6 * J], flat[6 * J : 6 * J + 4], flat[6 * J + 4]
    eta, lam = flat[6 * J + 5 : 6 * J + 8], flat[6 * J + 8 :]
    th, u_n, status = _call(law, th_in, x, u, eta, lam)
    assert th.tobytes() == th_in.tobytes()  # NaN payloads and −0.0 included
    expected = STATUS_NONFINITE_RESULT if where < 6 * J else STATUS_NONFINITE_INPUT
    assert status == expected
    assert 0.0 <= u_n <= 10.0
    ref = numpy_update(th_in, x, u, eta, lam, n_hidden=J)
    assert ref[2] == expected and ref[0].tobytes() == th_in.tobytes()


def test_per_run_law_sums_eqs_16_to_18(grad_fun):
    rng = np.random.default_rng(5)
    n = 40
    theta = _theta(5)
    x = rng.uniform(-1, 1, (n, 4))
    u = rng.uniform(0, 8, n)
    eta, lam = np.array([1e-3, 1e-3, 1e-2]), np.array([0.1, 0.2, 0.3])
    fun = run_update_law(J, n)
    th, u_n, status = fun(theta, x.T, u[None, :], eta, lam)
    g_sum = sum(np.array(grad_fun(theta, x[k], u[k], np.zeros(3))[1]).ravel() for k in range(n))
    expected = theta - per_group(eta, J) * (g_sum + per_group(lam, J) * theta)
    expected[4 * J : 5 * J] = np.clip(expected[4 * J : 5 * J], B_MIN, B_MAX)
    np.testing.assert_allclose(np.array(th).ravel(), expected, rtol=1e-12, atol=1e-14)
    c, b, w = unpack_theta(theta, J)
    np.testing.assert_allclose(
        np.array(u_n).ravel(), np.clip(rbf_forward(x, c, b, w), 0, 10), rtol=1e-12
    )
    assert int(status) == STATUS_OK
    x[7, 2] = math.nan
    th_bad, _, status_bad = fun(theta, x.T, u[None, :], eta, lam)
    assert int(status_bad) == STATUS_NONFINITE_INPUT
    assert np.array(th_bad).ravel().tobytes() == theta.tobytes()


@pytest.mark.parametrize("case", ["ok", "nan-sample", "step-overflows"])
def test_learner_descent_is_the_per_run_law_bit_for_bit(case):
    # the learner's compiled loop (sums formed as the samples stream by) against the
    # per-run law as one CasADi function, epoch after epoch
    rng = np.random.default_rng(11)
    n, epochs = 37, 25
    theta = _theta(8)
    x = rng.uniform(-1, 1, (n, 4))
    u = rng.uniform(0, 8, n)
    eta, lam = np.array([0.3, 0.1, 0.05]) / n, np.array([1e-3, 2e-3, 3e-3])
    if case == "nan-sample":
        x[5, 1] = math.nan
    if case == "step-overflows":
        eta = eta * 1e305
    fun = run_update_law(J, n)
    expected, status = theta.copy(), STATUS_OK
    for _ in range(epochs):
        th, _, st = fun(expected, x.T, u[None, :], eta, lam)
        status = int(st)
        if status != STATUS_OK:
            break
        expected = np.array(th).ravel()
    got, got_status = per_run_descent(J, (B_MIN, B_MAX))(
        theta, x, u, np.concatenate([eta, lam]), epochs
    )
    assert got_status == status
    assert got.tobytes() == expected.tobytes()
    assert (status == STATUS_OK) == (case == "ok")


def test_feedforward_function_matches_the_network():
    traj = trajectories.sine(50.0, n_periods=1)
    X = traj.features()
    scaler = FeatureScaler.from_data(X)
    theta = _theta(6)
    theta[5 * J :] = np.abs(theta[5 * J :]) * 3
    net = network_from(theta, scaler, J)
    ff = feedforward_function(J)
    u_ff, x = ff.map(X.shape[0])(X.T, scaling_vector(scaler), theta)
    np.testing.assert_allclose(np.array(u_ff).ravel(), net.feedforward(traj), rtol=1e-12)
    np.testing.assert_allclose(np.array(x).T, scaler.transform(X), rtol=1e-12, atol=1e-15)
    # and the scaled features feed the update law: its U_n is the same feedforward
    law = update_law(J)
    k = 17
    assert float(law(theta, x[:, k], 0.0, np.zeros(3), np.zeros(3))[1]) == pytest.approx(
        float(u_ff[k]), rel=1e-14
    )


def test_law_is_a_named_expanded_sx_function(law):
    assert law.name() == "rbf_update"
    assert law.name_in() == ["theta", "x", "u", "eta", "lam"]
    assert law.name_out() == ["theta_next", "u_n", "status"]
    assert law.is_a("SXFunction")
    with pytest.raises(ValueError, match="b_min"):
        update_law(J, width_bounds=(0.0, 2.0))


# -- the run-to-run learner -----------------------------------------------------------------
@pytest.fixture(scope="module")
def stage_loop(stage_loop):
    """The built-in stage (seed 0) and its default loop (PI + notch + low-pass over the unit
    variation), as a controller: the loop every study runs, which the curves below were
    measured on."""
    stage, design = stage_loop
    return stage, design.controller()


def test_learner_lowers_the_100hz_error(stage_loop):
    stage, pid = stage_loop
    traj = trajectories.sine(100.0, n_periods=3, fs_hz=stage.fs)
    learner = RunToRunLearner(target="paper", seed=0)
    curve = learner.run(stage, traj, pid, seed=0)
    e = curve.e_rms_um
    print("\n" + curve.summary())
    assert len(curve.runs) == 10
    assert not curve.runs[0].learned or curve.runs[0].loss_after_v2 is not None
    # measured (the same under OPENBLAS_CORETYPE = default / Sandybridge): 17.20 µm PID
    # only, 10.20 run 2, 6.19 run 3, 4.04, best 3.60 at run 5 (0.209 of run 1); run 6 rises
    # (the ILC-like iteration amplifies where |S| > 1) and the guard restores run 5's network.
    # The paper's target does not reach the filtered target's 0.29 µm (test_ilc): a bound at
    # 2× its own measured ratio is what a regression of this learner would cross.
    assert e[-1] < 0.42 * e[0]
    assert e[3] < e[2] < e[1] < 0.8 * e[0]
    assert curve.stop_reason in ("diverging", "converged")
    if curve.stop_reason == "diverging":  # measured: stops after run 6, best run 5
        assert e[-1] == e.min() == e[curve.best_run - 1]
    assert curve.triggered_at_run == 1
    assert all(r.status in (None, STATUS_OK) for r in curve.runs)
    # the feedforward of the learned network alone reproduces the best run
    res = learner.last_result_
    assert res.u_ff.max() > 1.0
    # JSON-ready, and the same seed gives the same curve
    text = json.dumps(curve.to_dict(), allow_nan=False)
    assert json.loads(text)["e_rms_um"] == pytest.approx(e.tolist())
    # (bit for bit: the same process, the same inputs, single-threaded BLAS in the learner)
    again = RunToRunLearner(target="paper", seed=0).run(stage, traj, pid, seed=0)
    np.testing.assert_array_equal(again.e_rms_um, e)
    # an offline network as start: run 1 is already at the learned level (the best run's
    # network played once more with the noise of that run: the same error to the bit)
    warm = RunToRunLearner(target="paper", network=learner.network_, n_runs=2).run(
        stage, traj, pid, seed=run_seed(0, curve.best_run)
    )
    assert warm.e_rms_um[0] == pytest.approx(e.min(), rel=0.02)


def test_trigger_starts_learning_only_above_the_threshold(stage_loop):
    stage, pid = stage_loop
    traj = trajectories.sine(100.0, n_periods=2, fs_hz=stage.fs)
    idle = RunToRunLearner(target="paper", trigger_um=100.0, n_runs=3)
    quiet = idle.run(stage, traj, pid, seed=0)
    assert idle.network_ is None
    assert quiet.stop_reason == "not_triggered"
    assert quiet.triggered_at_run is None
    assert not any(r.learned for r in quiet.runs)
    # no learning: the runs differ by their own sensor noise only (fresh noise every run)
    assert np.ptp(quiet.e_rms_um) < 1e-3
    loud = RunToRunLearner(target="paper", trigger_um=1.0, n_runs=3, epochs=100).run(
        stage, traj, pid, seed=0
    )
    assert loud.triggered_at_run == 1 and loud.runs[0].learned
    assert loud.e_rms_um[1] < loud.e_rms_um[0]


def _toy_plant():
    """A first-order lag with a cubic static map: y⁺ = 0.6 y + 0.4 (8 u + 0.2 u³) (µm)."""
    state = {"y": 0.0}

    def step(u):
        state["y"] = 0.6 * state["y"] + 0.4 * (8.0 * u + 0.2 * u**3)
        return state["y"]

    def reset(seed=None):
        state["y"] = 0.0

    return FunctionPlant(step, fs=2000.0, reset=reset)


class _PI:
    def __init__(self):
        self.i = 0.0

    def reset(self):
        self.i = 0.0

    def step(self, e_um, u_ff_v=0.0):
        self.i += 0.002 * e_um
        return 0.02 * e_um + self.i


@pytest.mark.parametrize("mode", ["per-run", "per-sample"])
def test_learner_works_on_any_plant(mode):
    plant = _toy_plant()
    traj = trajectories.sine(20.0, n_periods=3, fs_hz=plant.fs, offset_um=40.0, amplitude_um=20.0)
    epochs = 200 if mode == "per-run" else 20
    learner = RunToRunLearner(
        target="paper", n_hidden=8, mode=mode, epochs=epochs, n_runs=6, rtol=0.0
    )
    curve = learner.run(plant, traj, _PI())
    assert learner.last_result_.path == "step"
    assert curve.mode == mode
    e = curve.e_rms_um
    # measured: 10.3 → 2.21 µm (per-run) in 6 runs, the same on every OpenBLAS kernel tried;
    # the error shrinks by the loop's sensitivity |S| ≈ 0.7 per run, as in an ILC
    if mode == "per-run":
        assert np.all(np.diff(e) < 0)
        assert e[-1] < 0.45 * e[0]
    else:
        # per-sample: 10.3, 7.60, 5.04, 4.17, then 2.92–3.44 and 2.27–2.50 µm at runs 5 and 6
        # under OPENBLAS_CORETYPE = default / Haswell / Sandybridge / Prescott (thousands of
        # sequential updates amplify the last bits), so not every run need fall: each stays
        # below run 1 and the last ends at ~¼ of it
        assert np.all(e[1:] < 0.8 * e[0]) and np.all(np.diff(e[:4]) < 0)
        assert e[-1] < 0.5 * e[0]
    assert isinstance(curve, LearningCurve)


def test_learner_with_output_features_and_the_divergence_guard():
    plant = _toy_plant()
    traj = trajectories.sine(20.0, n_periods=3, fs_hz=plant.fs, offset_um=40.0, amplitude_um=20.0)
    learner = RunToRunLearner(
        target="paper", n_hidden=8, epochs=200, n_runs=6, features="output", filter_hz=200.0
    )
    curve = learner.run(plant, traj, _PI())
    e = curve.e_rms_um
    # measured: 10.3, 7.8, 6.1, 8.6 µm: the rise stops learning and restores run 3's network
    assert curve.features == "output"
    assert e.min() < 0.7 * e[0]
    assert curve.stop_reason == "diverging"
    assert e[-1] == e.min()
    assert not any(r.learned for r in curve.runs[curve.stopped_at_run - 1 :])


def test_learner_checks_its_settings():
    plant = _toy_plant()
    traj = trajectories.sine(20.0, n_periods=2, fs_hz=plant.fs)
    for kwargs, match in (
        ({"mode": "batch"}, "mode"),
        ({"eta": (1.0, -1.0, 0.0)}, "eta"),
        ({"init": "random"}, "init"),
        ({"epochs": 0}, "epochs"),
        ({"width_bounds": (0.0, 2.0)}, "b_min"),
        ({"features": "measured"}, "features"),
    ):
        with pytest.raises(ValueError, match=match):
            RunToRunLearner(**kwargs).run(plant, traj, _PI())


# -- merged helpers against the formulas they replace ---------------------------------------
def _old_numpy_update(theta, x, u, eta, lam, j, width_bounds, output_bounds):
    """numpy_update as it was written before it used rbf_jacobian (finite inputs)."""
    c, b, w = unpack_theta(theta, j)
    d = x[None, :] - c
    d2 = np.sum(d * d, axis=1)
    h = np.exp(-d2 / (2.0 * b * b))
    u_n = float(h @ w)
    e = u - u_n
    wh = w * h
    g_c = (-e * (wh / (b * b)))[:, None] * d
    g_b = -e * wh * d2 / (b * b * b)
    g_w = -e * h
    grad = np.concatenate([g_c.ravel(), g_b, g_w]) + per_group(lam, j) * theta
    cand = theta - per_group(eta, j) * grad
    cand[4 * j : 5 * j] = np.clip(cand[4 * j : 5 * j], *width_bounds)
    return cand, min(max(u_n, output_bounds[0]), output_bounds[1])


def test_numpy_update_matches_the_old_hand_written_gradient():
    j = 6
    rng = np.random.default_rng(12)
    for _ in range(5):
        theta = pack_theta(
            rng.uniform(-1, 1, (j, 4)), rng.uniform(0.2, 1.5, j), rng.uniform(-2, 6, j)
        )
        x, u = rng.uniform(-1, 1, 4), float(rng.uniform(0, 10))
        eta, lam = (0.1, 0.05, 0.3), (1e-3, 1e-4, 1e-2)
        got, u_sat, status = numpy_update(theta, x, u, eta, lam, n_hidden=j)
        want, u_old = _old_numpy_update(
            theta, x, u, np.asarray(eta), np.asarray(lam), j, (0.05, 2.0), (0.0, 10.0)
        )
        assert status == 0 and u_sat == u_old
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_auto_rates_match_the_old_per_group_loop():
    from piezo_opt.learning.law import auto_rates

    j = 5
    jac = np.random.default_rng(3).normal(size=(200, 6 * j))
    jac[:, 4 * j : 5 * j] = 0.0  # a group with L_g = 0 gets rate 0
    old = []
    for sl in (slice(0, 4 * j), slice(4 * j, 5 * j), slice(5 * j, 6 * j)):
        block = jac[:, sl]
        lip = float(np.linalg.eigvalsh(block.T @ block / jac.shape[0])[-1])
        old.append(0.5 / lip if lip > 0 else 0.0)
    np.testing.assert_allclose(auto_rates(jac, j, 0.5), old, rtol=1e-12, atol=0)
    assert auto_rates(jac, j, 0.5)[1] == 0.0


def test_sessions_in_two_processes_give_the_same_bits(stage_loop):
    stage, pid = stage_loop
    simulate(stage, trajectories.sine(50.0, n_periods=2, fs_hz=stage.fs), None, pid, seed=0)
    models = identified_loop_models(stage, seed=0)  # state-space models (they do not pickle)

    def sessions():
        sines = [trajectories.sine(f, n_periods=3, fs_hz=stage.fs) for f in (100.0, 200.0)]
        return [
            (RunToRunLearner(n_hidden, loop_models=models, n_runs=3, epochs=30), stage, s, pid, 0)
            for n_hidden, s in zip(((6, 12), 6), sines, strict=True)
        ]

    here = run_sessions(sessions(), workers=1)
    jobs = sessions()
    # bit for bit by construction: the same machine and inputs, every session under
    # single-threaded BLAS (blas.single_threaded_blas) in this process or a worker
    there = run_sessions(jobs, workers=2)
    assert [lrn for lrn, *_ in jobs] == there  # the given learners, fitted
    for a, b in zip(here, there, strict=True):
        assert a.curve_.e_rms_um.tobytes() == b.curve_.e_rms_um.tobytes()
        assert a.network_.theta_.tobytes() == b.network_.theta_.tobytes()
        assert a.last_result_.y.tobytes() == b.last_result_.y.tobytes()
        assert a.loop_models is models and b.loop_models is models
    assert here[0].curve_.settings["hidden_choice"] == there[0].curve_.settings["hidden_choice"]
    # a plant a spawned process cannot receive (closures do not pickle) runs here instead
    toy = trajectories.sine(20.0, n_periods=3, fs_hz=2000.0, offset_um=40.0, amplitude_um=20.0)

    def toy_session():
        learner = RunToRunLearner(8, target="paper", n_runs=3, epochs=30)
        return (learner, _toy_plant(), toy, _PI(), 0)

    alone = run_sessions([toy_session()], workers=1)[0]
    mixed = run_sessions([toy_session(), sessions()[1]], workers=2)[0]
    assert alone.curve_.e_rms_um.tobytes() == mixed.curve_.e_rms_um.tobytes()
    with pytest.raises(ValueError, match="workers"):
        run_sessions(sessions(), workers=0)
    with pytest.raises(ValueError, match="sessions"):
        run_sessions([(stage, pid)])


# -- hyper-parameters ----------------------------------------------------------------------------
def _non_default_params():
    """A value other than the default for every hyper-parameter of RunToRunLearner."""
    traj = trajectories.sine(100.0, n_periods=1, fs_hz=20_000.0)
    scaler = FeatureScaler.from_data(traj.features())
    tail = MemoryTail((1.0, 2.0), 50.0, 40.0, 1e4, (0.0, 0.1) + (0.0,) * 11)
    return {
        "n_hidden": (6, 12),
        "target": "paper",
        "loop_models": [control.ss([[0.5]], [[1.0]], [[2.0]], [[0.0]], 5e-5)],
        "learning_filter": LearningFilter(
            0.5, 1000.0, 20_000.0, 200, np.arange(101) * 100.0, np.ones(101), np.ones(101)
        ),
        "mode": "per-sample",
        "epochs": 7,
        "eta": (0.1, 0.01, 0.5),
        "step_fraction": 0.25,
        "lam": (1e-5, 0.0, 1e-4),
        "features": "output",
        "trigger_um": 0.5,
        "rtol": 0.02,
        "rise_tol": 0.3,
        "n_runs": 4,
        "samples_per_run": 500,
        "skip_periods": 0,
        "init": "zero",
        "network": network_from(_theta(2), scaler, J),
        "width_bounds": (0.1, 1.5),
        "output_bounds": (-1.0, 9.0),
        "compress": "cbrt",
        "filter_hz": 500.0,
        "base": tail,
        "rule": HarmonicRule(noise_um=0.003),
        "fresh_noise": False,
        "seed": 3,
    }


def test_every_hyper_parameter_round_trips_through_get_params_and_set_params():
    defaults = RunToRunLearner().get_params()
    values = _non_default_params()
    assert list(defaults) == list(values) == list(LearnerSettings.names())  # all 26, in order
    for name, value in values.items():
        assert defaults[name] is not value, name
        learner = RunToRunLearner(**{name: value})
        params = learner.get_params()
        assert params[name] is value, name  # the value given, not a summary of it
        assert RunToRunLearner(**params).get_params() == params, name
        other = RunToRunLearner().set_params(**params)
        assert other.get_params() == params, name
        assert RunToRunLearner().set_params(**{name: value}).get_params() == params, name
    learner = RunToRunLearner(**values)
    assert RunToRunLearner(**learner.get_params()).get_params() == learner.get_params()
    assert RunToRunLearner().set_params(**values).get_params() == values
    with pytest.raises(ValueError, match="unknown RunToRunLearner hyper-parameter"):
        RunToRunLearner().set_params(n_nodes=3)


def test_settings_are_frozen_validated_and_rebuild_the_learner():
    learner = RunToRunLearner((6, 12), lam=[1e-5, 0.0, 1e-4], width_bounds=[0.1, 1.5], seed=2)
    s = learner.settings
    assert s.n_hidden == (6, 12) and s.lam == (1e-5, 0.0, 1e-4) and s.width_bounds == (0.1, 1.5)
    assert s.candidates == (6, 12) and s.effective_output_bounds == (0.0, 10.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.epochs = 3
    again = RunToRunLearner.from_settings(s)
    assert again.settings == s and isinstance(again, RunToRunLearner)
    for bad, match in [
        ({"init": "network"}, "init"),
        ({"mode": "batch"}, "mode"),
        ({"n_hidden": 0}, "n_hidden"),
        ({"epochs": 0}, "epochs"),
        ({"eta": (1.0, -1.0, 1.0)}, "eta"),
        ({"skip_periods": -1}, "skip_periods"),
        ({"rtol": math.nan}, "rtol"),
        ({"filter_hz": 0.0}, "filter_hz"),
        ({"compress": "log"}, "compress"),
        ({"seed": None}, "seed"),
    ]:
        with pytest.raises(ValueError, match=match):
            LearnerSettings(**bad)
        with pytest.raises(ValueError, match=match):
            RunToRunLearner(**bad).settings  # noqa: B018 - the property validates
    with pytest.raises(TypeError, match="LearnerSettings"):
        RunToRunLearner.from_settings({"n_hidden": 6})


def test_the_curve_records_the_settings_summary():
    # the curve's plain-data record: a start network as its node count and init 'network'
    traj = trajectories.sine(100.0, n_periods=1, fs_hz=20_000.0)
    net = network_from(_theta(2), FeatureScaler.from_data(traj.features()), J)
    summary = RunToRunLearner(30, network=net, lam=1e-5).settings.summary()
    assert summary["init"] == "network" and summary["n_hidden"] == J
    assert summary["width_bounds"] == list(net.width_bounds)
    assert summary["output_bounds"] == list(net.output_bounds)
    assert summary["lam"] == [1e-5] * 3
    assert RunToRunLearner(30, network=net, init="refit").settings.summary()["n_hidden"] == 30
    assert json.loads(json.dumps(summary)) == summary
    # the loop models, a given filter, the start network and the noise-aware rule are objects
    # (the curve records the rule's report, and fresh_noise when set, beside the summary)
    assert set(summary) == set(LearnerSettings.names()) - {
        "loop_models",
        "learning_filter",
        "network",
        "rule",
        "fresh_noise",
    }


def test_state_space_models_cross_to_a_worker_as_arrays():
    model = control.ss([[0.5, 0.1], [0.0, 0.2]], [[1.0], [0.0]], [[2.0, 1.0]], [[0.0]], 5e-5)
    (portable,) = _portable([model])
    assert portable.model() is model  # here: the learner's own model
    there = pickle.loads(pickle.dumps(portable))
    assert there.original is None
    rebuilt = there.model()
    assert rebuilt is not model and rebuilt.dt == model.dt
    for a, b in ((rebuilt.A, model.A), (rebuilt.B, model.B), (rebuilt.C, model.C)):
        np.testing.assert_array_equal(a, b)
