"""Linear models of a black-box plant for feedback design, identified from measurements.

For a plant whose equations are unknown (a user's simulator, a real stage) the feedback loop
is designed from models identified on it:

1. small-signal frequency responses (random-phase multisine, :func:`frequency_response`)
   around several operating points give the reversal slope and the dynamics;
2. each response is fitted with ``G(z) = K · A(z) · M(z) · z⁻¹``: gain K (µm/V), a
   first-order lag A at ``f_lag`` (lumping amplifier and sensor lags) and a second-order mode
   M at ``f_n``, ζ, all zero-order-hold discretised, plus the one-sample measurement delay;
3. the large-signal slope comes from a quasi-static full-range loop (the steepest part of
   its branches);
4. the design set covers the smallest and largest slope and a ±15 % mode shift.

:func:`estimate_frf` estimates a frequency response from any recorded input/output pair
(period-averaged DFT or Welch H1); the Hammerstein baseline fits its linear part to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
from scipy import signal
from scipy.optimize import least_squares

from piezo_opt.plant.characterise import hysteresis_loop
from piezo_opt.plant.protocol import Plant, open_loop
from piezo_opt.signals.excitation import multisine_samples, random_phases

__all__ = [
    "LoopModelFit",
    "estimate_frf",
    "fit_loop_model",
    "frequency_response",
    "identify_design_models",
    "resonance_hz",
]


def frequency_response(
    plant: Plant,
    *,
    f_min_hz: float = 100.0,
    f_max_hz: float = 5000.0,
    resolution_hz: float = 10.0,
    u_offset_v: float = 5.0,
    u_amplitude_v: float = 0.3,
    n_periods: int = 4,
    seed: int | None = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Small-signal frequency response from a random-phase multisine around an offset.

    Parameters
    ----------
    plant : Plant
        The plant.
    f_min_hz, f_max_hz : float
        Excited band (Hz).
    resolution_hz : float, default 10
        Frequency spacing of the excited lines (Hz); the period is ``1/resolution_hz``.
    u_offset_v, u_amplitude_v : float
        Operating point and peak amplitude of the multisine (V).
    n_periods : int, default 4
        Periods applied; the last is analysed (the first ones let transients decay).
    seed : int, optional
        Seed of the phases and the noise.

    Returns
    -------
    f_hz : numpy.ndarray
        Excited frequencies (Hz).
    response_um_per_v : numpy.ndarray of complex
        Y/U at those frequencies (µm/V), including the one-sample measurement delay.
    """
    n_per = round(plant.fs / resolution_hz)
    k = np.arange(int(np.ceil(f_min_hz / resolution_hz)), int(f_max_hz / resolution_hz) + 1)
    if k.size == 0 or k[-1] >= n_per // 2:
        raise ValueError("the excited band must lie below the Nyquist frequency")
    phases = random_phases(k.size, seed)
    t = np.arange(n_periods * n_per) / plant.fs
    ms = multisine_samples(t, k * resolution_hz, np.ones(k.size), phases)
    u = u_offset_v + u_amplitude_v * ms / np.abs(ms).max()
    y = open_loop(plant, u, seed=seed)
    spectrum_u = np.fft.rfft(u[-n_per:])[k]
    spectrum_y = np.fft.rfft(y[-n_per:])[k]
    # y[j] is measured after sample j: one sample later than u[j]
    return k * resolution_hz, spectrum_y / spectrum_u


