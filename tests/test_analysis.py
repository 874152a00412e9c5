import json
import math
from dataclasses import replace

import control
import numpy as np
import pytest

from piezo_opt.control.design import design_for_stage
from piezo_opt.learning.convergence import ConvergenceCheck, convergence_check, harmonic_freqs
from piezo_opt.learning.gains import (
    MAX_HALVINGS,
    effective_learning_gain,
    learning_gains,
    learning_samples,
)
from piezo_opt.learning.law import run_update_law
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.measured import (
    compare_contraction,
    error_harmonics,
    measured_contraction,
    measured_verdict,
    predict_and_measure,
    predicted_error_ratio,
    warm_start,
)
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.learning import plot_convergence
from piezo_opt.rbf.core import network_jacobian, rbf_forward, unpack_theta
from piezo_opt.signals import trajectories
from piezo_opt.training.dataset import Dataset

FS = 1000.0
TS = 1.0 / FS


# -- (a) a hand-built discrete loop ----------------------------------------------------------
def _hand_loop(k=2.0, kp=0.05, ki=20.0):
    """P = k z⁻¹ (µm/V), C = kp + ki Ts z/(z − 1) (V/µm) and T by hand at f (Hz)."""
    P = control.tf([k], [1.0, 0.0], TS)
    C = control.tf([kp + ki * TS, -kp], [1.0, -1.0], TS)

    def t_of(f):
        z = np.exp(2j * np.pi * np.asarray(f, dtype=float) * TS)
        pc = (k / z) * (kp + ki * TS * z / (z - 1.0))
        return pc / (1.0 + pc)

    return P, C, t_of


def test_rho_equals_the_closed_form_on_a_hand_built_loop():
    P, C, t_of = _hand_loop()
    f = np.array([1.0, 7.5, 40.0, 120.0, 333.0])
    for gain in (1.0, 0.6, 1.7):
        check = convergence_check(P, C, learning_gain=gain, trajectory_freqs_hz=f)
        expected = np.abs(1.0 - gain * t_of(f))
        np.testing.assert_allclose(check.T_trajectory, t_of(f), rtol=1e-9)
        np.testing.assert_allclose(check.rho_trajectory, expected, rtol=1e-9)
        assert check.contraction == pytest.approx(expected.max(), rel=1e-9)
        # and on the grid
        np.testing.assert_allclose(check.rho, np.abs(1.0 - gain * t_of(check.freqs_hz)), rtol=1e-8)
    # L = 1 is |S|; the order of the requested frequencies is kept
    check = convergence_check(P, C, trajectory_freqs_hz=f[::-1])
    np.testing.assert_allclose(check.rho_trajectory, np.abs(1.0 - t_of(f[::-1])), rtol=1e-9)
    assert check.gain_source == "fit to convergence (L = 1)"
    # at DC the integrator makes T = 1: ρ = |1 − L|
    dc = convergence_check(P, C, learning_gain=0.25, trajectory_freqs_hz=[0.0])
    assert dc.rho_trajectory[0] == pytest.approx(0.75, abs=1e-9)
    assert dc.verdict == "contracts"


def test_verdict_bands_and_gain_forms_on_the_hand_loop():
    P, C, t_of = _hand_loop()
    f = np.array([2.0, 300.0])
    # |S| exceeds 1 at high frequency (the loop's phase lag): learning the total control
    # with L = 1 diverges there, the band of contraction ends below it
    s_mag = np.abs(1.0 - t_of(f))
    assert s_mag[0] < 1 < s_mag[1]
    check = convergence_check(P, C, trajectory_freqs_hz=f)
    assert check.verdict == "diverges"
    lo, hi = check.band_hz
    assert lo == check.freqs_hz[0]
    assert np.all(np.abs(1.0 - t_of(check.freqs_hz[check.freqs_hz <= hi])) < 1)
    assert abs(1.0 - t_of(check.freqs_hz[check.freqs_hz > hi][0])) >= 1
    # per-frequency values and a function of f give the same
    per_freq = convergence_check(P, C, learning_gain=[1.0, 0.0], trajectory_freqs_hz=f)
    func = convergence_check(
        P, C, learning_gain=lambda fr: np.where(fr < 100.0, 1.0, 0.0), trajectory_freqs_hz=f
    )
    np.testing.assert_allclose(per_freq.rho_trajectory, func.rho_trajectory)
    assert per_freq.verdict == "contracts"  # the high frequency is not learned: ρ = 1
    stall = convergence_check(P, C, learning_gain=0.0, trajectory_freqs_hz=f)
    assert stall.verdict == "stalls"
    text = json.dumps(check.to_dict(), allow_nan=False)
    assert json.loads(text)["verdict"] == "diverges"
    assert "contraction" in check.summary()


