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
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import control
import numpy as np
from scipy import signal
from scipy.optimize import least_squares

from piezo_opt.plant.protocol import Plant, input_range_v, open_loop
from piezo_opt.signals.excitation import multisine_samples, random_phases

__all__ = [
    "LOOP_MODEL_ORDERS",
    "LoopIdentification",
    "LoopModelFit",
    "MeasuredResponse",
    "StepEstimate",
    "estimate_frf",
    "fit_loop_model",
    "frequency_response",
    "identify_loop",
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


# --------------------------------------------------------------------------------------------
# loop models of a black-box plant
# --------------------------------------------------------------------------------------------
#: Model orders tried by :func:`fit_loop_model`: (first-order lag, number of modes,
#: direct feed-through), simplest first. ``gain`` is ``K·z⁻ᵈ`` (d = 0: within the sample).
LOOP_MODEL_ORDERS: dict[str, tuple[bool, int, bool]] = {
    "gain": (False, 0, False),
    "lag": (True, 0, False),
    "lag+ft": (True, 0, True),
    "mode": (False, 1, False),
    "mode+ft": (False, 1, True),
    "lag+mode": (True, 1, False),
    "lag+mode+ft": (True, 1, True),
    "lag+2 modes": (True, 2, False),
}


def _ct_matrices(
    lag_hz: float | None, modes: Sequence[tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-DC-gain series realisation (A, B, C) of a lag followed by modes (continuous)."""
    n = (1 if lag_hz is not None else 0) + 2 * len(modes)
    a = np.zeros((n, n))
    b = np.zeros(n)
    prev: int | None = None  # index of the previous block's output state
    i = 0
    if lag_hz is not None:
        w = 2.0 * math.pi * lag_hz
        a[0, 0], b[0], prev, i = -w, w, 0, 1
    for f_n, zeta in modes:
        w = 2.0 * math.pi * f_n
        a[i, i + 1] = 1.0
        a[i + 1, i] = -w * w
        a[i + 1, i + 1] = -2.0 * zeta * w
        if prev is None:
            b[i + 1] = w * w
        else:
            a[i + 1, prev] = w * w
        prev, i = i, i + 2
    c = np.zeros(n)
    if prev is not None:
        c[prev] = 1.0
    return a, b, c


def _expm_small(m: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix: scaling and squaring of a 12-term Taylor sum."""
    norm = float(np.max(np.sum(np.abs(m), axis=1)))
    s = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    x = m / 2.0**s
    term = np.eye(m.shape[0])
    out = term.copy()
    for j in range(1, 13):
        term = term @ x / j
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def _zoh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    n = a.shape[0]
    big = np.zeros((n + 1, n + 1))
    big[:n, :n] = a * ts
    big[:n, n] = b * ts
    e = _expm_small(big)
    return e[:n, :n], e[:n, n]


@dataclass(frozen=True)
class LoopModelFit:
    """A linear loop model of a black-box plant fitted to a measured frequency response.

    The continuous part ``G(s) = K·[β + (1 − β)·A(s)·ΠMᵢ(s)]`` (first-order lag ``A`` at
    ``lag_hz``, modes ``Mᵢ = ωᵢ²/(s² + 2ζᵢωᵢs + ωᵢ²)``, feed-through fraction ``β``) is
    zero-order-hold discretised and delayed by ``delay_samples``; the loop model adds the
    sample between applying ``u`` and using ``y`` (:meth:`model`). The ``gain`` order is
    ``K·z⁻ᵈ`` alone.

    Attributes
    ----------
    order : str
        One of :data:`LOOP_MODEL_ORDERS`.
    gain_um_per_v : float
        Static gain K (µm/V).
    lag_hz : float or None
        Lag corner (Hz).
    modes : tuple of (float, float)
        ``(f_n Hz, ζ)`` of each mode.
    feedthrough : float
        β, the part of K acting within the sample (0 without feed-through).
    delay_samples : int
        Whole samples of delay d of the measured response.
    fs_hz : float
        Sample rate (Hz).
    fit_error : float
        Coherence-weighted relative RMS error over all fitted lines.
    validation_error : float
        The same error on the lines left out of the fit that chose the order.
    at_bounds : tuple of str
        Parameters that ended on a bound of the fit (``'lag_hz'``, ``'mode1_hz'``, …).
    mode_rel_std : tuple of float
        Relative standard deviation of each mode frequency (from the fit's Jacobian).
    """

    order: str
    gain_um_per_v: float
    lag_hz: float | None
    modes: tuple[tuple[float, float], ...]
    feedthrough: float
    delay_samples: int
    fs_hz: float
    fit_error: float = math.nan
    validation_error: float = math.nan
    at_bounds: tuple[str, ...] = ()
    mode_rel_std: tuple[float, ...] = ()

    def _discrete(self, mode_scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        modes = [(f * mode_scale, z) for f, z in self.modes]
        a, b, c = _ct_matrices(self.lag_hz, modes)
        ad, bd = _zoh(a, b, 1.0 / self.fs_hz)
        return ad, bd, c

    def response(
        self, f_hz: np.ndarray, gain_um_per_v: float | None = None, mode_scale: float = 1.0
    ) -> np.ndarray:
        """Measured-convention response ``y/u`` (y after the sample, µm/V) at ``f_hz``."""
        k = self.gain_um_per_v if gain_um_per_v is None else gain_um_per_v
        z = np.exp(2j * np.pi * np.asarray(f_hz, float) / self.fs_hz)
        out = np.full(z.shape, k * (self.feedthrough if self.order != "gain" else 1.0), complex)
        if self.order != "gain":
            ad, bd, c = self._discrete(mode_scale)
            n = ad.shape[0]
            m = z[:, None, None] * np.eye(n)[None] - ad[None]
            x = np.linalg.solve(m, np.broadcast_to(bd, (z.size, n))[..., None])[..., 0]
            out = out + k * (1.0 - self.feedthrough) * z * (x @ c)
        return out * z ** (-self.delay_samples)

    def model(
        self, gain_um_per_v: float | None = None, mode_scale: float = 1.0
    ) -> control.StateSpace:
        """Discrete loop model u (V) → y (µm) used by the feedback one sample later."""
        k = self.gain_um_per_v if gain_um_per_v is None else gain_um_per_v
        d = self.delay_samples
        if self.order == "gain":
            ad, bd, c, beta = np.zeros((0, 0)), np.zeros(0), np.zeros(0), 1.0
        else:
            (ad, bd, c), beta = self._discrete(mode_scale), self.feedthrough
        n = ad.shape[0]
        size = d + n + 1  # delay chain, dynamics, the sample of the feedback
        a = np.zeros((size, size))
        b = np.zeros((size, 1))
        if d:
            b[0, 0] = 1.0
            for i in range(1, d):
                a[i, i - 1] = 1.0
        src = d - 1  # state holding the delayed input (−1: u itself)
        a[d : d + n, d : d + n] = ad
        if src < 0:
            b[d : d + n, 0] = bd
            b[d + n, 0] = 1.0
        else:
            a[d : d + n, src] = bd
            a[d + n, src] = 1.0
        cm = np.zeros((1, size))
        cm[0, d : d + n] = k * (1.0 - beta) * c
        cm[0, d + n] = k * beta
        return control.ss(a, b, cm, np.zeros((1, 1)), 1.0 / self.fs_hz)

    def describe(self) -> str:
        """One line: order, parameters (Hz, µm/V) and the parameters on a bound."""
        parts = [f"{self.order}: K = {self.gain_um_per_v:.4g} µm/V"]
        if self.lag_hz is not None:
            parts.append(f"lag {self.lag_hz:.4g} Hz")
        for f_n, zeta in self.modes:
            parts.append(f"mode {f_n:.4g} Hz ζ = {zeta:.3g}")
        if self.feedthrough > 0.0:
            parts.append(f"feed-through {self.feedthrough:.3g}")
        parts.append(f"delay {self.delay_samples}")
        parts.append(f"fit error {self.fit_error:.3g}")
        if self.at_bounds:
            parts.append("on bounds: " + ", ".join(self.at_bounds))
        return ", ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready parameters."""
        return {
            "order": self.order,
            "gain_um_per_v": self.gain_um_per_v,
            "lag_hz": self.lag_hz,
            "modes": [list(m) for m in self.modes],
            "feedthrough": self.feedthrough,
            "delay_samples": self.delay_samples,
            "fit_error": self.fit_error,
            "validation_error": self.validation_error,
            "at_bounds": list(self.at_bounds),
        }


def _weights(response: np.ndarray, sigma: np.ndarray | None) -> np.ndarray:
    """Relative weights ``|H|/(|H|² + 4σ²)``: noisy lines count less."""
    mag = np.abs(response)
    s2 = 0.0 if sigma is None else 4.0 * np.asarray(sigma) ** 2
    return mag / np.maximum(mag**2 + s2, 1e-300)


def _unpack(order: str, th: np.ndarray, d: int, fs: float) -> LoopModelFit:
    lag, n_modes, ft = LOOP_MODEL_ORDERS[order]
    i = 1
    lag_hz = None
    if lag:
        lag_hz, i = float(np.exp(th[1])), 2
    modes = []
    for _ in range(n_modes):
        modes.append((float(np.exp(th[i])), float(np.exp(th[i + 1]))))
        i += 2
    beta = float(th[i]) if ft else 0.0
    return LoopModelFit(order, float(np.exp(th[0])), lag_hz, tuple(modes), beta, d, fs)


def _param_names(order: str) -> list[str]:
    lag, n_modes, ft = LOOP_MODEL_ORDERS[order]
    names = ["gain"] + (["lag_hz"] if lag else [])
    for j in range(n_modes):
        names += [f"mode{j + 1}_hz", f"mode{j + 1}_damping"]
    return names + (["feedthrough"] if ft else [])


def _peak_candidates(f_hz: np.ndarray, mag: np.ndarray, n: int = 3) -> list[float]:
    """Frequencies of the most prominent local maxima of |H| (Hz)."""
    out = []
    for k in range(1, mag.size - 1):
        lo, hi = max(0, k - 4), min(mag.size, k + 5)
        if mag[k] >= mag[lo:hi].max():
            out.append((mag[k] / np.median(mag[lo:hi]), float(f_hz[k])))
    out.sort(reverse=True)
    return [f for _, f in out[:n]]


def _starts(order: str, f_hz: np.ndarray, h: np.ndarray, fs: float) -> list[np.ndarray]:
    lag, n_modes, ft = LOOP_MODEL_ORDERS[order]
    mag = np.abs(h)
    k0 = float(np.median(mag[: min(3, mag.size)]))
    below = np.nonzero(mag < k0 / math.sqrt(2.0))[0]
    f3 = float(f_hz[below[0]]) if below.size else 0.2 * fs
    peaks = _peak_candidates(f_hz, mag) or [0.3 * fs]
    mode_sets: list[list[tuple[float, float]]] = [[]]
    if n_modes == 1:
        mode_sets = [[(f, z)] for f in peaks for z in (0.02, 0.3)] + [[(min(f3, 0.4 * fs), 0.7)]]
    elif n_modes == 2:
        pairs = [(a, b) for i, a in enumerate(peaks) for b in peaks[i + 1 :]]
        mode_sets = [[(a, 0.02), (b, 0.02)] for a, b in pairs] or [[(peaks[0], 0.05),
                                                                      (0.3 * fs, 0.3)]]  # fmt: skip
    out = []
    for ms in mode_sets:
        th = [math.log(k0)] + ([math.log(f3)] if lag else [])
        for f, z in ms:
            th += [math.log(f), math.log(z)]
        if ft:
            th.append(0.5)
        out.append(np.array(th))
    return out


def _bounds(order: str, f_hz: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    lag, n_modes, ft = LOOP_MODEL_ORDERS[order]
    f_lo = 0.1 * float(f_hz[0])
    lb, ub = [math.log(1e-6)], [math.log(1e6)]
    if lag:
        lb.append(math.log(f_lo))
        ub.append(math.log(0.49 * fs))
    for _ in range(n_modes):
        lb += [math.log(max(f_lo, 0.5 * float(f_hz[0]))), math.log(1e-4)]
        ub += [math.log(0.49 * fs), math.log(2.0)]
    if ft:
        lb.append(0.0)
        ub.append(0.999)
    return np.array(lb), np.array(ub)


def _fit_one(
    order: str, d: int, th0: np.ndarray, f_hz: np.ndarray, h: np.ndarray, w: np.ndarray, fs: float
) -> tuple[np.ndarray, float, Any]:
    lb, ub = _bounds(order, f_hz, fs)
    x0 = np.clip(th0, lb + 1e-9, ub - 1e-9)

    def resid(th: np.ndarray) -> np.ndarray:
        r = (_unpack(order, th, d, fs).response(f_hz) - h) * w
        return np.concatenate([r.real, r.imag])

    sol = least_squares(resid, x0, bounds=(lb, ub), x_scale=1.0, max_nfev=200)
    return sol.x, float(np.sqrt(np.mean(sol.fun**2) * 2.0)), sol


def _rel_error(fit: LoopModelFit, f_hz: np.ndarray, h: np.ndarray, w: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.abs((fit.response(f_hz) - h) * w) ** 2)))


def fit_loop_model(
    f_hz: np.ndarray,
    response: np.ndarray,
    fs_hz: float,
    *,
    sigma: np.ndarray | None = None,
    orders: Sequence[str] | None = None,
    max_delay: int = 2,
) -> LoopModelFit:
    """Choose and fit a loop model order to a measured frequency response.

    Every order of :data:`LOOP_MODEL_ORDERS` (or ``orders``) is fitted with every whole
    delay up to ``max_delay`` from several starts (the |H| corner for the lag, the prominent
    peaks for the modes) on the even lines, and scored on the odd lines (the validation
    error: coherence-weighted relative RMS). The simplest order within 15 % (and 0.01) of the
    best validation error wins; ``lag+2 modes`` is only tried when the best one-mode order
    leaves more than 5 % error. The winner is refitted on all lines; parameters ending on a
    bound are listed in ``at_bounds``.

    Parameters
    ----------
    f_hz : numpy.ndarray
        Frequencies (Hz).
    response : numpy.ndarray of complex
        Measured ``y/u`` with ``y`` after the sample (µm/V), as :func:`frequency_response`.
    fs_hz : float
        Sample rate (Hz).
    sigma : numpy.ndarray, optional
        Standard deviation of each line's estimate (µm/V); noisy lines weigh less.
    orders : sequence of str, optional
        Orders to try (default all).
    max_delay : int, default 2
        Largest whole-sample delay tried.

    Returns
    -------
    LoopModelFit
        The chosen model with its errors, bound flags and mode-frequency uncertainty.
    """
    f_hz = np.asarray(f_hz, float)
    h = np.asarray(response, complex)
    if f_hz.size < 8:
        raise ValueError(f"a loop model needs at least 8 measured lines, got {f_hz.size}")
    w = _weights(h, sigma)
    tr, va = slice(0, None, 2), slice(1, None, 2)
    names = list(LOOP_MODEL_ORDERS) if orders is None else list(orders)
    scored: dict[str, tuple[float, np.ndarray, int]] = {}
    for order in names:
        if order == "lag+2 modes" and orders is None:
            one = [v[0] for k, v in scored.items() if LOOP_MODEL_ORDERS[k][1] == 1]
            if one and min(one) < 0.05:
                continue
        best: tuple[float, np.ndarray, int] | None = None
        for d in range(max_delay + 1):
            for th0 in _starts(order, f_hz[tr], h[tr], fs_hz):
                th, _, _ = _fit_one(order, d, th0, f_hz[tr], h[tr], w[tr], fs_hz)
                val = _rel_error(_unpack(order, th, d, fs_hz), f_hz[va], h[va], w[va])
                if best is None or val < best[0]:
                    best = (val, th, d)
        assert best is not None
        scored[order] = best
    best_val = min(v[0] for v in scored.values())
    ok = [o for o in scored if scored[o][0] <= max(1.15 * best_val, best_val + 0.01)]
    order = min(ok, key=lambda o: (len(_param_names(o)), scored[o][0]))
    val, th0, d = scored[order]
    th, _, sol = _fit_one(order, d, th0, f_hz, h, w, fs_hz)
    lb, ub = _bounds(order, f_hz, fs_hz)
    names_p = _param_names(order)
    on_bound = tuple(
        n for n, x, lo, hi in zip(names_p, th, lb, ub, strict=True)
        if n != "feedthrough" and (x - lo < 1e-3 or hi - x < 1e-3)
    )  # fmt: skip
    rel_std = ()
    n_modes = LOOP_MODEL_ORDERS[order][1]
    if n_modes:
        jac = sol.jac
        dof = max(1, sol.fun.size - th.size)
        s2 = float(np.sum(sol.fun**2)) / dof
        try:
            cov = s2 * np.linalg.pinv(jac.T @ jac)
        except np.linalg.LinAlgError:
            cov = np.full((th.size, th.size), np.inf)
        first = 2 if LOOP_MODEL_ORDERS[order][0] else 1
        rel_std = tuple(
            float(math.sqrt(max(cov[first + 2 * j, first + 2 * j], 0.0))) for j in range(n_modes)
        )
    fit = _unpack(order, th, d, fs_hz)
    return replace(
        fit,
        fit_error=_rel_error(fit, f_hz, h, w),
        validation_error=float(val),
        at_bounds=on_bound,
        mode_rel_std=rel_std,
    )


# --------------------------------------------------------------------------------------------
# experiments on a black-box plant
# --------------------------------------------------------------------------------------------
class _Clock:
    """Wall time spent running the plant (s), to tell it from the computation."""

    def __init__(self) -> None:
        self.plant_s = 0.0
        self.samples = 0

    def run(self, plant: Plant, u: np.ndarray, seed: int | None) -> np.ndarray:
        t0 = time.perf_counter()
        y = open_loop(plant, u, seed=seed)
        self.plant_s += time.perf_counter() - t0
        self.samples += u.size
        return y


def _ramp(lo: float, hi: float, n: int) -> np.ndarray:
    """Raised-cosine move from ``lo`` to ``hi`` in ``n`` samples (no step to ring)."""
    return lo + (hi - lo) * 0.5 * (1.0 - np.cos(np.pi * np.arange(n) / max(n, 1)))


@dataclass(frozen=True)
class StepEstimate:
    """First look at a plant: a small step around the operating point.

    Attributes
    ----------
    gain_um_per_v : float
        Settled step response over step size (µm/V).
    settling_s : float
        Time after which the response stays within 5 % of its final change (s).
    noise_um : float
        Sensor noise standard deviation (µm), from sample-to-sample differences.
    ring_hz : float or None
        Frequency of a ringing seen after the step (Hz), None if there is none.
    """

    gain_um_per_v: float
    settling_s: float
    noise_um: float
    ring_hz: float | None


def _step_estimate(
    plant: Plant,
    u_lo: float,
    u0: float,
    du: float,
    seed: int | None,
    clock: _Clock,
    max_hold_samples: int,
) -> StepEstimate:
    fs = plant.fs
    hold = max(0.05, 200.0 / fs)
    for _ in range(16):
        n = round(hold * fs)
        u = np.concatenate([_ramp(u_lo, u0, n // 2), np.full(n, u0), np.full(n, u0 + du)])
        y = clock.run(plant, u, seed)
        pre, post = y[n // 2 : n // 2 + n], y[n // 2 + n :]
        half = pre[n // 2 :]
        t = np.arange(half.size)
        slope, icpt = np.polyfit(t, half, 1)
        base = icpt + slope * (t[-1] + 1 + np.arange(n))  # the drift continued
        resp = post - base
        final = float(np.mean(resp[-max(1, n // 10) :]))
        noise = float(np.std(np.diff(half)) / math.sqrt(2.0))
        band = max(0.05 * abs(final), 3.0 * noise)
        out = np.nonzero(np.abs(resp - final) > band)[0]
        settle = 0 if out.size == 0 else int(out[-1]) + 1
        if settle < 0.5 * n or 2 * n > max_hold_samples:
            break
        hold *= 2.0
    ring = None
    tail = resp[: max(settle, 8)] - final
    if tail.size >= 8:
        spec = np.abs(np.fft.rfft(tail * np.hanning(tail.size), 8 * tail.size))
        k = int(np.argmax(spec[1:])) + 1
        f_ring = k * fs / (8 * tail.size)
        if spec[k] > 3.0 * spec[1] and f_ring > 2.0 / (tail.size / fs):
            ring = float(f_ring)
    return StepEstimate(final / du, max(settle, 1) / fs, noise, ring)


@dataclass(frozen=True)
class MeasuredResponse:
    """A small-signal frequency response measured with a periodic multisine.

    Attributes
    ----------
    u0_v, amplitude_v : float
        Operating point and peak amplitude (V).
    f_hz : numpy.ndarray
        Excited lines (Hz).
    response : numpy.ndarray of complex
        Mean ``y/u`` over the analysed periods (µm/V), y after the sample.
    sigma : numpy.ndarray
        Standard deviation of that mean (µm/V), from the period-to-period spread.
    """

    u0_v: float
    amplitude_v: float
    f_hz: np.ndarray
    response: np.ndarray
    sigma: np.ndarray


def _lines(n_per: int, fs: float, ring_hz: float | None, n_lines: int = 120) -> np.ndarray:
    """DFT bins of the multisine: log-spaced, plus every bin within ±15 % of a ringing."""
    df = fs / n_per
    k_max = int(0.45 * fs / df)
    k = set(np.unique(np.round(np.geomspace(1, k_max, n_lines)).astype(int)).tolist())
    if ring_hz is not None:
        lo, hi = int(0.85 * ring_hz / df), int(1.15 * ring_hz / df) + 1
        k.update(range(max(lo, 1), min(hi, k_max) + 1, max(1, (hi - lo) // 40)))
    return np.array(sorted(k))


def _multisine_response(
    plant: Plant,
    u_lo: float,
    u0: float,
    amplitude: float,
    n_per: int,
    k: np.ndarray,
    settle_n: int,
    n_avg: int,
    seed: int | None,
    clock: _Clock,
) -> MeasuredResponse:
    fs = plant.fs
    t = np.arange(n_per) / fs
    ms = multisine_samples(t, k * fs / n_per, np.ones(k.size), random_phases(k.size, seed))
    ms = amplitude * ms / np.abs(ms).max()
    lead = np.concatenate([_ramp(u_lo, u0, settle_n), np.full(settle_n, u0)])
    u = np.concatenate([lead, np.tile(u0 + ms, 1 + n_avg)])
    y = clock.run(plant, u, seed)[lead.size + n_per :]
    y = signal.detrend(y).reshape(n_avg, n_per)
    uf = np.fft.rfft(ms)[k]
    hp = np.fft.rfft(y, axis=1)[:, k] / uf[None, :]
    h = hp.mean(axis=0)
    sigma = np.sqrt(np.var(hp, axis=0, ddof=1) / n_avg)
    return MeasuredResponse(u0, amplitude, k * fs / n_per, h, sigma)


def _branch_slopes(
    plant: Plant, u_range: tuple[float, float], freq_hz: float, seed: int | None, clock: _Clock
) -> tuple[float, float, float]:
    """(2nd, 99th percentile, mean) slope dy/du (µm/V) along a slow full-range loop."""
    lo, hi = u_range
    n = round(plant.fs / freq_hz)
    t = np.arange(2 * n) / plant.fs
    u = lo + (hi - lo) * 0.5 * (1.0 - np.cos(2 * np.pi * freq_hz * t))
    y = clock.run(plant, u, seed)[-n:]
    u = u[-n:]
    step = max(1, n // 200)
    du, dy = u[step:] - u[:-step], y[step:] - y[:-step]
    ok = np.abs(du) > 0.004 * (hi - lo)
    slopes = dy[ok] / du[ok]
    return (
        float(np.percentile(slopes, 2)),
        float(np.percentile(slopes, 99)),
        float((y.max() - y.min()) / (hi - lo)),
    )


@dataclass(frozen=True)
class LoopIdentification:
    """Everything :func:`identify_loop` measured and fitted on a black-box plant.

    Attributes
    ----------
    step : StepEstimate
        The first look (gain, settling time, noise, ringing).
    responses : tuple of MeasuredResponse
        Small-signal responses, the middle operating point first.
    fits : tuple of LoopModelFit
        One fit per response (same order), the first is nominal.
    slope_range_um_per_v : tuple of float
        Smallest and largest slope the loop may see (µm/V): small-signal gains and branch
        slopes of a slow full-range loop.
    mean_slope_um_per_v : float
        Stroke over input range (µm/V).
    mode_shift : float
        Relative mode-frequency uncertainty the model set covers (±).
    plant_time_s : float
        Wall time spent running the plant (s).
    compute_time_s : float
        Wall time of everything else (s).
    n_samples : int
        Plant samples used.
    """

    step: StepEstimate
    responses: tuple[MeasuredResponse, ...]
    fits: tuple[LoopModelFit, ...]
    slope_range_um_per_v: tuple[float, float]
    mean_slope_um_per_v: float
    mode_shift: float
    plant_time_s: float
    compute_time_s: float
    n_samples: int

    @property
    def nominal(self) -> LoopModelFit:
        """The fit at the middle operating point."""
        return self.fits[0]

    def models(self) -> dict[str, control.StateSpace]:
        """Return the model set of the robust design, nominal first (labels say what they cover)."""
        nom = self.nominal
        k_lo, k_hi = self.slope_range_um_per_v
        out = {f"nominal {nom.order} at {self.responses[0].u0_v:.3g} V": nom.model()}
        for r, f in zip(self.responses[1:], self.fits[1:], strict=True):
            out[f"{f.order} at {r.u0_v:.3g} V"] = f.model()
        out[f"min slope ({k_lo:.3g} µm/V)"] = nom.model(k_lo)
        out[f"max slope ({k_hi:.3g} µm/V)"] = nom.model(k_hi)
        if nom.modes:
            for sign in (-1.0, 1.0):
                s = 1.0 + sign * self.mode_shift
                out[f"modes ×{s:.3f}"] = nom.model(mode_scale=s)
                out[f"modes ×{s:.3f}, max slope"] = nom.model(k_hi, mode_scale=s)
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "fits": [f.to_dict() for f in self.fits],
            "operating_points_v": [r.u0_v for r in self.responses],
            "amplitude_v": self.responses[0].amplitude_v,
            "line_spacing_hz": float(self.responses[0].f_hz[0]),
            "settling_s": self.step.settling_s,
            "noise_um": self.step.noise_um,
            "slope_range_um_per_v": list(self.slope_range_um_per_v),
            "mean_slope_um_per_v": self.mean_slope_um_per_v,
            "mode_shift": self.mode_shift,
            "plant_time_s": self.plant_time_s,
            "compute_time_s": self.compute_time_s,
            "n_samples": self.n_samples,
        }


def identify_loop(
    plant: Plant,
    *,
    seed: int | None = 0,
    n_avg: int = 3,
    max_period_samples: int = 2**15,
    min_mode_shift: float = 0.1,
) -> LoopIdentification:
    """Identify the loop models of a black-box plant, adapting the experiments to it.

    1. A small step (5 % of the input range) at mid-range sets the settling time (the record
       doubles until the response has settled), the gain, the noise and any ringing.
    2. The multisine period is four settling times (at least 0.05 s and 256 samples, at most
       ``max_period_samples``), so the line spacing resolves the slowest dynamics; the lines
       are log-spaced up to 0.45·fs plus dense lines around a ringing; the amplitude is 3 %
       of the input range, raised (up to 10 %) until the response is 100× the noise.
    3. At 25, 50 and 75 % of the input range the plant is ramped to the operating point,
       held two settling times, driven one period to let transients decay and ``n_avg``
       periods more; the record is detrended (drift) before the DFT and the period-to-period
       spread gives each line's uncertainty.
    4. Each response is fitted by :func:`fit_loop_model` (the order is chosen at the middle
       point and kept at the others); a slow full-range loop gives the branch slopes.
    5. The model set (:meth:`LoopIdentification.models`) spans the smallest and largest
       slope (small-signal gains and branch slopes) and the mode shift below.

    Parameters
    ----------
    plant : Plant
        Any Plant (input range from ``u_range_v``, default 0–10 V).
    seed : int, optional
        Seed of the noise and the multisine phases.
    n_avg : int, default 3
        Analysed periods per response (>= 2).
    max_period_samples : int, default 32768
        Longest multisine period and step hold (samples).

    min_mode_shift : float, default 0.1
        Smallest relative mode shift the model set covers (±): a mode moves with load,
        temperature and operating point by more than a clean measurement's uncertainty; the
        shift is three standard deviations of the fitted mode frequency or the spread over
        the operating points when larger (at most 0.3).

    Returns
    -------
    LoopIdentification
        Measurements, fits and the model set (:meth:`LoopIdentification.models`).

    Raises
    ------
    RuntimeError
        If the slope along the slow loop changes sign (no fixed-sign linear model).
    """
    t_start = time.perf_counter()
    clock = _Clock()
    lo, hi = input_range_v(plant)
    span = hi - lo
    fs = plant.fs
    mid = lo + 0.5 * span
    step = _step_estimate(plant, lo, mid, 0.05 * span, seed, clock, max_period_samples)
    n_per = int(np.clip(round(4.0 * step.settling_s * fs), max(256, round(0.05 * fs)),
                        max_period_samples))  # fmt: skip
    k = _lines(n_per, fs, step.ring_hz)
    amp = 0.03 * span
    gain = max(abs(step.gain_um_per_v), 1e-12)
    if gain * amp < 100.0 * step.noise_um:
        amp = min(0.1 * span, 100.0 * step.noise_um / gain)
    settle_n = max(round(2.0 * step.settling_s * fs), n_per // 4)
    responses = [
        _multisine_response(plant, lo, u0, amp, n_per, k, settle_n, n_avg, seed, clock)
        for u0 in (mid, lo + 0.25 * span, lo + 0.75 * span)
    ]
    nominal = fit_loop_model(responses[0].f_hz, responses[0].response, fs,
                             sigma=responses[0].sigma)  # fmt: skip
    fits = [nominal]
    for r in responses[1:]:
        fits.append(fit_loop_model(r.f_hz, r.response, fs, sigma=r.sigma, orders=[nominal.order]))
    f_qs = min(1.0, 0.05 / step.settling_s, 0.02 * fs)
    s_lo, s_hi, mean_slope = _branch_slopes(plant, (lo, hi), f_qs, seed, clock)
    if s_lo <= 0.0:
        raise RuntimeError(
            f"no linear model explains this plant: its slope dy/du along a slow full-range "
            f"loop ranges from {s_lo:.3g} to {s_hi:.3g} µm/V (it changes sign); a loop "
            "designed for a fixed gain would not be robust"
        )
    gains = [f.gain_um_per_v for f in fits]
    k_range = (min(min(gains), s_lo), max(max(gains), s_hi))
    shift = 0.0
    if nominal.modes:
        f0 = nominal.modes[0][0]
        spread = max(abs(f.modes[0][0] / f0 - 1.0) for f in fits)
        shift = float(np.clip(max(3.0 * max(nominal.mode_rel_std), spread), min_mode_shift, 0.3))
    total = time.perf_counter() - t_start
    return LoopIdentification(
        step=step,
        responses=tuple(responses),
        fits=tuple(fits),
        slope_range_um_per_v=k_range,
        mean_slope_um_per_v=mean_slope,
        mode_shift=shift,
        plant_time_s=clock.plant_s,
        compute_time_s=total - clock.plant_s,
        n_samples=clock.samples,
    )