def estimate_frf(
    x: Any,
    y: Any,
    fs_hz: float,
    *,
    period_samples: int | None = None,
    nperseg: int | None = None,
    min_coherence: float = 0.9,
    f_range_hz: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Frequency response ``Y/X`` at the well-excited frequencies.

    Parameters
    ----------
    x, y : array_like
        Input and output records (same length), transients already removed.
    fs_hz : float
        Sample rate (Hz).
    period_samples : int, optional
        Period of a periodic excitation: the DFT is averaged over whole periods (after
        removing a linear trend) and evaluated at the lines whose input amplitude exceeds
        1 % of the largest.
    nperseg : int, optional
        Segment length of the Welch H1 estimate used otherwise (default ``min(N/8, fs/5)``
        samples, Hann window); frequencies with coherence ``≥ min_coherence`` and input power
        above 1e-6 of its peak are kept.
    min_coherence : float, default 0.9
        Coherence threshold of the Welch estimate.
    f_range_hz : tuple of float, optional
        Keep only frequencies in this range (Hz); default all above 0 Hz.

    Returns
    -------
    f_hz : numpy.ndarray
        Frequencies (Hz).
    frf : numpy.ndarray
        Complex response ``Y/X``.

    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"x and y must be 1-D of equal length, got {x.shape} and {y.shape}")
    if period_samples is not None:
        p = int(period_samples)
        n_per = x.size // p
        if n_per < 1:
            raise ValueError(f"the record has {x.size} samples, fewer than one period ({p})")
        xs = signal.detrend(x[: n_per * p]).reshape(n_per, p)
        ys = signal.detrend(y[: n_per * p]).reshape(n_per, p)
        xf = np.fft.rfft(xs, axis=1).mean(axis=0)
        yf = np.fft.rfft(ys, axis=1).mean(axis=0)
        f = np.fft.rfftfreq(p, 1.0 / fs_hz)
        keep = np.abs(xf) >= 0.01 * np.max(np.abs(xf[1:]))
        keep[0] = False
        f, frf = f[keep], yf[keep] / xf[keep]
    else:
        seg = int(nperseg) if nperseg is not None else int(min(x.size // 8, fs_hz / 5))
        seg = max(seg, 16)
        xd = signal.detrend(x, type="linear")
        yd = signal.detrend(y, type="linear")
        f, pxy = signal.csd(xd, yd, fs=fs_hz, nperseg=seg)
        _, pxx = signal.welch(xd, fs=fs_hz, nperseg=seg)
        _, coh = signal.coherence(xd, yd, fs=fs_hz, nperseg=seg)
        keep = (f > 0) & (coh >= min_coherence) & (pxx >= 1e-6 * np.max(pxx))
        f, frf = f[keep], pxy[keep] / pxx[keep]  # scipy's csd(x, y) averages conj(X)·Y
    if f_range_hz is not None:
        lo, hi = f_range_hz
        sel = (f >= lo) & (f <= hi)
        f, frf = f[sel], frf[sel]
    return f, frf


def resonance_hz(f_hz: np.ndarray, response: np.ndarray) -> float:
    """Frequency of the largest magnitude of a frequency response (Hz)."""
    return float(f_hz[int(np.argmax(np.abs(response)))])


@dataclass(frozen=True)
class LoopModelFit:
    """Parameters of ``K · A(z) · M(z) · z⁻¹`` fitted to a frequency response.

    Attributes
    ----------
    gain_um_per_v : float
        Low-frequency gain K (µm/V).
    lag_hz : float
        Corner of the first-order lag (Hz).
    mode_hz : float
        Mode frequency f_n (Hz).
    damping : float
        Mode damping ratio ζ.
    rms_error : float
        RMS of the relative complex fit error over the fitted lines.
    delay_samples : int
        Whole-sample delay d in ``z⁻ᵈ`` (0 or 1) before the one-sample measurement delay.
    """

    gain_um_per_v: float
    lag_hz: float
    mode_hz: float
    damping: float
    rms_error: float
    delay_samples: int = 1

    def model(
        self, fs_hz: float, gain_um_per_v: float | None = None, mode_hz: float | None = None
    ) -> control.StateSpace:
        """Discrete model with optional gain and mode overrides (dt = 1/fs)."""
        k = self.gain_um_per_v if gain_um_per_v is None else gain_um_per_v
        f_n = self.mode_hz if mode_hz is None else mode_hz
        w_l = 2 * math.pi * self.lag_hz
        w_n = 2 * math.pi * f_n
        cont = control.tf(
            [k * w_l * w_n**2], np.polymul([1, w_l], [1, 2 * self.damping * w_n, w_n**2])
        )
        model = control.c2d(control.ss(cont), 1.0 / fs_hz, "zoh")
        delay = control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]], 1.0 / fs_hz)
        for _ in range(self.delay_samples):
            model = delay * model
        return model


def _response(log_params: np.ndarray, f_hz: np.ndarray, fs_hz: float, delay: int) -> np.ndarray:
    k, f_l, f_n, zeta = np.exp(log_params)
    model = LoopModelFit(k, f_l, f_n, zeta, 0.0, delay).model(fs_hz)
    z = np.exp(2j * np.pi * f_hz / fs_hz)
    resp = control.frequency_response(model, 2 * np.pi * f_hz).complex.ravel()
    # frequency_response() measures y after the sample: one sample ahead of the loop model
    return z * resp