# -- the learning gain against the code's update law -----------------------------------------
def _toy_network(j=5, n=240, seed=3):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (n, 4))
    theta = np.concatenate(
        [rng.uniform(-0.8, 0.8, 4 * j), rng.uniform(0.6, 1.2, j), rng.uniform(-2.0, 2.0, j)]
    )
    return theta, x, j


def test_jacobian_matches_finite_differences():
    theta, x, j = _toy_network()
    jac = network_jacobian(theta, x)
    h = 1e-6
    for i in (0, 7, 4 * j + 2, 5 * j + 4):
        step = np.zeros_like(theta)
        step[i] = h
        fd = (
            rbf_forward(x, *unpack_theta(theta + step, j))
            - rbf_forward(x, *unpack_theta(theta - step, j))
        ) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-5, atol=1e-8)


def test_effective_gain_equals_the_update_laws_fitted_fraction():
    """L predicted from the linearisation = what the compiled per-run law really moves."""
    theta, x, j = _toy_network()
    n = x.shape[0]
    rng = np.random.default_rng(0)
    u_n = rbf_forward(x, *unpack_theta(theta, j))
    residual = 1e-4 * np.sin(3.0 * x[:, 0]) + 1e-4 * rng.standard_normal(n)  # linear regime
    law = run_update_law(j, n)
    eta = np.array([0.05, 0.02, 0.4])
    for epochs in (1, 7, 40):
        th = theta.copy()
        for _ in range(epochs):  # RunToRunLearner._learn passes η / N for the summed law
            th = np.array(law(th, x.T, (u_n + residual)[None, :], eta / n, np.zeros(3))[0]).ravel()
        moved = rbf_forward(x, *unpack_theta(th, j)) - u_n
        measured = float(moved @ residual / (residual @ residual))
        predicted = effective_learning_gain(theta, x, residual, eta, epochs, safeguard=False)
        assert predicted == pytest.approx(measured, rel=2e-3)
    # on an eigenvector of M = J H Jᵀ/N the gain is 1 − (1 − μ)^n exactly
    jac = network_jacobian(theta, x)
    h = np.concatenate([np.full(4 * j, eta[0]), np.full(j, eta[1]), np.full(j, eta[2])])
    mu, vec = np.linalg.eigh((jac * h) @ jac.T / n)
    d, m = vec[:, -2], mu[-2]
    for epochs in (1, 5, 300):
        g = effective_learning_gain(theta, x, d, eta, epochs, safeguard=False)
        assert g == pytest.approx(1.0 - (1.0 - m) ** epochs, rel=1e-8, abs=1e-10)
    # rates making the inner iteration overshoot: L > 2 without the loss check; with it η is
    # halved until the linearised loss falls
    big = 2.5 / m * eta
    assert effective_learning_gain(theta, x, d, big, 1, safeguard=False) > 2.0
    assert 0.0 < effective_learning_gain(theta, x, d, big, 1) < 2.0


