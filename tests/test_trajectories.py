"""Tests for piezo_opt.signals.trajectories (units: µm, s, Hz)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_opt.signals import excitation as ex
from piezo_opt.signals import trajectories as tr
from piezo_opt.signals.trajectories import Trajectory

FS_FINE = 1e6  # high rate for the finite-difference cross-checks


def _assert_derivative_chain(traj: Trajectory, rtol: float, exclude: np.ndarray | None = None):
    """Each analytic derivative must match numpy.gradient of the previous signal."""
    dt = traj.dt_s
    keep = np.ones(traj.n_samples, bool) if exclude is None else ~exclude
    pairs = [("v", traj.r, traj.v), ("a", traj.v, traj.a), ("jerk", traj.a, traj.jerk)]
    for label, prev, deriv in pairs:
        fd = np.gradient(prev, dt, edge_order=2)
        scale = np.max(np.abs(deriv))
        assert scale > 0.0, label
        err = np.max(np.abs(fd - deriv)[keep])
        assert err <= rtol * scale, f"{label}: error {err:.3g} vs scale {scale:.3g}"


# --------------------------------------------------------------------------------------
# sine
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("freq", [1.0, 10.0, 50.0, 100.0])
def test_sine_values_and_analytic_derivatives(freq):
    traj = tr.sine(freq)
    assert traj.r[0] == pytest.approx(10.0, abs=1e-12)
    assert traj.v[0] == 0.0
    assert np.max(traj.r) == pytest.approx(90.0, abs=1e-9)
    assert np.min(traj.r) == pytest.approx(10.0, abs=1e-9)
    w = 2 * math.pi * freq
    t = traj.t
    np.testing.assert_allclose(traj.r, 50.0 - 40.0 * np.cos(w * t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.v, 40.0 * w * np.sin(w * t), rtol=0, atol=1e-9 * 40 * w)
    np.testing.assert_allclose(traj.a, 40.0 * w**2 * np.cos(w * t), rtol=0, atol=1e-9 * 40 * w**2)
    np.testing.assert_allclose(
        traj.jerk, -40.0 * w**3 * np.sin(w * t), rtol=0, atol=1e-9 * 40 * w**3
    )
    assert traj.period_s == pytest.approx(1.0 / freq)
    assert traj.fs_hz == 20_000.0
    # default length: whole periods covering max(2 periods, 0.1 s)
    n_periods = max(2, math.ceil(0.1 * freq - 1e-9))
    assert traj.n_samples == round(n_periods * 20_000.0 / freq)
    assert traj.duration_s == pytest.approx(n_periods / freq)


@pytest.mark.parametrize("freq", [1.0, 10.0, 50.0, 100.0])
def test_sine_derivatives_match_finite_differences(freq):
    traj = tr.sine(freq, fs_hz=FS_FINE, duration_s=0.02)
    assert traj.n_samples == 20_000
    _assert_derivative_chain(traj, rtol=1e-5)


@pytest.mark.parametrize("freq", [1.0, 10.0, 50.0, 100.0])
def test_sine_last_period_mask(freq):
    traj = tr.sine(freq, n_periods=3)
    per = round(20_000.0 / freq)
    assert traj.n_samples == 3 * per
    mask = traj.last_period_mask()
    assert mask.dtype == bool
    assert mask.sum() == per
    assert mask[-per:].all()
    assert not mask[:-per].any()
    # the last period is a full cycle: it starts at the bottom, like t = 0
    assert traj.r[mask][0] == pytest.approx(10.0, abs=1e-9)
    np.testing.assert_allclose(traj.r[mask], traj.r[:per], atol=1e-9)


def test_sine_length_options():
    assert tr.sine(10.0, duration_s=0.5).n_samples == 10_000
    assert tr.sine(10.0, n_periods=5, fs_hz=1000.0).n_samples == 500


def test_last_period_mask_non_periodic_and_too_short():
    c = ex.chirp(1.0, 10.0, 0.1)
    assert c.period_s is None
    assert c.last_period_mask().all()
    short = tr.sine(10.0, duration_s=0.05)
    with pytest.raises(ValueError, match="period"):
        short.last_period_mask()


def test_features_matrix():
    traj = tr.sine(10.0, n_periods=2)
    f = traj.features()
    assert f.shape == (traj.n_samples, 4)
    np.testing.assert_array_equal(f[:, 0], traj.r)
    np.testing.assert_array_equal(f[:, 1], traj.v)
    np.testing.assert_array_equal(f[:, 2], traj.a)
    np.testing.assert_array_equal(f[:, 3], traj.jerk)
    assert traj.dt_s == pytest.approx(5e-5)


# --------------------------------------------------------------------------------------
# polynomial
# --------------------------------------------------------------------------------------
def test_polynomial_shape():
    traj = tr.polynomial(n_periods=3)
    per = 200  # 0.01 s at 20 kHz
    assert traj.n_samples == 3 * per
    assert traj.period_s == pytest.approx(0.01)
    assert traj.r[0] == pytest.approx(10.0, abs=1e-12)
    assert traj.v[0] == 0.0
    assert traj.a[0] == 0.0
    assert np.min(traj.r) >= 10.0
    assert np.max(traj.r) <= 90.0
    # peak reached once per period, at skew * T = 70 samples
    assert np.max(traj.r) == pytest.approx(90.0, abs=1e-12)
    for k in range(3):
        seg = traj.r[k * per : (k + 1) * per]
        assert np.argmax(seg) == 70
        assert np.sum(np.isclose(seg, 90.0, rtol=0, atol=1e-9)) == 1
    # periodic: every period identical
    np.testing.assert_allclose(traj.r[per : 2 * per], traj.r[:per], atol=1e-9)
    np.testing.assert_allclose(traj.v[2 * per :], traj.v[:per], atol=1e-6)
    # rise is monotone, fall is monotone
    assert np.all(np.diff(traj.r[:71]) > 0)
    assert np.all(np.diff(traj.r[70:201]) < 0)
    # analytic peak values: |v| <= 2H/T1, |a| <= 6H/T1^2 with T1 = 3.5 ms
    h, t1 = 80.0, 0.0035
    assert np.max(np.abs(traj.v)) == pytest.approx(2 * h / t1, rel=1e-9)
    assert np.max(np.abs(traj.a)) <= 6 * h / t1**2 * (1 + 1e-12)
    assert np.max(np.abs(traj.jerk)) == pytest.approx(48 * h / t1**3, rel=1e-9)


@pytest.mark.parametrize("boundary", ["wrap", "peak"])
def test_polynomial_continuity(boundary):
    fs = 200_000.0
    traj = tr.polynomial(n_periods=2, fs_hz=fs)
    per = 2000
    k = per if boundary == "wrap" else round(0.35 * per)
    dt = traj.dt_s
    # a jump would be O(signal); a continuous signal moves by at most max|derivative| * dt
    for x, dx in ((traj.r, traj.v), (traj.v, traj.a), (traj.a, traj.jerk)):
        bound = np.max(np.abs(dx)) * dt * (1 + 1e-9) + 1e-9 * np.max(np.abs(x))
        assert abs(x[k] - x[k - 1]) <= bound
        assert abs(x[k + 1] - x[k]) <= bound
    # values at the rest points themselves: v = a = 0
    assert traj.v[k] == pytest.approx(0.0, abs=1e-6 * np.max(np.abs(traj.v)))
    assert traj.a[k] == pytest.approx(0.0, abs=1e-6 * np.max(np.abs(traj.a)))
    # the jerk, by design, jumps there (documented)
    assert abs(traj.jerk[k] - traj.jerk[k - 1]) > 0.5 * np.max(np.abs(traj.jerk))


def _circular_asymmetry(x: np.ndarray) -> float:
    """min over shifts of max |x reversed and shifted - x|: 0 iff time-symmetric."""
    rev = x[::-1]
    return min(float(np.max(np.abs(np.roll(rev, s) - x))) for s in range(x.size))


def test_polynomial_not_time_symmetric():
    traj = tr.polynomial(n_periods=2)
    one = traj.r[traj.last_period_mask()]
    assert one.size == 200
    assert _circular_asymmetry(one) > 5.0
    # control: skew = 0.5 gives a time-symmetric profile
    sym = tr.polynomial(n_periods=2, skew=0.5)
    assert _circular_asymmetry(sym.r[sym.last_period_mask()]) < 1e-9


def test_polynomial_derivatives_match_finite_differences():
    traj = tr.polynomial(n_periods=2, fs_hz=FS_FINE)
    per = 10_000
    idx = np.arange(traj.n_samples) % per
    # jerk jumps at the rest points (phase 0 and skew) and has a kink at mid-rise/mid-fall
    # (1750, 6750); the central difference of a straddles these, so skip those samples
    near_rest = np.isin(idx, [per - 1, 0, 1, 3499, 3500, 3501, 1750, 6750])
    _assert_derivative_chain(traj, rtol=1e-5, exclude=near_rest)
    # elsewhere even the jerk is reproduced exactly (a is piecewise quadratic)
    fd_jerk = np.gradient(traj.a, traj.dt_s, edge_order=2)
    np.testing.assert_allclose(
        fd_jerk[~near_rest], traj.jerk[~near_rest], atol=1e-6 * np.max(np.abs(traj.jerk))
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"skew": 0.0}, "skew"),
        ({"skew": 1.0}, "skew"),
        ({"low_um": 90.0, "high_um": 10.0}, "low_um"),
        ({"high_um": 120.0}, "stroke"),
        ({"period_s": 1e-4}, "Nyquist"),
        ({"period_s": -0.01}, "period_s"),
        ({"skew": float("nan")}, "finite"),
    ],
)
def test_polynomial_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tr.polynomial(**kwargs)


# --------------------------------------------------------------------------------------
# multisine
# --------------------------------------------------------------------------------------
def test_multisine_values_and_period():
    freqs, amps = [10.0, 20.0, 35.0], [5.0, 4.0, 3.0]
    phases = [0.1, 0.2, 0.3]
    traj = ex.multisine(freqs, amps, phases_rad=phases, duration_s=0.4)
    t = traj.t
    expected = 50.0 + sum(
        a * np.sin(2 * np.pi * f * t + p) for f, a, p in zip(freqs, amps, phases, strict=True)
    )
    np.testing.assert_allclose(traj.r, expected, atol=1e-10)
    assert traj.period_s == pytest.approx(0.2)  # gcd(10, 20, 35) = 5 Hz
    assert ex.multisine([1.5, 2.5], [1.0, 1.0]).period_s == pytest.approx(2.0)
    assert ex.multisine([10.0, 10.0 * math.sqrt(2)], [1.0, 1.0]).period_s is None
    # default length for a periodic multisine: whole periods covering max(2 periods, 0.1 s)
    assert ex.multisine(freqs, amps).n_samples == 2 * 4000


def test_multisine_phases():
    freqs, amps = [1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0]
    a = ex.multisine(freqs, amps, duration_s=0.1)
    b = ex.multisine(freqs, amps, duration_s=0.1)
    np.testing.assert_array_equal(a.r, b.r)  # Schroeder phases are deterministic
    schroeder = np.mod(-np.pi * np.arange(1, 5) * np.arange(0, 4) / 4, 2 * np.pi)
    c = ex.multisine(freqs, amps, phases_rad=schroeder, duration_s=0.1)
    np.testing.assert_allclose(a.r, c.r, atol=1e-12)
    s1 = ex.multisine(freqs, amps, seed=3, duration_s=0.1)
    s2 = ex.multisine(freqs, amps, seed=3, duration_s=0.1)
    s3 = ex.multisine(freqs, amps, seed=4, duration_s=0.1)
    np.testing.assert_array_equal(s1.r, s2.r)
    assert np.max(np.abs(s1.r - s3.r)) > 1e-3
    with pytest.raises(ValueError, match="seed"):
        ex.multisine(freqs, amps, seed=1, phases_rad=[0, 0, 0, 0])


def test_multisine_derivatives_match_finite_differences():
    traj = ex.multisine([7.0, 31.0, 90.0], [10.0, 5.0, 2.0], seed=0, duration_s=0.02, fs_hz=FS_FINE)
    _assert_derivative_chain(traj, rtol=1e-5)


def test_multisine_stroke_uses_sampled_range():
    # aligned peaks: 50 + 40 + 40 = 130 µm is out of stroke
    with pytest.raises(ValueError, match="out of stroke"):
        ex.multisine([10.0, 20.0], [40.0, 40.0], phases_rad=[np.pi / 2, np.pi / 2])
    # the amplitude sum (56 µm) exceeds the half-stroke, but max|sin x + sin 2x| = 1.76,
    # so the sampled signal (50 ± 49.3 µm) fits and is accepted
    traj = ex.multisine([10.0, 20.0], [28.0, 28.0], phases_rad=[0.0, 0.0])
    assert 0.0 <= traj.r.min() < 1.5
    assert 98.5 < traj.r.max() <= 100.0


# --------------------------------------------------------------------------------------
# one multisine builder: multisine_samples against the formulas it replaced
# --------------------------------------------------------------------------------------
def _old_trajectory_r(freqs, amps, phases, offset, t):
    """Former signals.multisine: r accumulated from the offset, tone by tone."""
    r = np.full(t.size, offset)
    for f, amp, phi in zip(freqs, amps, phases, strict=True):
        w = 2.0 * math.pi * float(f)
        r += amp * np.sin(w * t + phi)
    return r


def _old_dynamic_excitation(
    fs_hz, u_mid_v=5.0, f0_hz=20.0, f_max_hz=4000.0, n_tones=30, amplitude_v=0.05,
    n_periods=8, seed=0,
):  # fmt: skip
    """Former baselines.identification.dynamic_excitation, copied."""
    period = round(fs_hz / f0_hz)
    harm = np.unique(np.round(np.logspace(0, math.log10(f_max_hz / f0_hz), n_tones)))
    harm = harm.astype(int)
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, harm.size)
    n_ramp = round(0.1 * fs_hz)
    n_hold = round(0.05 * fs_hz)
    ramp = u_mid_v * 0.5 * (1 - np.cos(np.pi * np.arange(n_ramp) / n_ramp))
    hold = np.full(n_hold, float(u_mid_v))
    t = np.arange(period * (n_periods + 1)) / fs_hz
    ms = np.zeros(t.size)
    for k, ph in zip(harm, phases, strict=True):
        ms += amplitude_v * np.sin(2 * np.pi * f0_hz * k * t + ph)
    return np.concatenate([ramp, hold, u_mid_v + ms])


def _old_frequency_response_input(
    fs, f_min_hz=100.0, f_max_hz=5000.0, resolution_hz=10.0, u_offset_v=5.0,
    u_amplitude_v=0.3, n_periods=4, seed=0,
):  # fmt: skip
    """Input signal of the former control.identification.frequency_response, copied."""
    n_per = round(fs / resolution_hz)
    k = np.arange(int(np.ceil(f_min_hz / resolution_hz)), int(f_max_hz / resolution_hz) + 1)
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, k.size)
    t = np.arange(n_periods * n_per) / fs
    ms = np.sin(2 * np.pi * np.outer(t, k * resolution_hz) + phases).sum(axis=1)
    return u_offset_v + u_amplitude_v * ms / np.abs(ms).max()


def test_random_phases_are_the_former_streams():
    np.testing.assert_array_equal(
        ex.random_phases(7, 3), np.random.default_rng(3).uniform(0, 2 * np.pi, 7)
    )


@pytest.mark.parametrize(
    ("freqs", "amps", "seed"),
    [
        ([10.0, 20.0, 35.0], [5.0, 4.0, 3.0], 0),
        ([7.0, 31.0, 90.0, 1234.5], [9.0, 5.0, 2.0, 1.0], 2),
    ],
)
def test_multisine_trajectory_matches_former_loop(freqs, amps, seed):
    traj = ex.multisine(freqs, amps, seed=seed, duration_s=0.5)
    old = _old_trajectory_r(freqs, amps, ex.random_phases(len(freqs), seed), 50.0, traj.t)
    # the offset is now added after the tone sum instead of first: measured 1.4e-14 µm
    np.testing.assert_allclose(traj.r, old, rtol=0.0, atol=1e-12)
    raw = ex.multisine_samples(traj.t, freqs, amps, ex.random_phases(len(freqs), seed))
    np.testing.assert_array_equal(traj.r, 50.0 + raw)


def test_dynamic_excitation_matches_former_formula():
    from piezo_opt.baselines.identification import dynamic_excitation

    # default and test settings: bit-identical (2π·(20·k) == (2π·20)·k for these harmonics)
    for kw in ({}, {"seed": 4}, {"f0_hz": 40.0}):
        np.testing.assert_array_equal(
            dynamic_excitation(20_000.0, **kw)[0], _old_dynamic_excitation(20_000.0, **kw)
        )
    # other bases: the tone frequency f0·k is formed before 2π·f instead of (2π·f0)·k;
    # measured ≤ 4.1e-13 V
    for kw in ({"f0_hz": 25.0, "seed": 1}, {"f0_hz": 12.5, "u_mid_v": 3.3}):
        np.testing.assert_allclose(
            dynamic_excitation(20_000.0, **kw)[0],
            _old_dynamic_excitation(20_000.0, **kw),
            rtol=0.0,
            atol=1e-12,
        )


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"f_min_hz": 20.0, "f_max_hz": 8000.0, "resolution_hz": 20.0, "u_offset_v": 2.0},
        {"f_min_hz": 500.0, "f_max_hz": 4000.0, "seed": 3},
    ],
)
def test_frequency_response_input_matches_former_formula(kw):
    """The periods of measure_response's input are the former frequency_response's periods."""
    from piezo_opt.control.frf import measure_response
    from piezo_opt.plant.protocol import OpenLoopPlant

    seen = []

    def record(u, fs):
        seen.append(u.copy())
        return 8.0 * u

    full = {"f_min_hz": 100.0, "f_max_hz": 5000.0, "resolution_hz": 10.0, "u_offset_v": 5.0}
    full.update(kw)
    res = full["resolution_hz"]
    n_per = round(20_000.0 / res)
    k = np.arange(int(np.ceil(full["f_min_hz"] / res)), int(full["f_max_hz"] / res) + 1)
    r = measure_response(
        OpenLoopPlant(record, 20_000.0), full["u_offset_v"], 0.3, n_per, k, seed=kw.get("seed", 0)
    )
    np.testing.assert_allclose(r.response, 8.0, rtol=1e-9)
    # tone by tone with (2π·f)·t instead of numpy's pairwise sum of 2π·(t·f): measured
    # ≤ 2.2e-13 V
    np.testing.assert_allclose(
        seen[0][-n_per:],
        _old_frequency_response_input(20_000.0, **kw)[-n_per:],
        rtol=0.0,
        atol=1e-12,
    )


def test_multisine_samples_checks_shapes():
    with pytest.raises(ValueError, match="one length"):
        ex.multisine_samples(np.arange(4.0), [1.0, 2.0], [1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="t_s"):
        ex.multisine_samples(np.zeros((2, 2)), [1.0], [1.0], [0.0])


# --------------------------------------------------------------------------------------
# chirp
# --------------------------------------------------------------------------------------
def _last_cycle_frequency(traj: Trajectory, offset: float) -> tuple[float, float]:
    """Frequency (Hz) and mid-time (s) of the last cycle, from upward offset crossings."""
    x = traj.r - offset
    k = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    tc = traj.t[k] - x[k] * traj.dt_s / (x[k + 1] - x[k])
    return 1.0 / (tc[-1] - tc[-2]), 0.5 * (tc[-1] + tc[-2])


@pytest.mark.parametrize("method", ["linear", "logarithmic"])
def test_chirp_derivatives_match_finite_differences(method):
    traj = ex.chirp(5.0, 200.0, 0.05, method=method, fs_hz=FS_FINE)
    assert traj.r[0] == pytest.approx(10.0, abs=1e-12)
    assert traj.v[0] == 0.0
    assert traj.period_s is None
    _assert_derivative_chain(traj, rtol=1e-5)


@pytest.mark.parametrize("method", ["linear", "logarithmic"])
def test_chirp_frequency_sweep(method):
    f0, f1, dur = 2.0, 100.0, 1.0
    traj = ex.chirp(f0, f1, dur, method=method)
    assert traj.n_samples == 20_000
    assert np.min(traj.r) >= 10.0 and np.max(traj.r) <= 90.0

    def f_inst(t):
        if method == "linear":
            return f0 + (f1 - f0) * t / dur
        return f0 * (f1 / f0) ** (t / dur)

    # measured from zero crossings, independent of the implementation's phase formula
    f_end, t_mid = _last_cycle_frequency(traj, 50.0)
    assert f_end == pytest.approx(f_inst(t_mid), rel=2e-3)
    assert f_end == pytest.approx(f1, rel=0.06)
    assert f_end < f1  # the last cycle ends before t = T
    # phase law: instantaneous frequency = |v| / (A |sin φ|) away from sin φ = 0
    t = traj.t
    sin_phi = np.sqrt(np.clip(1 - ((50.0 - traj.r) / 40.0) ** 2, 0, 1))
    ok = sin_phi > 0.5
    np.testing.assert_allclose(
        np.abs(traj.v[ok]) / (40.0 * sin_phi[ok]), 2 * np.pi * f_inst(t[ok]), rtol=1e-6
    )


def test_chirp_log_equal_frequencies_is_sine():
    c = ex.chirp(5.0, 5.0, 0.4, method="logarithmic")
    s = tr.sine(5.0, duration_s=0.4)
    np.testing.assert_allclose(c.r, s.r, atol=1e-12)
    np.testing.assert_allclose(c.jerk, s.jerk, atol=1e-9 * np.max(np.abs(s.jerk)))


def test_chirp_bad_method():
    with pytest.raises(ValueError, match="method"):
        ex.chirp(1.0, 10.0, 0.1, method="quadratic")


# --------------------------------------------------------------------------------------
# errors of the constructors
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "build",
    [
        lambda: tr.sine(10_000.0),
        lambda: tr.sine(15_000.0),
        lambda: tr.sine(600.0, fs_hz=1000.0),
        lambda: ex.multisine([10.0, 12_000.0], [1.0, 1.0]),
        lambda: ex.chirp(1.0, 10_000.0, 0.1),
        lambda: ex.chirp(20_000.0, 10.0, 0.1),
    ],
)
def test_nyquist_errors(build):
    with pytest.raises(ValueError, match="Nyquist") as info:
        build()
    assert "fs_hz" in str(info.value)


@pytest.mark.parametrize(
    "build",
    [
        lambda: tr.sine(10.0, amplitude_um=60.0),
        lambda: tr.sine(10.0, offset_um=80.0, amplitude_um=30.0),
        lambda: ex.chirp(1.0, 10.0, 0.1, offset_um=10.0, amplitude_um=20.0),
        lambda: tr.polynomial(low_um=-1.0),
        lambda: tr.sine(10.0, stroke_um=(20.0, 100.0)),
    ],
)
def test_stroke_errors(build):
    with pytest.raises(ValueError, match="out of stroke"):
        build()


def test_stroke_boundary_is_allowed():
    traj = tr.sine(10.0, offset_um=50.0, amplitude_um=50.0)
    assert traj.r.min() == pytest.approx(0.0, abs=1e-12)
    assert traj.r.max() == pytest.approx(100.0, abs=1e-12)


@pytest.mark.parametrize(
    "build",
    [
        lambda: tr.sine(float("nan")),
        lambda: tr.sine(10.0, offset_um=float("nan")),
        lambda: tr.sine(10.0, amplitude_um=float("inf")),
        lambda: tr.sine(10.0, fs_hz=float("nan")),
        lambda: ex.multisine([10.0, float("nan")], [1.0, 1.0]),
        lambda: ex.multisine([10.0], [float("nan")]),
        lambda: ex.chirp(1.0, 10.0, float("nan")),
        lambda: tr.polynomial(period_s=float("inf")),
    ],
)
def test_non_finite_arguments(build):
    with pytest.raises(ValueError, match="finite"):
        build()


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: tr.sine(0.0), "positive"),
        (lambda: tr.sine(-5.0), "positive"),
        (lambda: tr.sine(10.0, fs_hz=0.0), "fs_hz"),
        (lambda: tr.sine(10.0, fs_hz=-1.0), "fs_hz"),
        (lambda: tr.sine(10.0, n_periods=2, duration_s=0.1), "not both"),
        (lambda: tr.polynomial(n_periods=2, duration_s=0.1), "not both"),
        (lambda: tr.sine(10.0, duration_s=5e-5), "2 samples"),
        (lambda: ex.chirp(1.0, 10.0, 1e-5), "2 samples"),
        (lambda: tr.sine(10.0, n_periods=0), "n_periods"),
        (lambda: tr.sine(10.0, n_periods=1.5), "n_periods"),
        (lambda: tr.sine(10.0, amplitude_um=-1.0), "amplitude_um"),
        (lambda: ex.multisine([10.0, 20.0], [1.0]), "amplitudes_um"),
        (lambda: ex.multisine([], []), "freqs_hz"),
    ],
)
def test_other_argument_errors(build, match):
    with pytest.raises(ValueError, match=match):
        build()


# --------------------------------------------------------------------------------------
# Trajectory validation
# --------------------------------------------------------------------------------------
def _arrays(n: int = 10, fs: float = 100.0) -> dict:
    t = np.arange(n) / fs
    return {"t": t, "r": np.sin(t), "v": np.cos(t), "a": -np.sin(t), "jerk": -np.cos(t)}


def _make(**overrides) -> Trajectory:
    kwargs = {**_arrays(), "fs_hz": 100.0, "name": "x", "period_s": None}
    kwargs.update(overrides)
    return Trajectory(**kwargs)


def test_trajectory_valid_construction():
    traj = _make(period_s=0.05)
    assert traj.n_samples == 10
    assert traj.duration_s == pytest.approx(0.1)
    assert traj.dt_s == pytest.approx(0.01)
    assert traj.t.dtype == np.float64
    assert traj.last_period_mask().sum() == 5


@pytest.mark.parametrize("field", ["r", "v", "a", "jerk"])
def test_trajectory_length_mismatch_names_field(field):
    with pytest.raises(ValueError, match=rf"^{field} has length 9"):
        _make(**{field: np.zeros(9)})


@pytest.mark.parametrize("field", ["t", "r", "v", "a", "jerk"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_trajectory_non_finite_names_field(field, bad):
    arr = _arrays()[field].copy()
    arr[3] = bad
    with pytest.raises(ValueError, match=rf"^{field} contains NaN or inf"):
        _make(**{field: arr})


@pytest.mark.parametrize("field", ["t", "r", "jerk"])
def test_trajectory_not_1d_names_field(field):
    with pytest.raises(ValueError, match=rf"^{field} must be 1-D"):
        _make(**{field: np.zeros((10, 1))})


def test_trajectory_t_errors():
    t = np.arange(10) / 100.0
    with pytest.raises(ValueError, match=r"^t must be strictly increasing"):
        _make(t=t[::-1].copy())
    t_rep = t.copy()
    t_rep[4] = t_rep[3]
    with pytest.raises(ValueError, match=r"^t must be strictly increasing"):
        _make(t=t_rep)
    t_jit = t.copy()
    t_jit[4] += 1e-6
    with pytest.raises(ValueError, match=r"^t must be uniformly spaced"):
        _make(t=t_jit)
    with pytest.raises(ValueError, match=r"^t must be uniformly spaced"):
        _make(fs_hz=200.0)
    one = {k: v[:1] for k, v in _arrays().items()}
    with pytest.raises(ValueError, match=r"^t must have at least 2 samples"):
        _make(**one)


def test_trajectory_scalar_errors():
    with pytest.raises(ValueError, match="fs_hz"):
        _make(fs_hz=-100.0)
    with pytest.raises(ValueError, match="period_s"):
        _make(period_s=0.0)
    with pytest.raises(ValueError, match="period_s"):
        _make(period_s=float("nan"))


def test_arrays_are_read_only_copies():
    src = _arrays()
    traj = Trajectory(**src, fs_hz=100.0, name="x")
    src["r"][0] = 123.0  # mutating the input must not leak in
    assert traj.r[0] == 0.0
    for field in ("t", "r", "v", "a", "jerk"):
        arr = getattr(traj, field)
        assert not arr.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1.0
    built = tr.sine(10.0)
    with pytest.raises(ValueError, match="read-only"):
        built.r[0] = 0.0
    with pytest.raises(AttributeError):
        built.name = "other"  # frozen dataclass


# --------------------------------------------------------------------------------------
# from_samples
# --------------------------------------------------------------------------------------
def test_from_samples_infers_fs_and_differentiates():
    ref = tr.sine(10.0, n_periods=1)
    traj = tr.from_samples(ref.t, ref.r, name="meas")
    assert traj.fs_hz == pytest.approx(20_000.0, rel=1e-9)
    assert traj.name == "meas"
    assert traj.period_s is None
    np.testing.assert_array_equal(traj.r, ref.r)
    # second-order differences: relative error ~ (2π f dt)² / 6 per application inside;
    # the one-sided edge stencils are less accurate and compound over three applications
    for got, exp in ((traj.v, ref.v), (traj.a, ref.a), (traj.jerk, ref.jerk)):
        scale = np.max(np.abs(exp))
        assert np.max(np.abs(got - exp)[5:-5]) <= 2e-5 * scale
        assert np.max(np.abs(got - exp)) <= 5e-3 * scale


def test_from_samples_errors():
    t = np.arange(10) / 100.0
    with pytest.raises(ValueError, match=r"^r has length"):
        tr.from_samples(t, np.zeros(9))
    with pytest.raises(ValueError, match="at least 3"):
        tr.from_samples(t[:2], np.zeros(2))
    with pytest.raises(ValueError, match=r"^r contains NaN"):
        tr.from_samples(t, np.full(10, np.nan))
    with pytest.raises(ValueError, match="uniformly spaced"):
        tr.from_samples(t, np.zeros(10), fs_hz=50.0)


# --------------------------------------------------------------------------------------
# property test
# --------------------------------------------------------------------------------------
@st.composite
def _sine_args(draw):
    freq = draw(st.floats(min_value=0.5, max_value=2_000.0))
    offset = draw(st.floats(min_value=0.0, max_value=100.0))
    amp = draw(st.floats(min_value=0.0, max_value=min(offset, 100.0 - offset)))
    return freq, offset, amp


@settings(max_examples=60, deadline=None)
@given(_sine_args())
def test_sine_stays_within_amplitude_band(args):
    freq, offset, amp = args
    traj = tr.sine(freq, offset_um=offset, amplitude_um=amp, n_periods=2)
    for field in ("t", "r", "v", "a", "jerk"):
        assert np.all(np.isfinite(getattr(traj, field)))
    assert np.min(traj.r) >= offset - amp
    assert np.max(traj.r) <= offset + amp
    assert 0.0 - 1e-9 <= np.min(traj.r) and np.max(traj.r) <= 100.0 + 1e-9
    assert traj.v[0] == 0.0
