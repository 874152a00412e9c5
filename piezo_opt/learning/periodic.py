"""One period of a periodic reference: its sample count and a table repeated over a record."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["period_samples", "tile_period"]


def period_samples(trajectory: Any) -> int:
    """Return the samples in one period of a periodic trajectory.

    Parameters
    ----------
    trajectory : Trajectory
        A periodic reference (``period_s`` set) sampled at ``fs_hz`` (Hz).

    Returns
    -------
    int
        ``period_s · fs_hz``, at least 4.

    Raises
    ------
    ValueError
        If the trajectory is not periodic, its period is not a whole number of samples
        (within 1e-6 of a sample), shorter than 4 samples or longer than the record.
    """
    period = getattr(trajectory, "period_s", None)
    if period is None:
        raise ValueError(
            "filtered learning needs a periodic reference (period_s set); "
            f"{getattr(trajectory, 'name', 'the trajectory')!r} is not periodic"
        )
    exact = float(period) * float(trajectory.fs_hz)
    n = round(exact)
    if not math.isclose(exact, n, rel_tol=0.0, abs_tol=1e-6):
        raise ValueError(
            f"the reference's period ({period:g} s at {trajectory.fs_hz:g} Hz) is "
            f"{exact:.6g} samples, not a whole number: choose a frequency that divides "
            "the sample rate, or learn over the supercycle of whole samples "
            "(signals.trajectories.supercycle)"
        )
    if n < 4:
        raise ValueError(f"the reference's period is {n} samples; at least 4 are needed")
    if n > trajectory.n_samples:
        raise ValueError(
            f"the record ({trajectory.n_samples} samples) is shorter than one period ({n})"
        )
    return n


def tile_period(period_values: np.ndarray, n_samples: int) -> np.ndarray:
    """Repeat one period over a record so that its last period equals ``period_values``.

    Parameters
    ----------
    period_values : numpy.ndarray
        One period, ``n`` samples.
    n_samples : int
        Length of the record.

    Returns
    -------
    numpy.ndarray
        ``n_samples`` values, ``out[j] = period_values[(j − (n_samples − n)) mod n]``.
    """
    p = np.asarray(period_values, dtype=float)
    n = p.size
    idx = (np.arange(n_samples) - (n_samples - n)) % n
    return p[idx]