# -- (b) the check against the real learner on the built-in stage ----------------------------
@pytest.fixture(scope="module")
def stage_loop():
    """The stage with the near-inversion PI + notch (``robust=False``), whose |T| keeps its
    phase within ±90° up to ≈ 500 Hz: the loop the measured curves below were taken on. With
    the default PI + notch + low-pass the check predicts divergence at the default η (ρ ≈ 1.1
    at 300–400 Hz, where ∠T passes −90°) although the measured four-run curve contracts
    (e_rms 4.29, 1.67, 0.75, 0.49 µm): the check is a sufficient condition."""
    stage = PiezoStage(seed=0)
    return stage, design_for_stage(stage, robust=False)


@pytest.fixture(scope="module")
def start_50hz(stage_loop):
    stage, design = stage_loop
    traj = trajectories.sine(50.0, n_periods=3, fs_hz=stage.fs)
    network, first = warm_start(stage, traj, design.controller(), seed=0)
    return traj, network, first


def _learner(network, **kwargs):
    # the divergence guard and the convergence stop off: the iteration as it is; one noise
    # realisation for every run (fresh_noise=False), on purpose: the check predicts the
    # deterministic iteration, and a stalled learner must measure ratios of exactly 1
    return RunToRunLearner(
        target="paper",
        network=network,
        n_runs=4,
        rise_tol=1e9,
        rtol=0.0,
        seed=0,
        fresh_noise=False,
        **kwargs,
    )


def test_check_predicts_contraction_and_divergence_of_the_real_learner(stage_loop, start_50hz):
    """The check predicts contraction where the measured curve contracts, and divergence for
    a deliberately too-large η (50 Hz sine, 3 periods, seed 0, started from the network of
    the first run so that every run is a gradient-step session)."""
    stage, design = stage_loop
    traj, network, _ = start_50hz
    pid = design.controller()

    # default η ('auto', step fraction 0.5) and 300 epochs. Measured: e_rms 0.1921, 0.0945,
    # 0.0830, 0.0794 µm (ratios 0.492, 0.878, 0.956); predicted: first ratio 0.474,
    # ρ ≤ 0.999 at DC … 500 Hz, coupled radius 0.999 -> contracts
    check, curve, cmp = predict_and_measure(stage, pid, traj, _learner(network), seed=0)
    e = curve.e_rms_um
    print("\ndefault:", check.summary(), np.round(e, 4), cmp.predicted_first_ratio, sep="\n")
    assert check.verdict == "contracts"
    assert np.all(np.diff(e) < 0)  # e_rms falls in every run
    assert cmp.measured_verdict == "contracts" and cmp.agree
    assert cmp.ratios_at_predicted_rates == 3
    assert cmp.predicted_first_ratio == pytest.approx(e[1] / e[0], abs=0.05)
    assert check.coupled_contraction < 1.0

    # 2.5× the default rates (step fraction 1.25), one epoch per run: the step overshoots
    # (L = 2.2 at DC, 1.8 at 50 Hz, μ_max 2.7) but lowers each run's loss, so the learner's
    # loss check accepts it; with the loop's phase the harmonic-coupled map has radius 1.71.
    # Measured: e_rms 0.1921, 0.1940, 0.1987, 0.2167 µm (ratios 1.010, 1.024, 1.090; the
    # loss check halves η only at run 5); predicted first ratio 1.005 -> diverges
    big = _learner(network, epochs=1, step_fraction=1.25)
    check, curve, cmp = predict_and_measure(stage, pid, traj, big, seed=0)
    e = curve.e_rms_um
    print("too large:", check.summary(), np.round(e, 4), cmp.predicted_first_ratio, sep="\n")
    assert check.verdict == "diverges"
    assert check.coupled_contraction > 1.3
    assert check.details["learning_gains"]["halvings"] == 0
    assert check.details["learning_gains"]["mu_max"] > 2.0
    assert np.all(np.diff(e) > 0)  # e_rms grows in every run
    assert cmp.measured_verdict == "diverges" and cmp.agree
    assert cmp.ratios_at_predicted_rates == 3
    assert cmp.predicted_first_ratio == pytest.approx(e[1] / e[0], abs=0.05)

    # η = 1000 with 300 epochs: the inner iteration blows up, the loss check halves η six
    # times and keeps θ (η 15.6 recorded); predicted L = 0 -> stalls; measured ratios 1.0
    huge = _learner(network, eta=(1e3, 1e3, 1e3))
    check, curve, cmp = predict_and_measure(stage, pid, traj, huge, seed=0)
    assert check.verdict == "stalls"
    assert check.details["learning_gains"]["halvings"] == MAX_HALVINGS
    assert curve.runs[0].eta == pytest.approx((1e3 / 2**MAX_HALVINGS,) * 3)
    np.testing.assert_array_equal(measured_contraction(curve), 1.0)
    assert cmp.measured_verdict == "stalls" and cmp.agree


