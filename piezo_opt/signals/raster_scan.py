"""Raster scans (the AFM fast axis) and the mask of their constant-velocity lines.

:func:`raster` is a smoothed triangle (µm, with analytic v, a, jerk): constant-velocity
trace and retrace lines joined by S-curve turnarounds (the unit S-curve of
:func:`~piezo_opt.signals.trajectories.s_curve`); :func:`central_line_mask` selects the
central part of each line, where a scan's error is scored.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from piezo_opt.signals.checks import (
    check_frequency,
    check_fs,
    check_in_stroke,
    check_stroke,
    finite_float,
    periodic_length,
    time_axis,
)
from piezo_opt.signals.trajectories import (
    DEFAULT_FS_HZ,
    DEFAULT_STROKE_UM,
    Trajectory,
    s_curve,
)

__all__ = ["central_line_mask", "raster"]


def _s_curve_integral(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``∫₀ᵘ S(x) dx`` of the unit S-curve ``S`` on [0, 1] (-).

    ``S`` is :func:`~piezo_opt.signals.trajectories.s_curve`.

    With ``P(w) = 2w⁴ − 8w⁵/5`` (the integral of ``8x³ − 8x⁴``) it is ``P(u)`` on
    ``[0, 1/2]`` and ``u − 1/2 + P(1 − u)`` on ``(1/2, 1]`` (``S(x) + S(1 − x) = 1``).
    """

    def prim(w: NDArray[np.float64]) -> NDArray[np.float64]:
        return 2.0 * w**4 - 1.6 * w**5

    return np.where(u <= 0.5, prim(u), u - 0.5 + prim(1.0 - u))


#: Excursion of a raster turnaround beyond the end of its constant-velocity part, in units of
#: ``v_line · T_turn``: ``∫₀^{1/2} (1 − 2S(u)) du = 1/2 − 2·P(1/2) = 0.35``.
_TURN_EXCURSION = 0.35


