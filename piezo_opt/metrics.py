"""Tracking-error metrics: maximum and RMS error over a window (µm)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from piezo_opt.signals.trajectories import Trajectory

__all__ = ["e_max", "e_rms", "geometric_mean", "window_mask"]


def e_max(e: np.ndarray) -> float:
    """Maximum absolute error, ``max |e|`` (same unit as ``e``, µm)."""
    return float(np.max(np.abs(e)))


def e_rms(e: np.ndarray) -> float:
    """Root-mean-square error, ``sqrt(mean(e²))`` (same unit as ``e``, µm)."""
    return float(np.sqrt(np.mean(np.square(e))))


def geometric_mean(values: Sequence[float]) -> float:
    """Geometric mean of positive errors (their unit); inf if any is not finite and > 0.

    The score of a set of references whose errors differ in scale: each counts the same.
    """
    v = np.asarray(values, dtype=float)
    ok = v.size > 0 and np.all(np.isfinite(v)) and np.all(v > 0)
    return float(np.exp(np.mean(np.log(v)))) if ok else math.inf


def window_mask(
    trajectory: Trajectory, window: str | tuple[float, float] | np.ndarray = "last_period"
) -> np.ndarray:
    """Boolean mask of the samples that a metric is computed over.

    Parameters
    ----------
    trajectory : Trajectory
        The reference the metric belongs to.
    window : {'last_period', 'all'} or (t_start_s, t_end_s) or numpy.ndarray of bool
        ``'last_period'``: the last full period of a periodic reference (every sample if it
        is not periodic); ``'all'``: every sample; a tuple: ``t_start ≤ t < t_end`` (s); a
        boolean array: used as given.

    Returns
    -------
    numpy.ndarray of bool, shape (N,)
        The mask; never empty.

    """
    t = trajectory.t
    if isinstance(window, str):
        if window == "last_period":
            mask = trajectory.last_period_mask()
        elif window == "all":
            mask = np.ones(t.size, dtype=bool)
        else:
            raise ValueError(
                f"window must be 'last_period', 'all', a (t0, t1) tuple in s or a boolean "
                f"mask, got {window!r}"
            )
    elif isinstance(window, tuple):
        t0, t1 = (float(v) for v in window)
        mask = (t >= t0) & (t < t1)
    else:
        mask = np.asarray(window, dtype=bool)
        if mask.shape != t.shape:
            raise ValueError(f"window mask must have shape {t.shape}, got {mask.shape}")
    if not mask.any():
        raise ValueError(f"the metric window {window!r} selects no samples")
    return mask
