"""Frequency responses measured on a plant: the experiment and the one estimator behind it.

Every frequency response in the tool comes from :func:`periodic_response`, the estimator of a
periodic excitation's response (docs/design.md §3):

1. only whole periods after the transient are analysed (the caller drops the lead-in and at
   least one period);
2. slow drift is removed without touching the periodic part: a straight line through the
   per-period means (creep, thermal drift) is subtracted from input and output;
3. each period's DFT gives one estimate ``Y_p/U_p`` per excited line; their mean is the
   response, their spread its standard deviation ``sigma`` and the coherence
   ``|Σ Y_p U_p*|² / (Σ|U_p|² Σ|Y_p|²)`` says how much of the output the input explains.

:func:`measure_response` runs that experiment on a Plant (ramp to the operating point, hold,
one discarded period, ``n_avg`` analysed ones); :func:`step_estimate` is the first look that
sizes it (settling time, gain, noise, ringing) and :func:`multisine_lines` places its lines.
A record without a period (e.g. a user's recorded chirp) goes through
:func:`record_response`, which uses :func:`periodic_response` when a period is given and a
Welch H1 estimate with the same drift removal and a coherence test otherwise.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import signal

from piezo_opt.plant.protocol import Plant, open_loop
from piezo_opt.signals.excitation import multisine_samples, random_phases

__all__ = [
    "MeasuredResponse",
    "PlantClock",
    "StepEstimate",
    "measure_response",
    "multisine_lines",
    "periodic_response",
    "ramp",
    "record_response",
    "resonance_hz",
    "step_estimate",
]


class PlantClock:
    """Runs a plant open loop and adds up the wall time spent inside it (s)."""

    def __init__(self) -> None:
        self.plant_s = 0.0
        self.samples = 0

    def run(self, plant: Plant, u: np.ndarray, seed: int | None) -> np.ndarray:
        """Apply ``u`` (V) open loop from a reset; return the measured positions (µm)."""
        t0 = time.perf_counter()
        y = open_loop(plant, u, seed=seed)
        self.plant_s += time.perf_counter() - t0
        self.samples += u.size
        return y


def ramp(lo: float, hi: float, n: int) -> np.ndarray:
    """Raised-cosine move from ``lo`` to ``hi`` (V) in ``n`` samples (no step to ring)."""
    return lo + (hi - lo) * 0.5 * (1.0 - np.cos(np.pi * np.arange(n) / max(n, 1)))


@dataclass(frozen=True)
class MeasuredResponse:
    """A small-signal frequency response measured with a periodic excitation.

    Attributes
    ----------
    u0_v, amplitude_v : float
        Operating point and peak amplitude (V); NaN when estimated from a given record.
    f_hz : numpy.ndarray
        Excited lines (Hz).
    response : numpy.ndarray of complex
        Mean ``y/u`` over the analysed periods (µm/V), y after the sample.
    sigma : numpy.ndarray
        Standard deviation of that mean (µm/V), from the period-to-period spread.
    coherence : numpy.ndarray
        Coherence of output and input at each line (0–1).
    """

    u0_v: float
    amplitude_v: float
    f_hz: np.ndarray
    response: np.ndarray
    sigma: np.ndarray
    coherence: np.ndarray


def _drift_removed(x: np.ndarray, n_per: int, p: int) -> np.ndarray:
    """Periods of ``x`` (``n_per × p``) minus the straight line through the period means."""
    xs = x[: n_per * p].reshape(n_per, p)
    means = xs.mean(axis=1)
    if n_per >= 2:
        slope = np.polyfit(np.arange(n_per), means, 1)[0] / p
    else:
        slope = 0.0
    t = np.arange(n_per * p).reshape(n_per, p) - 0.5 * (n_per * p - 1)
    return xs - means.mean() - slope * t


def periodic_response(
    u: Any,
    y: Any,
    fs_hz: float,
    period_samples: int,
    *,
    lines: np.ndarray | None = None,
    min_line_fraction: float = 0.01,
) -> MeasuredResponse:
    """Frequency response ``Y/U`` of whole periods of a periodic excitation (module notes).

    Parameters
    ----------
    u, y : array_like
        Input (V) and output (µm) records of equal length, starting after the transient;
        only whole periods are used.
    fs_hz : float
        Sample rate (Hz).
    period_samples : int
        Period of the excitation (samples).
    lines : numpy.ndarray of int, optional
        DFT bins (of one period) to evaluate; default those whose input amplitude is at
        least ``min_line_fraction`` of the largest.
    min_line_fraction : float, default 0.01
        Threshold of the default line selection.

    Returns
    -------
    MeasuredResponse
        Lines, mean response, its standard deviation and the coherence.

    Raises
    ------
    ValueError
        If the records differ in shape or hold less than one period.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise ValueError(f"u and y must be 1-D of equal length, got {u.shape} and {y.shape}")
    p = int(period_samples)
    n_per = u.size // p
    if p < 4 or n_per < 1:
        raise ValueError(f"the record has {u.size} samples, fewer than one period ({p})")
    uf = np.fft.rfft(_drift_removed(u, n_per, p), axis=1)
    yf = np.fft.rfft(_drift_removed(y, n_per, p), axis=1)
    if lines is None:
        mag = np.abs(uf).mean(axis=0)
        mag[0] = 0.0
        k = np.nonzero(mag >= min_line_fraction * mag.max())[0]
    else:
        k = np.asarray(lines, dtype=int)
        if k.size and (k.min() < 1 or k.max() > p // 2):
            raise ValueError(f"lines must be DFT bins 1..{p // 2} of one period")
    uk, yk = uf[:, k], yf[:, k]
    hp = yk / uk
    h = hp.mean(axis=0)
    sigma = np.sqrt(np.var(hp, axis=0, ddof=1) / n_per) if n_per >= 2 else np.zeros(k.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        coh = np.abs(np.sum(yk * np.conj(uk), axis=0)) ** 2 / (
            np.sum(np.abs(uk) ** 2, axis=0) * np.sum(np.abs(yk) ** 2, axis=0)
        )
    coh = np.nan_to_num(coh, nan=0.0)
    return MeasuredResponse(math.nan, math.nan, k * fs_hz / p, h, sigma, coh)


def record_response(
    u: Any,
    y: Any,
    fs_hz: float,
    *,
    period_samples: int | None = None,
    nperseg: int | None = None,
    min_coherence: float = 0.9,
    f_range_hz: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Frequency response ``Y/U`` of a given record at its well-excited frequencies.

    Parameters
    ----------
    u, y : array_like
        Input and output records (same length), transients already removed.
    fs_hz : float
        Sample rate (Hz).
    period_samples : int, optional
        Period of a periodic excitation: :func:`periodic_response` at the lines whose input
        amplitude exceeds 1 % of the largest.
    nperseg : int, optional
        Without a period: segment length of the Welch H1 estimate (default
        ``min(N/8, fs/5)`` samples, Hann window, linear drift removed); frequencies with
        coherence ``≥ min_coherence`` and input power above 1e-6 of its peak are kept.
    min_coherence : float, default 0.9
        Coherence threshold of the Welch estimate (a periodic record keeps every excited
        line; its coherence is in :func:`periodic_response`'s result).
    f_range_hz : tuple of float, optional
        Keep only frequencies in this range (Hz); default all above 0 Hz.

    Returns
    -------
    f_hz : numpy.ndarray
        Frequencies (Hz).
    frf : numpy.ndarray
        Complex response ``Y/U``.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise ValueError(f"u and y must be 1-D of equal length, got {u.shape} and {y.shape}")
    if period_samples is not None:
        r = periodic_response(u, y, fs_hz, period_samples)
        f, frf = r.f_hz, r.response
    else:
        seg = int(nperseg) if nperseg is not None else int(min(u.size // 8, fs_hz / 5))
        seg = max(seg, 16)
        ud = signal.detrend(u, type="linear")
        yd = signal.detrend(y, type="linear")
        f, pxy = signal.csd(ud, yd, fs=fs_hz, nperseg=seg)
        _, pxx = signal.welch(ud, fs=fs_hz, nperseg=seg)
        _, coh = signal.coherence(ud, yd, fs=fs_hz, nperseg=seg)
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


def step_estimate(
    plant: Plant,
    u_lo: float,
    u0: float,
    du: float,
    *,
    seed: int | None = 0,
    clock: PlantClock | None = None,
    max_hold_samples: int = 2**15,
) -> StepEstimate:
    """Step ``du`` (V) at ``u0`` after a ramp from ``u_lo``; the hold doubles until settled.

    The response is taken relative to the drift of the hold before the step (a straight
    line through its second half, continued); the noise comes from sample-to-sample
    differences; a ringing is a spectral peak of the settling tail 3× above its lowest line.
    """
    clock = PlantClock() if clock is None else clock
    fs = plant.fs
    hold = max(0.05, 200.0 / fs)
    for _ in range(16):
        n = round(hold * fs)
        u = np.concatenate([ramp(u_lo, u0, n // 2), np.full(n, u0), np.full(n, u0 + du)])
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


def multisine_lines(
    n_per: int, fs: float, ring_hz: float | None = None, n_lines: int = 120
) -> np.ndarray:
    """DFT bins of a multisine: log-spaced up to 0.45·fs, plus dense bins ±15 % of a ringing."""
    df = fs / n_per
    k_max = int(0.45 * fs / df)
    k = set(np.unique(np.round(np.geomspace(1, k_max, n_lines)).astype(int)).tolist())
    if ring_hz is not None:
        lo, hi = int(0.85 * ring_hz / df), int(1.15 * ring_hz / df) + 1
        k.update(range(max(lo, 1), min(hi, k_max) + 1, max(1, (hi - lo) // 40)))
    return np.array(sorted(k))


def measure_response(
    plant: Plant,
    u0_v: float,
    amplitude_v: float,
    period_samples: int,
    lines: np.ndarray,
    *,
    u_start_v: float | None = None,
    settle_samples: int | None = None,
    n_avg: int = 3,
    n_skip: int = 1,
    seed: int | None = 0,
    clock: PlantClock | None = None,
) -> MeasuredResponse:
    """Measure the small-signal response of a plant around ``u0_v`` with a random-phase multisine.

    The input ramps from ``u_start_v`` to ``u0_v`` and holds there (``settle_samples`` each),
    then repeats one period of the multisine (unit line amplitudes, random phases from
    ``seed``, scaled to peak ``amplitude_v``) ``n_skip + n_avg`` times; the first
    ``n_skip`` periods are discarded (transients) and the rest analysed by
    :func:`periodic_response` (drift removed, per-line spread and coherence).

    Parameters
    ----------
    plant : Plant
        The plant.
    u0_v, amplitude_v : float
        Operating point and peak amplitude (V).
    period_samples : int
        Multisine period (samples); the line spacing is ``fs/period_samples`` (Hz).
    lines : numpy.ndarray of int
        Excited DFT bins (1 … period/2), e.g. :func:`multisine_lines`.
    u_start_v : float, optional
        Input the ramp starts from (V); default ``u0_v`` (no ramp).
    settle_samples : int, optional
        Length of the ramp and of the hold (samples); default a quarter period.
    n_avg : int, default 3
        Analysed periods (>= 2 for ``sigma``).
    n_skip : int, default 1
        Periods discarded before them (>= 1).
    seed : int, optional
        Seed of the phases and the plant's noise.
    clock : PlantClock, optional
        Adds the plant's run time to this clock.

    Returns
    -------
    MeasuredResponse
        The response at the excited lines (µm/V), y after the sample.
    """
    if n_avg < 1 or n_skip < 1:
        raise ValueError(f"n_avg and n_skip must be >= 1, got {n_avg} and {n_skip}")
    clock = PlantClock() if clock is None else clock
    fs = plant.fs
    p = int(period_samples)
    k = np.asarray(lines, dtype=int)
    if k.size == 0 or k.min() < 1 or k.max() >= p // 2:
        raise ValueError("the excited lines must lie between 0 Hz and the Nyquist frequency")
    settle_n = p // 4 if settle_samples is None else int(settle_samples)
    start = u0_v if u_start_v is None else u_start_v
    t = np.arange(p) / fs
    ms = multisine_samples(t, k * fs / p, np.ones(k.size), random_phases(k.size, seed))
    ms = amplitude_v * ms / np.abs(ms).max()
    lead = np.concatenate([ramp(start, u0_v, settle_n), np.full(settle_n, u0_v)])
    u = np.concatenate([lead, np.tile(u0_v + ms, n_skip + n_avg)])
    y = clock.run(plant, u, seed)
    first = lead.size + n_skip * p
    r = periodic_response(u[first:], y[first:], fs, p, lines=k)
    return MeasuredResponse(u0_v, amplitude_v, r.f_hz, r.response, r.sigma, r.coherence)
