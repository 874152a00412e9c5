"""Reference trajectories for the piezoelectric positioning stage.

Every trajectory is a uniformly sampled :class:`Trajectory` carrying the
reference displacement together with its first three time derivatives, which
are the input features of the RBF feedforward controller.

Units everywhere: displacement in µm, time in s, frequency in Hz (so velocity
in µm/s, acceleration in µm/s², jerk in µm/s³).  The analytic constructors
(:func:`sine`, :func:`polynomial`, :func:`~piezo_opt.signals.raster_scan.raster`,
:func:`~piezo_opt.signals.excitation.multisine`, :func:`~piezo_opt.signals.excitation.chirp`)
compute the derivatives in closed form; only :func:`from_samples` uses finite differences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from piezo_opt.sampling import JITTER_RTOL, SampleClock
from piezo_opt.signals.checks import (
    check_frequency,
    check_fs,
    check_in_stroke,
    check_nonnegative,
    check_stroke,
    finite_float,
    periodic_length,
    time_axis,
)
from piezo_opt.validation import positive_int

__all__ = [
    "DEFAULT_FS_HZ",
    "DEFAULT_STROKE_UM",
    "Trajectory",
    "from_samples",
    "polynomial",
    "s_curve",
    "sine",
    "supercycle",
    "supercycle_periods",
]


#: Default sampling frequency of the constructors (Hz).
DEFAULT_FS_HZ: float = 20_000.0


#: Default admissible displacement range of the stage, ``(low, high)`` (µm).
DEFAULT_STROKE_UM: tuple[float, float] = (0.0, 100.0)


#: Relative tolerance on the sample spacing of ``Trajectory.t``.
_DT_RTOL = 1e-9


_ARRAY_FIELDS = ("t", "r", "v", "a", "jerk")


# --------------------------------------------------------------------------------------
# Trajectory container
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Trajectory:
    """Uniformly sampled reference trajectory with analytic derivatives (µm, s, Hz).

    All arrays are copied to read-only 1-D float64 arrays on construction.
    Equality and hashing are by identity (``eq=False``), because element-wise
    array comparison has no single truth value.

    Parameters
    ----------
    t : array_like
        Sample times (s), strictly increasing and uniformly spaced at
        ``1 / fs_hz``.
    r : array_like
        Reference displacement (µm).
    v : array_like
        Reference velocity (µm/s).
    a : array_like
        Reference acceleration (µm/s²).
    jerk : array_like
        Reference jerk (µm/s³).
    fs_hz : float
        Sampling frequency (Hz), finite and positive.
    name : str
        Human-readable label.
    period_s : float or None
        Repetition period (s) if the trajectory is periodic, else ``None``.

    Raises
    ------
    ValueError
        If an array is not 1-D, has a different length than ``t``, contains
        NaN or inf, or has fewer than 2 samples; if ``t`` is not strictly
        increasing or not uniformly spaced at ``1 / fs_hz`` (relative tolerance
        1e-9 of the step, plus the rounding error of the time values); or if
        ``fs_hz`` / ``period_s`` are not finite and positive.

    """

    t: NDArray[np.float64]
    r: NDArray[np.float64]
    v: NDArray[np.float64]
    a: NDArray[np.float64]
    jerk: NDArray[np.float64]
    fs_hz: float
    name: str
    period_s: float | None = None

    def __post_init__(self) -> None:
        fs = finite_float("fs_hz", self.fs_hz)
        if fs <= 0.0:
            raise ValueError(f"fs_hz must be positive, got {fs!r}")
        object.__setattr__(self, "fs_hz", fs)
        if not isinstance(self.name, str):
            raise ValueError(f"name must be a str, got {type(self.name).__name__}")
        if self.period_s is not None:
            period = finite_float("period_s", self.period_s)
            if period <= 0.0:
                raise ValueError(f"period_s must be positive or None, got {period!r}")
            object.__setattr__(self, "period_s", period)

        n_ref: int | None = None
        for field in _ARRAY_FIELDS:
            try:
                arr = np.array(getattr(self, field), dtype=np.float64, copy=True)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{field} cannot be converted to a float64 array: {exc}") from exc
            if arr.ndim != 1:
                raise ValueError(f"{field} must be 1-D, got shape {arr.shape}")
            if n_ref is None:
                n_ref = arr.size
                if n_ref < 2:
                    raise ValueError(f"{field} must have at least 2 samples, got {n_ref}")
            elif arr.size != n_ref:
                raise ValueError(f"{field} has length {arr.size} but t has length {n_ref}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{field} contains NaN or inf")
            arr.setflags(write=False)
            object.__setattr__(self, field, arr)

        dt = np.diff(self.t)
        if np.any(dt <= 0.0):
            k = int(np.argmax(dt <= 0.0))
            raise ValueError(
                f"t must be strictly increasing; "
                f"t[{k + 1}]={self.t[k + 1]!r} <= t[{k}]={self.t[k]!r}"
            )
        step = 1.0 / fs
        # 1e-9 relative to the step, plus the unavoidable rounding of the time values.
        tol = _DT_RTOL * step + 4.0 * np.finfo(np.float64).eps * float(np.max(np.abs(self.t)))
        err = np.abs(dt - step)
        if np.any(err > tol):
            k = int(np.argmax(err))
            raise ValueError(
                f"t must be uniformly spaced at 1/fs_hz = {step!r} s; "
                f"t[{k + 1}] - t[{k}] = {dt[k]!r} s (fs_hz={fs!r})"
            )

    @property
    def n_samples(self) -> int:
        """Number of samples N (dimensionless)."""
        return int(self.t.size)

    @property
    def dt_s(self) -> float:
        """Sample period ``1 / fs_hz`` (s)."""
        return 1.0 / self.fs_hz

    @property
    def duration_s(self) -> float:
        """Covered duration ``N / fs_hz = t[-1] - t[0] + dt`` (s).

        For a periodic constructor called with ``n_periods`` this equals
        ``n_periods * period_s`` (up to the rounding of a period to samples).
        """
        return self.n_samples / self.fs_hz

    def features(self) -> NDArray[np.float64]:
        """Return the feature matrix ``[r, v, a, jerk]`` (µm, µm/s, µm/s², µm/s³).

        Returns
        -------
        numpy.ndarray
            New writable float64 array of shape ``(N, 4)``.

        """
        return np.column_stack((self.r, self.v, self.a, self.jerk))

    def last_period_mask(self) -> NDArray[np.bool_]:
        """Return a boolean mask selecting the samples of the last full period.

        The period spans ``P = round(period_s * fs_hz)`` samples; the mask is
        true on the last ``P`` samples.  If ``period_s`` is ``None`` every
        sample is selected.

        Returns
        -------
        numpy.ndarray
            Boolean array of shape ``(N,)``.

        Raises
        ------
        ValueError
            If the trajectory is shorter than one period.

        """
        mask = np.ones(self.n_samples, dtype=bool)
        if self.period_s is None:
            return mask
        n_period = round(self.period_s * self.fs_hz)
        if n_period > self.n_samples:
            raise ValueError(
                f"trajectory {self.name!r} has {self.n_samples} samples, fewer than one "
                f"period_s={self.period_s!r} s ({n_period} samples)"
            )
        mask[: self.n_samples - n_period] = False
        return mask


# --------------------------------------------------------------------------------------
# Constructors
# --------------------------------------------------------------------------------------
def sine(
    freq_hz: float,
    *,
    offset_um: float = 50.0,
    amplitude_um: float = 40.0,
    n_periods: int | None = None,
    duration_s: float | None = None,
    fs_hz: float = DEFAULT_FS_HZ,
    stroke_um: tuple[float, float] = DEFAULT_STROKE_UM,
) -> Trajectory:
    """Build the sinusoidal reference ``r = offset - amplitude cos(2π f t)`` (µm, s, Hz).

    This is the Table III reference: it starts at rest at the bottom
    ``offset - amplitude`` (10 µm with the defaults) and peaks at
    ``offset + amplitude`` (90 µm) at ``t = 1 / (2 f)``.  Derivatives are
    analytic: ``v = A ω sin ωt``, ``a = A ω² cos ωt``, ``jerk = -A ω³ sin ωt``
    with ``ω = 2π f``.

    Parameters
    ----------
    freq_hz : float
        Frequency f (Hz), ``0 < f < fs_hz / 2``.
    offset_um : float, optional
        Mean displacement (µm).
    amplitude_um : float, optional
        Amplitude A (µm), non-negative.
    n_periods : int, optional
        Length in whole periods: ``round(n_periods * fs_hz / f)`` samples.
    duration_s : float, optional
        Length (s): ``round(duration_s * fs_hz)`` samples.  Exclusive with
        ``n_periods``.  If neither is given, the length is the smallest whole
        number of periods (at least 2) covering 0.1 s.
    fs_hz : float, optional
        Sampling frequency (Hz); samples at ``t = arange(N) / fs_hz``.
    stroke_um : tuple of float, optional
        Admissible displacement range ``(low, high)`` (µm).

    Returns
    -------
    Trajectory
        Periodic trajectory with ``period_s = 1 / f``.

    Raises
    ------
    ValueError
        On non-finite arguments, ``fs_hz <= 0``, a frequency outside
        ``(0, fs_hz/2)`` (Nyquist), ``offset ± amplitude`` out of stroke, both
        ``n_periods`` and ``duration_s`` given, or fewer than 2 samples.

    """
    fs = check_fs(fs_hz)
    f = check_frequency("freq_hz", freq_hz, fs)
    offset = finite_float("offset_um", offset_um)
    amp = check_nonnegative("amplitude_um", amplitude_um)
    stroke = check_stroke(stroke_um)
    check_in_stroke("sine reference", offset - amp, offset + amp, stroke)
    period = 1.0 / f
    n = periodic_length(period, n_periods, duration_s, fs)

    t = time_axis(n, fs)
    w = 2.0 * math.pi * f
    phase = w * t
    c = np.cos(phase)
    s = np.sin(phase)
    return Trajectory(
        t=t,
        r=offset - amp * c,
        v=(amp * w) * s,
        a=(amp * w**2) * c,
        jerk=-(amp * w**3) * s,
        fs_hz=fs,
        name=f"sine {f:g} Hz",
        period_s=period,
    )


def s_curve(u: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """Evaluate the unit rest-to-rest S-curve and its derivatives w.r.t. ``u`` on [0, 1] (-).

    ``S(u) = 8u³ - 8u⁴`` on ``[0, 1/2]`` and ``S(u) = 1 - S(1 - u)`` on
    ``(1/2, 1]``: two quartics with ``S = S' = S'' = 0`` at ``u = 0``,
    ``S = 1, S' = S'' = 0`` at ``u = 1`` and a continuous third derivative at
    ``u = 1/2``.
    """
    first = u <= 0.5
    x = np.where(first, u, 1.0 - u)  # distance from the nearer end, in [0, 1/2]
    p = 8.0 * x**3 * (1.0 - x)
    dp = 24.0 * x**2 - 32.0 * x**3
    ddp = 48.0 * x - 96.0 * x**2
    dddp = 48.0 - 192.0 * x
    s = np.where(first, p, 1.0 - p)
    ds = dp  # even about u = 1/2
    dds = np.where(first, ddp, -ddp)  # odd about u = 1/2
    ddds = dddp  # even about u = 1/2
    return s, ds, dds, ddds


def polynomial(
    *,
    period_s: float = 0.01,
    low_um: float = 10.0,
    high_um: float = 90.0,
    skew: float = 0.35,
    n_periods: int | None = None,
    duration_s: float | None = None,
    fs_hz: float = DEFAULT_FS_HZ,
    stroke_um: tuple[float, float] = DEFAULT_STROKE_UM,
) -> Trajectory:
    """Build the periodic piecewise-quartic "unknown" reference (µm, s, Hz).

    One period of length T consists of a rise from ``low_um`` to ``high_um``
    lasting ``T1 = skew * T`` followed by a fall back to ``low_um`` lasting
    ``T2 = (1 - skew) * T``, so rise and fall differ (the profile is not
    symmetric in time) unless ``skew = 0.5``.  With ``H = high - low`` and
    the unit S-curve

        ``S(u) = 8u³ - 8u⁴``          for ``0 <= u <= 1/2``,
        ``S(u) = 1 - 8(1-u)³ + 8(1-u)⁴``  for ``1/2 < u <= 1``,

    the profile is ``r = low + H S(τ / T1)`` for phase time ``0 <= τ < T1`` and
    ``r = high - H S((τ - T1) / T2)`` for ``T1 <= τ < T``: four quartic pieces
    per period.  ``S`` has ``S' = S'' = 0`` at both ends, so the stage starts
    at rest at ``low_um`` (with zero acceleration), reaches ``high_um`` exactly
    once per period at ``τ = T1`` and returns; r, v and a are continuous
    everywhere, including across the period boundary (C²).  The jerk is
    piecewise linear: continuous at the mid-rise and mid-fall inflection
    points but it jumps at the two rest points (from ``+48H/T1³`` to
    ``-48H/T2³`` at the peak and from ``-48H/T2³`` to ``+48H/T1³`` at the
    period boundary); a sample exactly on a rest point takes the jerk of the
    piece starting there.  Two quartics alone (one per rise and fall) cannot
    give continuous acceleration unless ``skew = 0.5``, hence the split.
    Peak values: ``|v| <= 2H/T_i``, ``|a| <= 6H/T_i²``, ``|jerk| <= 48H/T_i³``.
    All derivatives are analytic.

    Parameters
    ----------
    period_s : float, optional
        Period T (s); ``1 / T`` must be below the Nyquist frequency.
    low_um : float, optional
        Minimum (start) displacement (µm).
    high_um : float, optional
        Maximum displacement (µm), ``> low_um``.
    skew : float, optional
        Rise fraction ``T1 / T`` in the open interval (0, 1).
    n_periods : int, optional
        Length in whole periods: ``round(n_periods * T * fs_hz)`` samples.
    duration_s : float, optional
        Length (s): ``round(duration_s * fs_hz)`` samples.  Exclusive with
        ``n_periods``.  If neither is given, the length is the smallest whole
        number of periods (at least 2) covering 0.1 s.
    fs_hz : float, optional
        Sampling frequency (Hz); samples at ``t = arange(N) / fs_hz``.
    stroke_um : tuple of float, optional
        Admissible displacement range ``(low, high)`` (µm).

    Returns
    -------
    Trajectory
        Periodic trajectory with ``period_s = T``.

    Raises
    ------
    ValueError
        On non-finite arguments, ``fs_hz <= 0``, ``period_s <= 0``, ``1 / T``
        at or above Nyquist, ``skew`` outside (0, 1), ``low_um >= high_um``,
        ``[low_um, high_um]`` out of stroke, both ``n_periods`` and
        ``duration_s`` given, or fewer than 2 samples.

    """
    fs = check_fs(fs_hz)
    period = finite_float("period_s", period_s)
    if period <= 0.0:
        raise ValueError(f"period_s must be positive, got {period!r} s")
    check_frequency("1/period_s", 1.0 / period, fs)
    low = finite_float("low_um", low_um)
    high = finite_float("high_um", high_um)
    if not low < high:
        raise ValueError(f"low_um must be below high_um, got low_um={low!r}, high_um={high!r}")
    sk = finite_float("skew", skew)
    if not 0.0 < sk < 1.0:
        raise ValueError(f"skew must lie in the open interval (0, 1), got {sk!r}")
    stroke = check_stroke(stroke_um)
    check_in_stroke("polynomial reference", low, high, stroke)
    n = periodic_length(period, n_periods, duration_s, fs)

    t = time_axis(n, fs)
    height = high - low
    t_rise = sk * period
    t_fall = (1.0 - sk) * period
    # Phase in [0, 1); the small bias puts samples that land on a period boundary
    # up to rounding into the new period instead of at the very end of the old one.
    cycles = t / period
    phase = np.clip(cycles - np.floor(cycles + 1e-9), 0.0, 1.0)
    rising = phase < sk - 1e-9
    u = np.where(rising, phase / sk, (phase - sk) / (1.0 - sk))
    u = np.clip(u, 0.0, 1.0)
    s, ds, dds, ddds = s_curve(u)
    sign = np.where(rising, 1.0, -1.0)
    dur = np.where(rising, t_rise, t_fall)
    r = np.where(rising, low + height * s, high - height * s)
    r = np.clip(r, low, high)  # only removes float rounding; the exact r lies in [low, high]
    return Trajectory(
        t=t,
        r=r,
        v=sign * height * ds / dur,
        a=sign * height * dds / dur**2,
        jerk=sign * height * ddds / dur**3,
        fs_hz=fs,
        name=f"polynomial T={period:g} s skew={sk:g}",
        period_s=period,
    )


def supercycle_periods(period_s: float, fs_hz: float, *, max_periods: int = 1000) -> int:
    """Return the fewest periods that last a whole number of samples.

    A 70 Hz sine at 20 kHz has 285.714… samples per period, 7 periods are 2000 samples:
    periodic learning runs on that supercycle instead of one period.

    Parameters
    ----------
    period_s : float
        Period (s), positive.
    fs_hz : float
        Sampling frequency (Hz), positive.
    max_periods : int, default 1000
        Most periods tried.

    Returns
    -------
    int
        The smallest ``k ≥ 1`` with ``k · period_s · fs_hz`` within 1e-6 of a whole number.

    Raises
    ------
    ValueError
        If the period or rate is not finite and positive, or no ``k ≤ max_periods`` fits.
    """
    period = finite_float("period_s", period_s)
    if period <= 0.0:
        raise ValueError(f"period_s must be positive, got {period!r} s")
    fs = check_fs(fs_hz)
    positive_int("max_periods", max_periods)
    exact = period * fs
    for k in range(1, int(max_periods) + 1):
        if math.isclose(k * exact, round(k * exact), rel_tol=0.0, abs_tol=1e-6):
            return k
    raise ValueError(
        f"the period {period!r} s is {exact:.9g} samples at {fs:g} Hz: no whole number of "
        f"samples within {max_periods} periods"
    )


def supercycle(trajectory: Trajectory, *, max_periods: int = 1000) -> Trajectory:
    """Return the trajectory with its period set to its supercycle (the same samples).

    The new ``period_s`` is :func:`supercycle_periods` periods, a whole number of samples,
    so that periodic learning (docs/design.md §8) and :meth:`Trajectory.last_period_mask` work
    on it; a trajectory whose period is already whole is returned unchanged.

    Raises
    ------
    ValueError
        If the trajectory is not periodic, no supercycle of at most ``max_periods`` periods
        exists, or the record is shorter than the supercycle.
    """
    if trajectory.period_s is None:
        raise ValueError(f"supercycle needs a periodic trajectory; {trajectory.name!r} is not")
    k = supercycle_periods(trajectory.period_s, trajectory.fs_hz, max_periods=max_periods)
    if k == 1:
        return trajectory
    period = k * trajectory.period_s
    n = round(period * trajectory.fs_hz)
    if n > trajectory.n_samples:
        raise ValueError(
            f"{trajectory.name!r} has {trajectory.n_samples} samples, fewer than its "
            f"supercycle of {k} periods ({n} samples)"
        )
    return Trajectory(
        t=trajectory.t,
        r=trajectory.r,
        v=trajectory.v,
        a=trajectory.a,
        jerk=trajectory.jerk,
        fs_hz=trajectory.fs_hz,
        name=trajectory.name,
        period_s=period,
    )


def from_samples(
    t: ArrayLike,
    r: ArrayLike,
    *,
    fs_hz: float | None = None,
    name: str = "user",
    jitter_rtol: float = JITTER_RTOL,
) -> Trajectory:
    """Build a trajectory from sampled times (s) and displacements (µm).

    This is the only constructor that uses finite differences: v, a and jerk
    are obtained by applying ``numpy.gradient(·, dt, edge_order=2)``
    repeatedly (second-order central differences inside, second-order
    one-sided differences at the two ends).  Each application amplifies
    measurement noise by roughly ``fs_hz``, so low-pass filter noisy data
    (zero-phase, e.g. ``scipy.signal.filtfilt``) before calling this.

    Parameters
    ----------
    t : array_like
        Sample times (s), strictly increasing and uniformly spaced up to a timestamp jitter
        of ``jitter_rtol`` of the spacing (:mod:`piezo_opt.sampling`); the trajectory's
        time axis is the uniform grid ``t[0] + k / fs_hz``.
    r : array_like
        Displacement samples (µm), same length as ``t`` (at least 3).
    fs_hz : float, optional
        Sampling frequency (Hz).  Inferred as 1 / the median spacing of ``t`` if not given;
        given, every spacing must be within ``jitter_rtol`` of ``1 / fs_hz``.
    name : str, optional
        Label of the trajectory.
    jitter_rtol : float, default 1e-3
        Largest timestamp jitter accepted, relative to the spacing.

    Returns
    -------
    Trajectory
        Non-periodic trajectory (``period_s = None``).

    Raises
    ------
    ValueError
        If the arrays are not 1-D, differ in length, have fewer than 3
        samples, contain NaN/inf, or ``t`` is not uniform at ``fs_hz`` within
        ``jitter_rtol``.

    """
    t_arr = np.array(t, dtype=np.float64)
    r_arr = np.array(r, dtype=np.float64)
    if t_arr.ndim != 1:
        raise ValueError(f"t must be 1-D, got shape {t_arr.shape}")
    if r_arr.ndim != 1:
        raise ValueError(f"r must be 1-D, got shape {r_arr.shape}")
    if r_arr.size != t_arr.size:
        raise ValueError(f"r has length {r_arr.size} but t has length {t_arr.size}")
    if t_arr.size < 3:
        raise ValueError(f"t must have at least 3 samples for edge_order=2, got {t_arr.size}")
    if not np.all(np.isfinite(t_arr)):
        raise ValueError("t contains NaN or inf")
    if not np.all(np.isfinite(r_arr)):
        raise ValueError("r contains NaN or inf")
    clock = SampleClock.from_times(t_arr)
    if fs_hz is None:
        fs = clock.check(jitter_rtol).fs_hz
    else:
        fs = check_fs(fs_hz)
        dev = np.abs(np.diff(t_arr) * fs - 1.0)
        if not np.max(dev) <= jitter_rtol:
            k = int(np.argmax(dev))
            raise ValueError(
                f"t is not uniformly spaced at fs_hz = {fs!r}: t[{k + 1}] - t[{k}] deviates by "
                f"{100 * dev[k]:.3g} % from 1/fs_hz (at most {100 * jitter_rtol:.3g} % is "
                f"accepted)"
            )
    # the samples are taken as uniformly spaced at 1/fs (timestamp jitter is read-out noise)
    t_arr = t_arr[0] + np.arange(t_arr.size) / fs
    dt = 1.0 / fs
    v = np.gradient(r_arr, dt, edge_order=2)
    a = np.gradient(v, dt, edge_order=2)
    jerk = np.gradient(a, dt, edge_order=2)
    return Trajectory(t=t_arr, r=r_arr, v=v, a=a, jerk=jerk, fs_hz=fs, name=name, period_s=None)