def fit_loop_model(f_hz: np.ndarray, response: np.ndarray, fs_hz: float) -> LoopModelFit:
    """Fit ``K · A · M · z⁻¹`` to a measured frequency response (µm/V).

    The fit is a bounded nonlinear least-squares problem in the logarithms of the four
    parameters, on the complex error relative to the measured magnitude, for a whole-sample
    delay of 0 and of 1 (the smaller error wins: a plant may respond within the sample).

    Parameters
    ----------
    f_hz : numpy.ndarray
        Frequencies (Hz).
    response : numpy.ndarray of complex
        Measured response y/u as returned by :func:`frequency_response` (µm/V).
    fs_hz : float
        Sample rate (Hz).

    Returns
    -------
    LoopModelFit
        The fitted parameters.
    """
    mag = np.abs(response)
    k0 = float(np.median(mag[: max(3, mag.size // 20)]))
    f_peak = float(f_hz[int(np.argmax(mag))])
    zeta0 = max(0.002, min(0.5, k0 / (2 * float(mag.max()))))
    nyq = fs_hz / 2
    weight = 1.0 / np.maximum(mag, 1e-3 * mag.max())

    lb = np.log([1e-6, 10.0, float(f_hz[0]), 1e-4])
    ub = np.log([1e6, 0.99 * nyq, 0.99 * nyq, 2.0])
    x0 = np.clip(np.log([k0, 0.5 * nyq, f_peak, zeta0]), lb + 1e-9, ub - 1e-9)
    best = None
    for delay in (0, 1):

        def resid(th: np.ndarray, d: int = delay) -> np.ndarray:
            r = (_response(th, f_hz, fs_hz, d) - response) * weight
            return np.concatenate([r.real, r.imag])

        sol = least_squares(resid, x0, bounds=(lb, ub))
        rms = float(np.sqrt(np.mean(sol.fun**2)))
        if best is None or rms < best.rms_error:
            best = LoopModelFit(*(float(v) for v in np.exp(sol.x)), rms, delay)
    return best


def _max_branch_slope(plant: Plant, seed: int | None) -> float:
    """Steepest local slope dy/du (µm/V) along a quasi-static full-range loop."""
    freq = 1.0
    n = round(plant.fs / freq)
    t = np.arange(2 * n) / plant.fs
    u = 5.0 - 5.0 * np.cos(2 * np.pi * freq * t)
    y = open_loop(plant, u, seed=seed)[-n:]
    u = u[-n:]
    step = max(1, n // 200)  # slopes over 1/200 of a period
    du = u[step:] - u[:-step]
    dy = y[step:] - y[:-step]
    ok = np.abs(du) > 0.02
    return float(np.percentile(dy[ok] / du[ok], 99))


def identify_design_models(
    plant: Plant,
    *,
    operating_points_v: tuple[float, ...] = (2.0, 5.0, 8.0),
    resonance_shift: float = 0.15,
    seed: int | None = 0,
) -> tuple[dict[str, control.StateSpace], list[LoopModelFit]]:
    """Identify the set of linear models a robust feedback design must cover.

    Parameters
    ----------
    plant : Plant
        Any Plant driven by 0–10 V.
    operating_points_v : tuple of float
        Offsets of the small-signal experiments (V).
    resonance_shift : float, default 0.15
        Relative mode shift covered (±); wider than the built-in stage's ±10 % to absorb
        identification error (on the built-in stage a ±10 % design exceeds Ms = 6 dB by
        1.2 dB on the true model with the mode 10 % low).
    seed : int, optional
        Noise seed.

    Returns
    -------
    models : dict of str to control.StateSpace
        Nominal (mean slope, the loop's stroke over the voltage range), smallest and
        largest slope, and the nominal model with the mode shifted by ± ``resonance_shift``.
    fits : list of LoopModelFit
        One fit per operating point.
    """
    fits = []
    for u0 in operating_points_v:
        f_hz, resp = frequency_response(
            plant,
            f_min_hz=20.0,
            f_max_hz=0.4 * plant.fs,
            resolution_hz=20.0,
            u_offset_v=u0,
            u_amplitude_v=0.2,
            seed=seed,
        )
        fits.append(fit_loop_model(f_hz, resp, plant.fs))
    base = min(fits, key=lambda f: f.rms_error)
    k_lo = min(f.gain_um_per_v for f in fits)
    k_hi = max(_max_branch_slope(plant, seed), max(f.gain_um_per_v for f in fits))
    k_nom = hysteresis_loop(plant, 1.0, n_periods=2, seed=seed).stroke_um / 10.0
    k_nom = min(max(k_nom, k_lo), k_hi)
    fs = plant.fs
    models = {
        f"nominal ({k_nom:.1f} µm/V)": base.model(fs, k_nom),
        f"min slope ({k_lo:.1f} µm/V)": base.model(fs, k_lo),
        f"max slope ({k_hi:.1f} µm/V)": base.model(fs, k_hi),
    }
    for sign in (-1.0, 1.0):
        f_n = base.mode_hz * (1 + sign * resonance_shift)
        models[f"mode {f_n:.0f} Hz"] = base.model(fs, k_nom, f_n)
    return models, fits
