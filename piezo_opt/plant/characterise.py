"""Characterise a plant from open-loop experiments: stroke, hysteresis, creep, resonance.

Every function works on any Plant through :func:`piezo_opt.plant.protocol.open_loop`, using only
the measured position, as on a real stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_opt.plant.protocol import Plant, input_range_v, open_loop

__all__ = [
    "LoopCharacteristics",
    "creep_per_decade",
    "hysteresis_loop",
    "loop_width",
]


def loop_width(u: np.ndarray, y: np.ndarray) -> float:
    """Largest vertical width of a y(u) hysteresis loop, as a fraction of the y range.

    Parameters
    ----------
    u : numpy.ndarray
        Input over exactly one period of a loop (V).
    y : numpy.ndarray
        Output over the same samples (µm).

    Returns
    -------
    float
        ``max |y_descending(u) − y_ascending(u)| / (max y − min y)`` over the central 90 %
        of the input range (dimensionless).
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    rising = np.gradient(u) > 0
    if rising.all() or not rising.any():
        raise ValueError("the input must rise and fall within the samples to form a loop")
    span = np.ptp(u)
    grid = np.linspace(u.min() + 0.05 * span, u.max() - 0.05 * span, 200)
    branches = []
    for sel in (rising, ~rising):
        order = np.argsort(u[sel])
        branches.append(np.interp(grid, u[sel][order], y[sel][order]))
    return float(np.max(np.abs(branches[1] - branches[0])) / np.ptp(y))


@dataclass(frozen=True)
class LoopCharacteristics:
    """Stroke and loop width of a full-range sinusoidal drive.

    Attributes
    ----------
    freq_hz : float
        Drive frequency (Hz).
    stroke_um : float
        Peak-to-peak position over the last period (µm).
    loop_width : float
        Loop width as a fraction of the stroke (see :func:`loop_width`).
    """

    freq_hz: float
    stroke_um: float
    loop_width: float


def hysteresis_loop(
    plant: Plant,
    freq_hz: float,
    *,
    u_range_v: tuple[float, float] | None = None,
    n_periods: int = 3,
    seed: int | None = 0,
) -> LoopCharacteristics:
    """Drive ``u = lo + (hi − lo)(1 − cos 2π f t)/2`` and measure the last period's loop.

    Parameters
    ----------
    plant : Plant
        The plant.
    freq_hz : float
        Drive frequency (Hz).
    u_range_v : tuple of float, optional
        Voltage range of the drive (V); default the plant's input range
        (:func:`~piezo_opt.plant.protocol.input_range_v`).
    n_periods : int, default 3
        Periods driven; the last is measured.
    seed : int, optional
        Noise seed.

    Returns
    -------
    LoopCharacteristics
        Stroke (µm) and loop width (fraction of the stroke).
    """
    n_per = round(plant.fs / freq_hz)
    t = np.arange(n_periods * n_per) / plant.fs
    lo, hi = input_range_v(plant) if u_range_v is None else u_range_v
    u = lo + (hi - lo) * 0.5 * (1 - np.cos(2 * np.pi * freq_hz * t))
    y = open_loop(plant, u, seed=seed)
    uu, yy = u[-n_per:], y[-n_per:]
    return LoopCharacteristics(float(freq_hz), float(np.ptp(yy)), loop_width(uu, yy))


def creep_per_decade(
    plant: Plant,
    *,
    u_v: float = 5.0,
    t1_s: float = 0.1,
    t2_s: float = 10.0,
    seed: int | None = 0,
) -> float:
    """Relative rise of the position per time decade after a voltage step from 0 V.

    Parameters
    ----------
    plant : Plant
        The plant, relaxed at 0 V.
    u_v : float, default 5.0
        Step height (V).
    t1_s, t2_s : float
        Times after the step between which the rise is measured (s).
    seed : int, optional
        Noise seed.

    Returns
    -------
    float
        ``(y(t2) − y(t1)) / y(t1) / log10(t2 / t1)`` (fraction per decade), with y averaged
        over 1 ms around each time to suppress sensor noise.
    """
    n = round(t2_s * plant.fs) + int(plant.fs * 1e-3) + 1
    y = open_loop(plant, np.full(n, float(u_v)), seed=seed)
    half = max(1, int(plant.fs * 5e-4))

    def at(t: float) -> float:
        k = round(t * plant.fs)
        return float(np.mean(y[max(k - half, 0) : k + half + 1]))

    y1, y2 = at(t1_s), at(t2_s)
    return (y2 - y1) / y1 / np.log10(t2_s / t1_s)
