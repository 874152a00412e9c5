"""Signals: reference trajectories (µm, with analytic v, a, jerk) and excitation signals.

* :mod:`~piezo_opt.signals.trajectories`: the :class:`Trajectory` container (t in s, r in µm,
  v in µm/s, a in µm/s², jerk in µm/s³) and the sine, polynomial and sampled references;
* :mod:`~piezo_opt.signals.excitation`: multisines and chirps; :func:`multisine_samples` is
  the one sum-of-sines builder (also of the identification inputs in V), :func:`random_phases`
  draws random tone phases.
"""

from piezo_opt.signals.excitation import chirp, multisine, multisine_samples, random_phases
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
    "multisine_samples",
    "polynomial",
    "random_phases",
    "sine",
]
