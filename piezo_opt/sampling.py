"""The sample clock of recorded data: one rule for the sample rate and timestamp jitter.

Real acquisitions time-stamp their samples with a little jitter (e.g. 0.19998 ms against
0.2 ms at 5 kHz) although the converter samples on a regular clock. Every reader of recorded
times (``io.read_run_csv``, ``signals.trajectories.from_samples``, the datasets built from
recorded runs) applies the same rule:

* the sample rate is ``fs = 1 / median(Δt)`` (Hz), robust to a few late or early stamps;
* the jitter is reported as the largest and the RMS deviation of Δt from the median spacing,
  relative to it;
* up to :data:`JITTER_RTOL` (0.1 % of the spacing) the samples are taken as uniformly spaced at
  ``1/fs`` from the first timestamp (:meth:`SampleClock.grid`), nothing is resampled; beyond
  it the data are refused with the index of the worst spacing. Times that do not increase are
  always refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["JITTER_RTOL", "SampleClock"]

#: Largest timestamp jitter accepted, relative to the median sample spacing.
JITTER_RTOL = 1e-3


@dataclass(frozen=True)
class SampleClock:
    """Sample rate and timestamp jitter of a recorded time axis.

    Attributes
    ----------
    fs_hz : float
        Sample rate, ``1 / median(Δt)`` (Hz).
    t0_s : float
        First timestamp (s).
    n_samples : int
        Number of samples.
    jitter_max : float
        Largest ``|Δt − median(Δt)| / median(Δt)`` (dimensionless).
    jitter_rms : float
        RMS of ``(Δt − median(Δt)) / median(Δt)`` (dimensionless).
    worst_index : int
        Index k of the spacing ``t[k+1] − t[k]`` that deviates most.
    """

    fs_hz: float
    t0_s: float
    n_samples: int
    jitter_max: float
    jitter_rms: float
    worst_index: int

    @classmethod
    def from_times(cls, t_s: ArrayLike) -> SampleClock:
        """Measure the clock of strictly increasing times ``t_s`` (s, at least 2 samples).

        Raises
        ------
        ValueError
            If ``t_s`` is not 1-D, has fewer than 2 samples, contains NaN/inf or does not
            increase (naming the first sample that does not).
        """
        t = np.asarray(t_s, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"t must be 1-D with at least 2 samples, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("t contains NaN or inf")
        dt = np.diff(t)
        if np.any(dt <= 0.0):
            k = int(np.argmax(dt <= 0.0))
            raise ValueError(
                f"t must be strictly increasing; t[{k + 1}]={t[k + 1]!r} <= t[{k}]={t[k]!r}"
            )
        step = float(np.median(dt))
        dev = (dt - step) / step
        worst = int(np.argmax(np.abs(dev)))
        return cls(
            fs_hz=1.0 / step,
            t0_s=float(t[0]),
            n_samples=int(t.size),
            jitter_max=float(abs(dev[worst])),
            jitter_rms=float(np.sqrt(np.mean(dev * dev))),
            worst_index=worst,
        )

    @property
    def dt_s(self) -> float:
        """Sample spacing ``1/fs`` (s)."""
        return 1.0 / self.fs_hz

    def check(self, rtol: float = JITTER_RTOL) -> SampleClock:
        """Return ``self`` if the jitter is at most ``rtol`` of the spacing.

        Raises
        ------
        ValueError
            Naming the worst spacing, its deviation and the tolerance.
        """
        if not self.jitter_max <= rtol:
            k = self.worst_index
            raise ValueError(
                f"t is not uniformly spaced: the spacing t[{k + 1}] - t[{k}] deviates by "
                f"{100 * self.jitter_max:.3g} % from the median {self.dt_s:.6g} s "
                f"(fs = {self.fs_hz:.6g} Hz); at most {100 * rtol:.3g} % is accepted"
            )
        return self

    def grid(self) -> np.ndarray:
        """Uniform time axis ``t0 + k / fs`` (s) that the samples are taken to lie on."""
        return self.t0_s + np.arange(self.n_samples) / self.fs_hz

    def describe(self) -> str:
        """One line for a command's output: rate and jitter."""
        return (
            f"{self.n_samples} samples at {self.fs_hz:.6g} Hz (median spacing); timestamp "
            f"jitter max {100 * self.jitter_max:.2g} %, rms {100 * self.jitter_rms:.2g} % "
            f"of the spacing"
        )
