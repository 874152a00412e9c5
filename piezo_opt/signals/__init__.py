"""Signals: reference trajectories (µm, with analytic v, a, jerk) and excitation signals.

* :mod:`~piezo_opt.signals.trajectories`: the :class:`Trajectory` container (t in s, r in µm,
  v in µm/s, a in µm/s², jerk in µm/s³), the sine, polynomial and sampled references and the
  supercycle of a period that is not a whole number of samples;
* :mod:`~piezo_opt.signals.raster_scan`: raster scans and :func:`central_line_mask`, the
  constant-velocity part of their lines;
* :mod:`~piezo_opt.signals.excitation`: multisines and chirps; :func:`multisine_samples` is
  the one sum-of-sines builder (also of the identification inputs in V), :func:`random_phases`
  draws random tone phases.
"""

from piezo_opt.signals.excitation import chirp, multisine, multisine_samples, random_phases
from piezo_opt.signals.raster_scan import central_line_mask, raster
from piezo_opt.signals.trajectories import (
    DEFAULT_FS_HZ,
    DEFAULT_STROKE_UM,
    Trajectory,
    from_samples,
    polynomial,
    sine,
    supercycle,
    supercycle_periods,
)

__all__ = [
    "DEFAULT_FS_HZ",
    "DEFAULT_STROKE_UM",
    "Trajectory",
    "central_line_mask",
    "chirp",
    "from_samples",
    "multisine",
    "multisine_samples",
    "polynomial",
    "random_phases",
    "raster",
    "sine",
    "supercycle",
    "supercycle_periods",
]