def test_learning_gains_on_the_stage_network(stage_loop, start_50hz):
    stage, design = stage_loop
    traj, network, first = start_50hz
    # the learner's data set: the same samples
    idx = learning_samples(traj)
    data = Dataset.from_result(first, skip_periods=1, max_samples=2000)
    np.testing.assert_array_equal(traj.features()[idx], data.X)
    f = harmonic_freqs(50.0, 10, fs_hz=stage.fs)
    gains = learning_gains(network, traj, f, result=first)
    # 300 epochs at the auto rates fit the low harmonics completely, not the high ones
    assert gains.residual_source == "result" and gains.halvings == 0
    np.testing.assert_allclose(gains.L[:5], 1.0, atol=1e-3)
    assert gains.L[-1] < 0.05
    np.testing.assert_allclose(
        np.diag(gains.coupling).real[gains.basis_hz >= 0], gains.L, atol=1e-6
    )
    check = convergence_check(
        stage, design.controller(), network=network, trajectory=traj, result=first
    )
    assert isinstance(check, ConvergenceCheck) and check.gain_source == "network"
    np.testing.assert_allclose(check.L_trajectory, gains.L)
    json.dumps(check.to_dict(), allow_nan=False)
    ratio = predicted_error_ratio(check, first)
    assert 0.3 < ratio < 0.7
    phasors, rest = error_harmonics(first, f)
    assert phasors.shape == f.shape and rest >= 0
    # a perturbed stage: the mode 15 % lower changes T near it, not at DC
    soft = PiezoStage(replace(StageParams(), mode_freq_hz=1800.0), use_compiler=False)
    other = convergence_check(soft, design, trajectory_freqs_hz=[0.0, 50.0, 1500.0])
    nominal = convergence_check(stage, design, trajectory_freqs_hz=[0.0, 50.0, 1500.0])
    assert other.T_trajectory[0] == pytest.approx(1.0, abs=1e-9)
    given = convergence_check(stage.linear_model(), design, trajectory_freqs_hz=[0.0, 50.0, 1500.0])
    np.testing.assert_allclose(given.T_trajectory, nominal.T_trajectory, rtol=1e-12)
    assert abs(other.T_trajectory[2] - nominal.T_trajectory[2]) > 0.01
    fig = plot_convergence({"nominal": nominal, "mode −15 %": other}, {"nominal": [0.5, 0.9]})
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and "ρ" in ax.get_ylabel()


