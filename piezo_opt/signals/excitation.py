"""Excitation signals: multisines (the one builder of tone sums) and chirps.

:func:`multisine_samples` is the sum of sines every multisine of the package is built from:
the input signals of the identification experiments (V) and, through :func:`multisine`, the
multisine reference trajectories (µm, with analytic derivatives).  :func:`random_phases`
draws the tone phases of a random-phase multisine.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from numpy.typing import ArrayLike, NDArray

from piezo_opt.signals.checks import (
    MIN_DEFAULT_DURATION_S,
    check_frequency,
    check_fs,
    check_in_stroke,
    check_nonnegative,
    check_stroke,
    finite_float,
    periodic_length,
    samples_from_duration,
    time_axis,
)
from piezo_opt.signals.trajectories import DEFAULT_FS_HZ, DEFAULT_STROKE_UM, Trajectory

__all__ = [
    "chirp",
    "multisine",
    "multisine_samples",
    "random_phases",
]


def random_phases(n_tones: int, seed: int | None) -> NDArray[np.float64]:
    """Draw ``n_tones`` phases uniformly from [0, 2π) (rad) with ``default_rng(seed)``."""
    return np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, size=n_tones)


def _tone_sums(
    t: NDArray[np.float64],
    freqs_hz: NDArray[np.float64],
    amplitudes: NDArray[np.float64],
    phases_rad: NDArray[np.float64],
    n_derivatives: int,
) -> list[NDArray[np.float64]]:
    """Sum ``A_i sin(2π f_i t + φ_i)`` and its first ``n_derivatives`` (<= 3) time derivatives.

    The tones are added one after the other, in the given order, starting from zeros.
    """
    sums = [np.zeros(t.size) for _ in range(n_derivatives + 1)]
    for f, amp, phi in zip(freqs_hz, amplitudes, phases_rad, strict=True):
        w = 2.0 * math.pi * float(f)
        theta = w * t + phi
        s = np.sin(theta)
        sums[0] += amp * s
        if n_derivatives == 0:
            continue
        c = np.cos(theta)
        sums[1] += (amp * w) * c
        if n_derivatives >= 2:
            sums[2] -= (amp * w**2) * s
        if n_derivatives >= 3:
            sums[3] -= (amp * w**3) * c
    return sums


def multisine_samples(
    t_s: ArrayLike,
    freqs_hz: ArrayLike,
    amplitudes: ArrayLike,
    phases_rad: ArrayLike,
    *,
    offset: float = 0.0,
) -> NDArray[np.float64]:
    """Sample the multisine ``offset + Σ A_i sin(2π f_i t + φ_i)`` at the times ``t_s``.

    The raw-array form of :func:`multisine` for input signals: no stroke, Nyquist or
    periodicity checks; the result has the unit of ``amplitudes`` and ``offset`` (V for an
    excitation input).  The tones are summed in the given order and the offset is added last.

    Parameters
    ----------
    t_s : array_like
        Sample times (s), 1-D.
    freqs_hz : array_like
        Tone frequencies (Hz), 1-D.
    amplitudes : array_like
        Tone amplitudes (e.g. V), same length as ``freqs_hz``.
    phases_rad : array_like
        Tone phases (rad), same length as ``freqs_hz``.
    offset : float, default 0.0
        Constant added to the tone sum (same unit as ``amplitudes``).

    Returns
    -------
    numpy.ndarray
        The samples, shape of ``t_s``.

    Raises
    ------
    ValueError
        If ``t_s`` is not 1-D or the tone arrays differ in length.

    """
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"t_s must be 1-D, got shape {t.shape}")
    freqs = np.array(freqs_hz, dtype=np.float64, ndmin=1)
    amps = np.array(amplitudes, dtype=np.float64, ndmin=1)
    phases = np.array(phases_rad, dtype=np.float64, ndmin=1)
    if not (freqs.ndim == 1 and amps.shape == freqs.shape and phases.shape == freqs.shape):
        raise ValueError(
            f"freqs_hz, amplitudes and phases_rad must be 1-D of one length, got shapes "
            f"{freqs.shape}, {amps.shape} and {phases.shape}"
        )
    return offset + _tone_sums(t, freqs, amps, phases, 0)[0]


def _schroeder_phases(freqs_hz: NDArray[np.float64], amps: NDArray[np.float64]) -> NDArray:
    """Schroeder low-crest-factor phases (rad), assigned in ascending frequency order.

    ``φ_k = -2π Σ_{l<k} (k - l) p_l`` with ``p_l = A_l² / Σ A²`` the relative
    power of tone l (equal powers if all amplitudes are zero); for equal
    amplitudes this is the classic ``φ_k = -π k (k - 1) / M``, ``k = 1..M``.
    """
    order = np.argsort(freqs_hz, kind="stable")
    power = amps[order] ** 2
    total = float(np.sum(power))
    p = power / total if total > 0.0 else np.full(power.size, 1.0 / power.size)
    phi_sorted = np.array(
        [-2.0 * math.pi * np.sum((k - np.arange(k)) * p[:k]) for k in range(p.size)]
    )
    phases = np.empty_like(phi_sorted)
    phases[order] = np.mod(phi_sorted, 2.0 * math.pi)
    return phases


def _common_period(
    freqs_hz: NDArray[np.float64], rtol: float = 1e-9, max_denominator: int = 10_000
) -> float | None:
    """Return ``1 / gcd(freqs)`` (s) if all frequencies are rational multiples of a base.

    Each frequency is approximated by a fraction with denominator at most
    ``max_denominator``; if every approximation is within ``rtol`` (relative)
    the frequencies are integer multiples of ``gcd`` of these fractions and the
    period is its inverse.  Otherwise ``None``.
    """
    fracs = []
    for f in freqs_hz:
        fr = Fraction(float(f)).limit_denominator(max_denominator)
        if fr <= 0 or abs(float(fr) - float(f)) > rtol * float(f):
            return None
        fracs.append(fr)
    denom = math.lcm(*(fr.denominator for fr in fracs))
    numer = math.gcd(*(int(fr * denom) for fr in fracs))
    return float(Fraction(denom, numer))


def multisine(
    freqs_hz: ArrayLike,
    amplitudes_um: ArrayLike,
    *,
    offset_um: float = 50.0,
    phases_rad: ArrayLike | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
    fs_hz: float = DEFAULT_FS_HZ,
    stroke_um: tuple[float, float] = DEFAULT_STROKE_UM,
) -> Trajectory:
    """Build the multisine ``r = offset + Σ A_i sin(2π f_i t + φ_i)`` (µm, s, Hz).

    Derivatives are analytic sums of the tone derivatives; r is
    :func:`multisine_samples` of the same tones.

    Phases: ``phases_rad`` if given; otherwise, if ``seed`` is given, phases
    drawn uniformly from [0, 2π) with ``numpy.random.default_rng(seed)``;
    otherwise deterministic Schroeder phases ``φ_k = -2π Σ_{l<k} (k-l) p_l``
    (tones in ascending frequency, ``p_l`` the relative power of tone l),
    which keep the crest factor low.

    Periodicity: if every frequency is within a relative 1e-9 of a fraction
    with denominator <= 10000, the tones are integer multiples of the gcd
    ``f_0`` of these fractions and ``period_s = 1 / f_0``; otherwise the
    signal is treated as non-periodic (``period_s = None``).

    Parameters
    ----------
    freqs_hz : array_like
        Tone frequencies (Hz), 1-D, non-empty, each in ``(0, fs_hz/2)``.
    amplitudes_um : array_like
        Tone amplitudes (µm), non-negative, same length as ``freqs_hz``.
    offset_um : float, optional
        Mean displacement (µm).
    phases_rad : array_like, optional
        Tone phases (rad), same length as ``freqs_hz``; exclusive with ``seed``.
    seed : int, optional
        Seed for random phases.
    duration_s : float, optional
        Length (s): ``round(duration_s * fs_hz)`` samples.  Default: for a
        periodic multisine the smallest whole number of periods (at least 2)
        covering 0.1 s; otherwise ``max(0.1 s, 10 / min(freqs_hz))``.
    fs_hz : float, optional
        Sampling frequency (Hz); samples at ``t = arange(N) / fs_hz``.
    stroke_um : tuple of float, optional
        Admissible displacement range ``(low, high)`` (µm); checked against
        the sampled minimum and maximum of r.

    Returns
    -------
    Trajectory
        Multisine trajectory.

    Raises
    ------
    ValueError
        On non-finite or mis-shaped arguments, ``fs_hz <= 0``, a frequency
        outside ``(0, fs_hz/2)`` (Nyquist), negative amplitudes, both
        ``phases_rad`` and ``seed`` given, sampled r out of stroke, or fewer
        than 2 samples.

    """
    fs = check_fs(fs_hz)
    freqs = np.array(freqs_hz, dtype=np.float64, ndmin=1)
    amps = np.array(amplitudes_um, dtype=np.float64, ndmin=1)
    if freqs.ndim != 1 or freqs.size == 0:
        raise ValueError(f"freqs_hz must be a non-empty 1-D sequence, got shape {freqs.shape}")
    if amps.shape != freqs.shape:
        raise ValueError(
            f"amplitudes_um has shape {amps.shape} but freqs_hz has shape {freqs.shape}"
        )
    for i, f in enumerate(freqs):
        check_frequency(f"freqs_hz[{i}]", float(f), fs)
    for i, amp in enumerate(amps):
        check_nonnegative(f"amplitudes_um[{i}]", float(amp))
    offset = finite_float("offset_um", offset_um)
    stroke = check_stroke(stroke_um)

    if phases_rad is not None:
        if seed is not None:
            raise ValueError("give either phases_rad or seed, not both")
        phases = np.array(phases_rad, dtype=np.float64, ndmin=1)
        if phases.shape != freqs.shape:
            raise ValueError(
                f"phases_rad has shape {phases.shape} but freqs_hz has shape {freqs.shape}"
            )
        if not np.all(np.isfinite(phases)):
            raise ValueError("phases_rad must be finite")
    elif seed is not None:
        phases = random_phases(freqs.size, seed)
    else:
        phases = _schroeder_phases(freqs, amps)

    period = _common_period(freqs)
    if duration_s is not None:
        n = samples_from_duration(duration_s, fs)
    elif period is not None:
        n = periodic_length(period, None, None, fs)
    else:
        n = samples_from_duration(max(MIN_DEFAULT_DURATION_S, 10.0 / float(freqs.min())), fs)

    t = time_axis(n, fs)
    tones, v, a, jerk = _tone_sums(t, freqs, amps, phases, 3)
    r = offset + tones
    check_in_stroke("multisine reference", float(r.min()), float(r.max()), stroke)
    return Trajectory(
        t=t,
        r=r,
        v=v,
        a=a,
        jerk=jerk,
        fs_hz=fs,
        name=f"multisine {freqs.size} tones",
        period_s=period,
    )


def chirp(
    f0_hz: float,
    f1_hz: float,
    duration_s: float,
    *,
    offset_um: float = 50.0,
    amplitude_um: float = 40.0,
    method: str = "linear",
    fs_hz: float = DEFAULT_FS_HZ,
    stroke_um: tuple[float, float] = DEFAULT_STROKE_UM,
) -> Trajectory:
    """Build the swept sine ``r = offset - amplitude cos φ(t)`` (µm, s, Hz).

    With sweep time ``T = duration_s`` the phase is

    * ``'linear'``: ``φ = 2π (f0 t + (f1 - f0) t² / (2T))``, instantaneous
      frequency ``f0 + (f1 - f0) t / T``;
    * ``'logarithmic'``: ``φ = 2π f0 T (k^{t/T} - 1) / ln k`` with
      ``k = f1 / f0``, instantaneous frequency ``f0 k^{t/T}`` (evaluated as
      ``2π f0 expm1(λt) / λ``, ``λ = ln k / T``, which tends to ``2π f0 t``
      when ``f1 = f0``).

    φ(0) = 0, so r starts at rest at the bottom ``offset - amplitude``; the
    instantaneous frequency reaches f1 at ``t = T`` (the last sample is at
    ``T - dt``).  Derivatives follow from the chain rule:
    ``v = A φ' sin φ``, ``a = A (φ'² cos φ + φ'' sin φ)``,
    ``jerk = A (-φ'³ sin φ + 3 φ' φ'' cos φ + φ''' sin φ)``.

    Parameters
    ----------
    f0_hz : float
        Start frequency (Hz), in ``(0, fs_hz/2)``.
    f1_hz : float
        End frequency (Hz), in ``(0, fs_hz/2)``; may be below ``f0_hz``.
    duration_s : float
        Sweep time T (s); ``round(T * fs_hz)`` samples.
    offset_um : float, optional
        Mean displacement (µm).
    amplitude_um : float, optional
        Amplitude A (µm), non-negative.
    method : {'linear', 'logarithmic'}, optional
        Frequency sweep law.
    fs_hz : float, optional
        Sampling frequency (Hz); samples at ``t = arange(N) / fs_hz``.
    stroke_um : tuple of float, optional
        Admissible displacement range ``(low, high)`` (µm).

    Returns
    -------
    Trajectory
        Non-periodic trajectory (``period_s = None``).

    Raises
    ------
    ValueError
        On non-finite arguments, ``fs_hz <= 0``, a frequency outside
        ``(0, fs_hz/2)`` (Nyquist), an unknown ``method``, ``offset ±
        amplitude`` out of stroke, or fewer than 2 samples.

    """
    fs = check_fs(fs_hz)
    f0 = check_frequency("f0_hz", f0_hz, fs)
    f1 = check_frequency("f1_hz", f1_hz, fs)
    n = samples_from_duration(duration_s, fs)
    sweep = float(duration_s)
    offset = finite_float("offset_um", offset_um)
    amp = check_nonnegative("amplitude_um", amplitude_um)
    if method not in ("linear", "logarithmic"):
        raise ValueError(f"method must be 'linear' or 'logarithmic', got {method!r}")
    stroke = check_stroke(stroke_um)
    check_in_stroke("chirp reference", offset - amp, offset + amp, stroke)

    t = time_axis(n, fs)
    two_pi = 2.0 * math.pi
    if method == "linear":
        rate = (f1 - f0) / sweep  # Hz/s
        phi = two_pi * (f0 * t + 0.5 * rate * t**2)
        dphi = two_pi * (f0 + rate * t)
        ddphi = np.full(n, two_pi * rate)
        dddphi = np.zeros(n)
    else:
        lam = math.log(f1 / f0) / sweep  # 1/s
        growth = np.exp(lam * t)  # k^{t/T}
        phi = two_pi * f0 * (np.expm1(lam * t) / lam if lam != 0.0 else t)
        dphi = two_pi * f0 * growth
        ddphi = dphi * lam
        dddphi = ddphi * lam
    c = np.cos(phi)
    s = np.sin(phi)
    return Trajectory(
        t=t,
        r=offset - amp * c,
        v=amp * dphi * s,
        a=amp * (dphi**2 * c + ddphi * s),
        jerk=amp * (-(dphi**3) * s + 3.0 * dphi * ddphi * c + dddphi * s),
        fs_hz=fs,
        name=f"chirp {method} {f0:g}-{f1:g} Hz",
        period_s=None,
    )
