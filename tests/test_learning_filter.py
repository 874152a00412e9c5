"""Tests of the model-based learning filter (docs/design.md §8).

The loop is simulated in exact periodic steady state per DFT bin: with sensor noise ``n`` the
measured error is ``e_m = S·r − P·S·u_ff − S·n`` and the true error ``e_t = r − y =
S·r − P·S·u_ff + T·n``.

Noise floor derivation (exact model, one learned bin): with ``v = P·S·u_ff`` the update
``u ← Q·(u + γ/(P·S)·e_m)`` gives ``v_{i+1} = a·v_i + b·(S·r − S·n_i)``, ``a = Q·(1 − γ)``,
``b = Q·γ``. Its stationary mean is ``b·S·r/(1 − a)`` and its variance
``|b|²·|S|²·σ_k²/(1 − |a|²)`` (``n_i`` independent of ``v_i``). So ``E|e_t|² = |S·r·(1 −
b/(1 − a))|² + (|b·S|²/(1 − |a|²) + |T|²)·σ_k²``; for ``Q = 1`` the learned part is
``γ/(2 − γ)·|S|²·σ_k²``, i.e. an rms of ``σ·√(γ/(2 − γ))`` through ``S``. White noise of
rms σ (µm) per sample has ``σ_k² = N·σ²`` per rfft bin, so by Parseval the mean square over
the period is σ² times the two-sided mean of the per-bin factor.
"""

from __future__ import annotations

import control
import numpy as np
import pytest

from piezo_opt.control.pid import PIDGains, controller_tf
from piezo_opt.learning import LearningFilter, design_learning_filter, zero_phase_lowpass

FS = 10_000.0
TS = 1.0 / FS
N = 500  # 20 ms period: harmonics of 20 Hz
SIGMA = 0.01  # sensor noise (µm rms)


def plant(fn_hz: float = 1000.0, zeta: float = 0.05, gain: float = 1.5) -> control.TransferFunction:
    """Discrete 2nd-order plant (µm/V, ZOH) with one sample of delay."""
    w = 2 * np.pi * fn_hz
    pd = control.c2d(control.tf([gain * w * w], [1, 2 * zeta * w, w * w]), TS, "zoh")
    return pd * control.tf([1], [1, 0], TS)


def pi_controller(kp: float = 0.01, ki: float = 200.0) -> control.TransferFunction:
    """Discrete PI ``kp + ki·Ts·z/(z − 1)`` (V/µm)."""
    return control.tf([kp + ki * TS, -kp], [1, -1], TS)


def tf_at(sys: control.TransferFunction, z: np.ndarray) -> np.ndarray:
    """Evaluate a SISO tf at ``z`` by its polynomials (independent of python-control)."""
    return np.polyval(sys.num[0][0], z) / np.polyval(sys.den[0][0], z)


