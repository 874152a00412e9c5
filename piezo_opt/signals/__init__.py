"""Signals: reference trajectories (µm, with analytic v, a, jerk) and excitation signals (V)."""

from piezo_opt.signals.excitation import chirp, multisine
from piezo_opt.signals.trajectories import (
    DEFAULT_FS_HZ,
    DEFAULT_STROKE_UM,
    Trajectory,
    from_samples,
    polynomial,
    sine,
)

__all__ = [
    "DEFAULT_FS_HZ",
    "DEFAULT_STROKE_UM",
    "Trajectory",
    "chirp",
    "from_samples",
    "multisine",
    "polynomial",
    "sine",
]