def raster(
    line_rate_hz: float,
    *,
    offset_um: float = 50.0,
    amplitude_um: float = 40.0,
    turnaround: float = 0.1,
    n_periods: int | None = None,
    duration_s: float | None = None,
    fs_hz: float = DEFAULT_FS_HZ,
    stroke_um: tuple[float, float] = DEFAULT_STROKE_UM,
) -> Trajectory:
    """Build a smoothed triangular raster scan (AFM fast axis) (µm, s, Hz).

    ``line_rate_hz`` follows the AFM "scan rate": one period ``T = 1 / line_rate_hz`` holds a
    trace line up and a retrace line down, each lasting ``T / 2`` (a 10 Hz raster scans ten
    trace/retrace pairs per second). The scan starts at rest at the bottom turning point
    ``offset − amplitude``, reaches the top ``offset + amplitude`` at ``T / 2`` and returns.

    Each line runs at constant speed ``v_line`` except for a smooth turnaround at either end: a
    fraction ``turnaround`` of every line (half of it at each end) is spent turning, the
    velocity passing from ``±v_line`` to ``∓v_line`` as ``v_line·(1 − 2S(u))`` over
    ``T_turn = turnaround·T/2`` with the unit S-curve ``S`` of
    :func:`~piezo_opt.signals.trajectories.polynomial` (``S' = S'' = 0`` at both ends).
    Position, velocity, acceleration and jerk are continuous everywhere (the jerk's slope jumps
    at the ends of the turnarounds); the peak acceleration is ``4·v_line/T_turn``, at the
    turning points. A turnaround overshoots the end of its constant-velocity part by
    ``0.35·v_line·T_turn``, so ``v_line = 2·amplitude / (T/2·(1 − 0.3·turnaround))``. The
    constant-velocity part of a line is its central ``1 − turnaround``; score the error on
    :func:`central_line_mask` (its central 80 % by default) to leave the turnarounds out.

    Parameters
    ----------
    line_rate_hz : float
        Trace/retrace pairs per second (Hz), ``0 < f < fs_hz / 2``.
    offset_um : float, optional
        Centre of the scan (µm).
    amplitude_um : float, optional
        Half the scan range (µm), positive: the turning points are ``offset ± amplitude``.
    turnaround : float, optional
        Fraction of each line spent in the turnarounds, in (0, 1]; 1 leaves no
        constant-velocity part.
    n_periods : int, optional
        Length in whole periods: ``round(n_periods * fs_hz / f)`` samples.
    duration_s : float, optional
        Length (s): ``round(duration_s * fs_hz)`` samples.  Exclusive with ``n_periods``.
        If neither is given, the length is the smallest whole number of periods (at least 2)
        covering 0.1 s.
    fs_hz : float, optional
        Sampling frequency (Hz); samples at ``t = arange(N) / fs_hz``.
    stroke_um : tuple of float, optional
        Admissible displacement range ``(low, high)`` (µm).

    Returns
    -------
    Trajectory
        Periodic trajectory with ``period_s = 1 / line_rate_hz``.

    Raises
    ------
    ValueError
        On non-finite arguments, ``fs_hz <= 0``, a line rate outside ``(0, fs_hz/2)``, a
        non-positive amplitude, ``turnaround`` outside (0, 1], ``offset ± amplitude`` out of
        stroke, both ``n_periods`` and ``duration_s`` given, or fewer than 2 samples.

    """
    fs = check_fs(fs_hz)
    f = check_frequency("line_rate_hz", line_rate_hz, fs)
    offset = finite_float("offset_um", offset_um)
    amp = finite_float("amplitude_um", amplitude_um)
    if amp <= 0.0:
        raise ValueError(f"amplitude_um must be positive, got {amp!r} µm")
    turn = finite_float("turnaround", turnaround)
    if not 0.0 < turn <= 1.0:
        raise ValueError(f"turnaround must lie in (0, 1], got {turn!r}")
    stroke = check_stroke(stroke_um)
    low, high = offset - amp, offset + amp
    check_in_stroke("raster reference", low, high, stroke)
    period = 1.0 / f
    n = periodic_length(period, n_periods, duration_s, fs)

    t = time_axis(n, fs)
    line_s = 0.5 * period
    t_turn = turn * line_s
    speed = 2.0 * amp / (line_s * (1.0 - 2.0 * (0.5 - _TURN_EXCURSION) * turn))
    excursion = _TURN_EXCURSION * speed * t_turn
    # time since the last bottom turning point, in [0, T); the bias as in polynomial()
    cycles = t / period
    tau = np.clip(cycles - np.floor(cycles + 1e-9), 0.0, 1.0) * period
    down = tau >= line_s - 1e-9 * period
    tl = np.where(down, tau - line_s, tau)  # time into the current line, [0, T/2)
    tl = np.clip(tl, 0.0, line_s)
    # the trace line up; the retrace is its mirror image (low + high - r, derivatives negated)
    r = low + excursion + speed * (tl - 0.5 * t_turn)
    v = np.full(n, speed)
    a = np.zeros(n)
    jerk = np.zeros(n)
    for at_top, sel in ((False, tl < 0.5 * t_turn), (True, tl > line_s - 0.5 * t_turn)):
        # u in [0, 1] across the turnaround centred on the turning point (u = 1/2 on it)
        u = ((tl[sel] - line_s) if at_top else tl[sel]) / t_turn + 0.5
        s, ds, dds, _ = s_curve(u)
        sign = 1.0 if at_top else -1.0  # velocity +v_line before the top, -v_line before u = 0
        x = speed * t_turn * (u - 2.0 * _s_curve_integral(u))  # displacement from u = 0
        r[sel] = (high - excursion + x) if at_top else (low + excursion - x)
        v[sel] = sign * speed * (1.0 - 2.0 * s)
        a[sel] = -sign * 2.0 * speed * ds / t_turn
        jerk[sel] = -sign * 2.0 * speed * dds / t_turn**2
    sign = np.where(down, -1.0, 1.0)
    r = np.where(down, low + high - r, r)
    r = np.clip(r, low, high)  # only removes float rounding; the exact r lies in [low, high]
    return Trajectory(
        t=t,
        r=r,
        v=sign * v,
        a=sign * a,
        jerk=sign * jerk,
        fs_hz=fs,
        name=f"raster {f:g} Hz lines",
        period_s=period,
    )


def central_line_mask(trajectory: Trajectory, fraction: float = 0.8) -> NDArray[np.bool_]:
    """Return the mask of the central ``fraction`` of each line of a raster scan.

    The lines are the half periods of the trajectory, the first starting at ``t = 0`` (the
    trace and retrace of :func:`raster`); a sample is selected when its time into its line is
    within ``fraction / 2`` of a line from the line's middle. Combine it with
    :meth:`Trajectory.last_period_mask` to score the settled lines only.

    Parameters
    ----------
    trajectory : Trajectory
        Periodic reference (``period_s`` set).
    fraction : float, default 0.8
        Scored fraction of each line, in (0, 1].

    Returns
    -------
    numpy.ndarray
        Boolean array of shape ``(N,)``.

    Raises
    ------
    ValueError
        If the trajectory is not periodic, ``fraction`` is outside (0, 1], or the mask selects
        no sample (a line of too few samples).
    """
    frac = finite_float("fraction", fraction)
    if not 0.0 < frac <= 1.0:
        raise ValueError(f"fraction must lie in (0, 1], got {frac!r}")
    if trajectory.period_s is None:
        raise ValueError(
            f"central_line_mask needs a periodic raster (period_s set); {trajectory.name!r} "
            "is not periodic"
        )
    lines = trajectory.t / (0.5 * trajectory.period_s)
    into = lines - np.floor(lines + 1e-9)  # position in the line, [0, 1)
    mask = np.abs(into - 0.5) <= 0.5 * frac + 1e-9
    if not mask.any():
        raise ValueError(f"the central {frac:g} of the lines of {trajectory.name!r} is empty")
    return mask