# -- (c) bad input -------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors():
    theta, x, _ = _toy_network(n=50)
    r = np.ones(50)
    for kwargs, match in (
        ({"eta": -1.0}, "eta must be >= 0"),
        ({"eta": (0.1, math.nan, 0.1)}, "eta must be finite"),
        ({"eta": "fast"}, "eta must be 'auto'"),
        ({"epochs": 0}, "epochs must be a positive integer"),
        ({"step_fraction": -0.5}, "step_fraction"),
    ):
        with pytest.raises(ValueError, match=match):
            effective_learning_gain(theta, x, r, **kwargs)
    with pytest.raises(ValueError, match="residual has a non-finite value"):
        effective_learning_gain(theta, x, np.r_[r[:-1], math.inf])
    with pytest.raises(ValueError, match="residual has 49 samples"):
        effective_learning_gain(theta, x, r[:-1])
    with pytest.raises(ValueError, match="zero everywhere"):
        effective_learning_gain(theta, x, np.zeros(50))
    with pytest.raises(ValueError, match="6·J"):
        network_jacobian(theta[:-1], x)

    P, C, _ = _hand_loop()
    f = [10.0]
    with pytest.raises(ValueError, match="unstable"):
        convergence_check(control.tf([2.0], [1.0, 0.0], TS), 5.0 * C / C, trajectory_freqs_hz=f)
    with pytest.raises(ValueError, match="does not match"):
        convergence_check(P, control.tf([0.1], [1.0, -0.5], 2 * TS), trajectory_freqs_hz=f)
    with pytest.raises(ValueError, match="discrete-time"):
        convergence_check(control.tf([1.0], [1.0, 1.0]), C, trajectory_freqs_hz=f)
    with pytest.raises(TypeError, match="controller must be"):
        convergence_check(P, "PI", trajectory_freqs_hz=f)
    with pytest.raises(ValueError, match="fs/2"):
        convergence_check(P, C, trajectory_freqs_hz=[10.0, 500.0])
    with pytest.raises(ValueError, match="trajectory_freqs_hz has a non-finite"):
        convergence_check(P, C, trajectory_freqs_hz=[math.nan])
    with pytest.raises(ValueError, match="learning_gain has 3 values"):
        convergence_check(P, C, learning_gain=[1.0, 1.0, 1.0], trajectory_freqs_hz=[1.0, 2.0])
    with pytest.raises(ValueError, match="learning_gain has a non-finite"):
        convergence_check(P, C, learning_gain=math.inf, trajectory_freqs_hz=f)
    with pytest.raises(ValueError, match="give trajectory_freqs_hz or a trajectory"):
        convergence_check(P, C)
    with pytest.raises(ValueError, match="need a network"):
        convergence_check(P, C, eta=0.1, trajectory_freqs_hz=f)
    with pytest.raises(ValueError, match="tol"):
        convergence_check(P, C, trajectory_freqs_hz=f, tol=0.0)
    with pytest.raises(ValueError, match="ratios has a non-finite"):
        measured_verdict([0.5, math.nan])
    with pytest.raises(ValueError, match="f0_hz"):
        harmonic_freqs(-10.0)


def test_learner_settings_outside_the_model_are_refused(stage_loop, start_50hz):
    stage, design = stage_loop
    traj, network, _ = start_50hz
    f = [0.0, 50.0]
    with pytest.raises(ValueError, match="mode='per-run'"):
        learning_gains(network, traj, f, learner=RunToRunLearner(target="paper", mode="per-sample"))
    with pytest.raises(ValueError, match="features='reference'"):
        learning_gains(network, traj, f, learner=RunToRunLearner(target="paper", features="output"))
    with pytest.raises(ValueError, match="either learning_gain or network"):
        convergence_check(stage, design, network=network, trajectory=traj, learning_gain=1.0)
    with pytest.raises(ValueError, match="start from a network"):
        predict_and_measure(stage, design.controller(), traj, RunToRunLearner())
    with pytest.raises(TypeError, match="fitted RBFNetwork"):
        learning_gains(network.theta_, traj, f)
    one = RunToRunLearner(target="paper", network=network, n_runs=1).run(
        stage, traj, design.controller()
    )
    with pytest.raises(ValueError, match="at least 2"):
        measured_contraction(one)
    check = convergence_check(stage, design, trajectory=traj)
    two = RunToRunLearner(target="paper", network=network, n_runs=2, epochs=1).run(
        stage, traj, design.controller()
    )
    comparison = compare_contraction(check, two)
    assert comparison.ratios_at_predicted_rates == 1
    # without the run the prediction learns from, no first ratio: absent from the plain form
    assert comparison.predicted_first_ratio is None
    assert "predicted_first_ratio" not in comparison.to_dict()
