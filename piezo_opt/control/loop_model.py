"""Loop models of a black-box plant: the model orders and their fit to a measured response.

:func:`fit_loop_model` chooses the order the data ask for among :data:`LOOP_MODEL_ORDERS`
(gain + delay, first-order lag, modes, with or without direct feed-through), fits it by
multi-start nonlinear least squares weighted by each line's uncertainty, validates the
choice on held-out lines and reports parameters that ended on a bound
(docs/design.md §3). :class:`LoopModelFit` evaluates the fitted model as a frequency
response and as the discrete state-space loop model of the feedback design.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import control
import numpy as np
from scipy.optimize import least_squares

__all__ = ["LOOP_MODEL_ORDERS", "LoopModelFit", "fit_loop_model"]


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
        Measured ``y/u`` with ``y`` after the sample (µm/V), as
        :func:`~piezo_opt.control.frf.measure_response` returns it.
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