def loop_bins(p_sys, c_sys, n: int = N):
    """``S``, ``P·S``, ``T`` on the rfft bins; DC set by the integrator (S = 0, T = 1)."""
    k = np.arange(n // 2 + 1)
    z = np.exp(2j * np.pi * k / n)
    s = np.zeros(k.size, complex)
    ps = np.zeros(k.size, complex)
    t = np.ones(k.size, complex)
    p, c = tf_at(p_sys, z[1:]), tf_at(c_sys, z[1:])
    s[1:] = 1 / (1 + p * c)
    ps[1:] = p * s[1:]
    t[1:] = p * c * s[1:]
    return s, ps, t


def reference(n: int = N) -> np.ndarray:
    """Periodic reference (µm): offset, fundamental and 3rd harmonic."""
    ph = 2 * np.pi * np.arange(n) / n
    return 5.0 + 3.0 * np.sin(ph) + 1.0 * np.sin(3 * ph + 0.4)


def run_ilc(filt: LearningFilter, p_sys, c_sys, n_iter: int, sigma: float, seed: int = 0):
    """Iterate the filter on the exact periodic steady state; return true-error rms per run."""
    rng = np.random.default_rng(seed)
    s, ps, t = loop_bins(p_sys, c_sys, filt.n_period)
    r_k = np.fft.rfft(reference(filt.n_period))
    u = np.zeros(filt.n_period)
    rms = []
    for _ in range(n_iter + 1):
        n_k = np.fft.rfft(sigma * rng.standard_normal(filt.n_period))
        u_k = np.fft.rfft(u)
        e_meas = np.fft.irfft(s * r_k - ps * u_k - s * n_k, n=filt.n_period)
        e_true = np.fft.irfft(s * r_k - ps * u_k + t * n_k, n=filt.n_period)
        rms.append(float(np.sqrt(np.mean(e_true**2))))
        u = filt.update(u, e_meas)
    return np.array(rms)


def two_sided_mean(x: np.ndarray, n: int) -> float:
    w = np.full(x.size, 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    return float(np.sum(w * x) / n)


def predicted_floor(filt: LearningFilter, p_sys, c_sys, sigma: float) -> float:
    """Stationary true-error rms (µm) on an exact model, per the module derivation."""
    n = filt.n_period
    s, ps, t = loop_bins(p_sys, c_sys, n)
    lps = filt.l_gain * ps
    a = filt.q_gain * (1 - lps)
    b = filt.q_gain * lps
    r_k = np.fft.rfft(reference(n))
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_v = np.where(b != 0, b * s * r_k / (1 - a), 0.0)
        learned = np.where(b != 0, np.abs(b * s) ** 2 / (1 - np.abs(a) ** 2), 0.0)
    bias = np.abs(s * r_k - mean_v) ** 2 / n  # per-bin |E_k|²/N
    noise = (learned + np.abs(t) ** 2) * sigma**2  # unlearned bins (b = 0): feedback only
    return float(np.sqrt(two_sided_mean(bias + noise, n)))


def test_exact_model_reaches_noise_floor_in_five_iterations():
    p, c = plant(), pi_controller()
    filt, rep = design_learning_filter([p], c, FS, N)
    assert rep["gamma"] == 1.0 and rep["q_cutoff_hz"] == pytest.approx(FS / 2)
    assert rep["max_contraction"] <= 0.9
    floor = predicted_floor(filt, p, c, SIGMA)
    rms = run_ilc(filt, p, c, 5, SIGMA)
    assert rms[0] > 50 * floor  # the feedback alone tracks far worse than the floor
    assert rms[5] <= 2 * floor
    print(f"γ=1: start {rms[0]:.4g} µm, after 5 runs {rms[5]:.4g} µm, floor {floor:.4g} µm")


@pytest.mark.parametrize("gamma", [1.0, 0.5])
def test_noise_floor_matches_derivation(gamma):
    p, c = plant(), pi_controller()
    # Q ≈ 1 everywhere (huge cut-off): the closed form σ·√(γ/(2 − γ)) through S holds
    filt, _ = design_learning_filter([p], c, FS, N, gammas=(gamma,), cutoffs_hz=[1e7])
    s, _, t = loop_bins(p, c)
    closed_form = SIGMA * np.sqrt(
        two_sided_mean(gamma / (2 - gamma) * np.abs(s) ** 2 + np.abs(t) ** 2, N)
    )
    floor = predicted_floor(filt, p, c, SIGMA)
    assert floor == pytest.approx(closed_form, rel=1e-3)
    rms = run_ilc(filt, p, c, 80, SIGMA, seed=1)
    measured = float(np.sqrt(np.mean(rms[30:] ** 2)))
    print(f"γ={gamma}: measured floor {measured:.5g} µm, predicted {floor:.5g} µm")
    assert measured == pytest.approx(floor, rel=0.05)
    # the learned part alone: σ·√(γ/(2−γ))·rms(S), larger for larger γ
    learned = SIGMA**2 * gamma / (2 - gamma) * two_sided_mean(np.abs(s) ** 2, N)
    fb_only = SIGMA**2 * two_sided_mean(np.abs(t) ** 2, N)
    assert measured**2 - fb_only == pytest.approx(learned, rel=0.3)


def model_set():
    return [plant(), plant(900.0, 0.05, 1.6), plant(1100.0, 0.04, 1.4)]


def contraction(models, c_sys, gamma: float, cutoff: float) -> np.ndarray:
    """Independent check: max over models of |Q|·|1 − γ·P·S/(P̂·Ŝ)| on learned harmonics."""
    k = np.arange(1, (N - 1) // 2 + 1)
    q = 1 / (1 + (k * FS / N / cutoff) ** 4)
    ps_hat = loop_bins(models[0], c_sys)[1][k]
    return np.max(
        [q * np.abs(1 - gamma * loop_bins(m, c_sys)[1][k] / ps_hat) for m in models], axis=0
    )


def test_model_set_lowers_cutoff_and_check_is_honoured():
    models, c = model_set(), pi_controller()
    filt, rep = design_learning_filter(models, c, FS, N)
    assert rep["q_cutoff_hz"] < FS / 2  # a large cut-off is unsafe near the mode (~1 kHz)
    mine = contraction(models, c, filt.gamma, filt.q_cutoff_hz)
    assert np.max(mine) <= rep["margin"] + 1e-12
    np.testing.assert_allclose(mine, rep["contraction"], rtol=1e-9)
    # every pair tried before the chosen one fails the independent check
    for fc, g, worst in rep["tried"][:-1]:
        assert np.max(contraction(models, c, g, fc)) > rep["margin"]
        assert worst > rep["margin"]
    # and learning on each (mismatched) true plant converges without noise
    for m in models:
        rms = run_ilc(filt, m, c, 40, 0.0)
        assert rms[-1] < 0.05 * rms[0]
    print(
        f"model set: γ={rep['gamma']}, cut-off {rep['q_cutoff_hz']:.4g} Hz, "
        f"max contraction {rep['max_contraction']:.3f}"
    )


def test_rejected_candidates_are_never_chosen():
    models, c = model_set(), pi_controller()
    assert np.max(contraction(models, c, 1.0, 5000.0)) > 0.9
    _, rep = design_learning_filter(models, c, FS, N, gammas=(1.0,), cutoffs_hz=[5000, 200])
    assert rep["q_cutoff_hz"] == 200 and rep["gamma"] == 1.0
    with pytest.raises(ValueError, match="no candidate"):
        design_learning_filter(models, c, FS, N, gammas=(1.0, 0.5), cutoffs_hz=[5000, 3000])


def test_pure_dc_error_leaves_feedforward_unchanged():
    filt, _ = design_learning_filter(model_set(), pi_controller(), FS, N)
    assert filt.l_gain[0] == 0 and filt.q_gain[0] == 1
    u_const = np.full(N, 3.0)
    np.testing.assert_allclose(filt.update(u_const, np.full(N, 0.7)), u_const, atol=1e-12)
    u = 2.0 + np.sin(2 * np.pi * np.arange(N) / N)
    np.testing.assert_allclose(
        filt.update(u, np.full(N, -1.3)), filt.update(u, np.zeros(N)), atol=1e-12
    )


def test_update_clips_and_checks_lengths():
    filt, _ = design_learning_filter([plant()], pi_controller(), FS, N)
    e = 50.0 * np.sin(2 * np.pi * np.arange(N) / N)
    out = filt.update(np.zeros(N), e, u_range_v=(0.0, 10.0))
    assert out.min() >= 0.0 and out.max() <= 10.0
    with pytest.raises(ValueError, match="u_ff"):
        filt.update(np.zeros(N - 1), e)
    with pytest.raises(ValueError, match="u_range_v"):
        filt.update(np.zeros(N), e, u_range_v=(1.0, 0.0))


def test_controller_from_pid_gains():
    gains = PIDGains(kp=0.01, ki=200.0, fs_hz=FS)

    class Holder:
        pass

    h = Holder()
    h.gains = gains
    f1, r1 = design_learning_filter([plant()], h, FS, N)
    f2, r2 = design_learning_filter([plant()], controller_tf(gains), FS, N)
    np.testing.assert_allclose(f1.l_gain, f2.l_gain, rtol=1e-12)
    assert r1["q_cutoff_hz"] == r2["q_cutoff_hz"]


def test_zero_phase_lowpass_half_at_cutoff():
    q = zero_phase_lowpass(np.array([0.0, 100.0, 1e6]), 100.0)
    np.testing.assert_allclose(q[:2], [1.0, 0.5])
    assert q[2] < 1e-15


def test_bad_models_raise():
    c = pi_controller()
    with pytest.raises(ValueError, match="at least one model"):
        design_learning_filter([], c, FS, N)
    bad = control.tf([np.nan, 0.1], [1, -0.5], TS)
    with pytest.raises(ValueError, match=r"plant_models\[1\].*finite"):
        design_learning_filter([plant(), bad], c, FS, N)
    with pytest.raises(ValueError, match="discrete"):
        design_learning_filter([control.tf([1], [1, 1])], c, FS, N)
    with pytest.raises(ValueError, match="dt"):
        design_learning_filter([control.tf([0.1], [1, -0.5], 2 * TS)], c, FS, N)
    with pytest.raises(ValueError, match="unstable"):
        design_learning_filter([plant(gain=50.0)], c, FS, N)
    with pytest.raises(ValueError, match="n_period"):
        design_learning_filter([plant()], c, FS, 3)
    with pytest.raises(ValueError, match="n_period"):
        design_learning_filter([plant()], c, FS, 100.5)
    with pytest.raises(ValueError, match="margin"):
        design_learning_filter([plant()], c, FS, N, margin=1.0)
    with pytest.raises(ValueError, match="controller"):
        design_learning_filter([plant()], object(), FS, N)


def test_state_space_response_is_python_controls_own_fallback_bit_for_bit():
    # the batched solve gives what python-control's point-by-point fallback gives
    from piezo_opt.learning.filter import response_at

    ss = control.ss(plant(900.0, 0.03))
    assert ss.nstates >= 2
    z = np.exp(2j * np.pi * np.arange(1, 250) / N)
    m = ss.nstates
    expected = np.array(
        [(ss.C @ np.linalg.solve(zk * np.eye(m) - ss.A, ss.B) + ss.D)[0, 0] for zk in z]
    )
    got = response_at(ss, z)
    assert got.tobytes() == expected.tobytes()
    # transfer functions go through python-control as they are
    tf = plant()
    np.testing.assert_array_equal(response_at(tf, z), np.atleast_1d(tf(z)))
    # a point on a pole (zI − A exactly singular): python-control's own handling
    diag = control.ss(np.diag([0.5, 0.25]), [[1.0], [1.0]], [[1.0, 1.0]], [[0.0]], TS)
    with pytest.warns(RuntimeWarning, match="singular"):
        at_pole = response_at(diag, np.array([0.5 + 0j, -0.5 + 0j]))
    assert not np.isfinite(at_pole[0]) and at_pole[1] == pytest.approx(1 / -1.0 + 1 / -0.75)
