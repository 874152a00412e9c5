"""Training data for the RBF network: features X (N×4) and target control U (N, V).

Targets follow the paper: U = u_ff + u_fb, the total control of a closed-loop run, as
applied (saturated to the voltage range). The
features come either from the reference (paper: r, v, a, jerk of the trajectory) or from
the measured output (direct inverse learning, docs/design.md §5): the measured position after
each sample, low-passed without phase lag and differentiated numerically, paired with the
control that produced it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import butter, sosfiltfilt

from piezo_opt.closed_loop import simulate
from piezo_opt.io import RecordedRun
from piezo_opt.paper import REFERENCE_RANGE_UM, TABLE3_FREQS_HZ
from piezo_opt.rbf.core import check_features, check_targets
from piezo_opt.sampling import SampleClock
from piezo_opt.signals import trajectories
from piezo_opt.validation import positive_int

__all__ = [
    "FEATURE_SOURCES",
    "Dataset",
    "dataset_from_runs",
    "learning_samples",
    "output_features",
    "period_phases",
    "training_runs",
]


FEATURE_SOURCES = ("reference", "output")


def learning_samples(
    trajectory: Any, skip_periods: int = 1, max_samples: int | None = 2000
) -> np.ndarray:
    """Return the indices of the samples a run's data set keeps (every learner's rule).

    The samples after ``skip_periods`` leading periods of a periodic reference (the
    transient), at most ``max_samples`` of them. On a reference whose period is a whole
    number N of samples, the kept samples weight every phase of the period equally: the
    last ``max_samples // N`` whole periods, or, when one period is longer than
    ``max_samples``, every ``ceil(N / max_samples)``-th sample of the last period. An uneven
    pick (every fourth sample dropped, say) would weight the phases unequally, and a
    target's content the network cannot carry (near Nyquist) would alias into the
    harmonics it can. Other references keep ``max_samples`` samples evenly spread.

    Parameters
    ----------
    trajectory : Trajectory
        The tracked reference (``t`` (s), ``fs_hz`` (Hz), ``period_s`` (s) or None).
    skip_periods : int, default 1
        Leading periods of a periodic reference left out.
    max_samples : int or None, default 2000
        At most this many samples (None keeps all).

    Returns
    -------
    numpy.ndarray of int
        Sample indices into the trajectory, increasing.

    Raises
    ------
    ValueError
        If no sample is left after ``skip_periods`` or ``max_samples`` < 1.
    """
    t = np.asarray(trajectory.t, dtype=float)
    period = trajectory.period_s
    keep = np.ones(t.size, dtype=bool)
    if period is not None and skip_periods > 0:
        keep = t >= skip_periods * period - 0.5 / trajectory.fs_hz
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        raise ValueError(
            f"the trajectory has no samples after skip_periods={skip_periods} periods "
            "(make it longer)"
        )
    if max_samples is None or idx.size <= max_samples:
        return idx
    if max_samples < 1:
        raise ValueError(f"max_samples must be >= 1, got {max_samples!r}")
    n = None if period is None else period * trajectory.fs_hz
    if n is not None and abs(n - round(n)) <= 1e-6 * n and round(n) <= idx.size:
        n = round(n)
        if n <= max_samples:
            return idx[-(max_samples // n) * n :]
        return idx[-n:][:: math.ceil(n / max_samples)]
    return idx[np.linspace(0, idx.size - 1, max_samples).round().astype(int)]


def period_phases(n_period: int, n_samples: int) -> np.ndarray:
    """Return indices into one period of ``n_period`` samples, every phase weighted the same.

    Every ``ceil(N / n_samples)``-th sample when the period (N samples) is longer than
    ``n_samples``, else the whole period repeated ``n_samples // N`` times: about
    ``n_samples`` indices in all (as :func:`learning_samples`, an uneven pick would alias what
    a network cannot carry into what it can).

    Raises
    ------
    ValueError
        If either count is < 1.
    """
    n = positive_int("n_period", n_period)
    k = positive_int("n_samples", n_samples)
    if n > k:
        return np.arange(n)[:: math.ceil(n / k)]
    return np.tile(np.arange(n), k // n)


def output_features(y_um: np.ndarray, fs_hz: float, filter_hz: float) -> np.ndarray:
    """Features [y, ẏ, ÿ, jerk] of a measured position, zero-phase low-passed.

    Parameters
    ----------
    y_um : numpy.ndarray
        Measured position (µm).
    fs_hz : float
        Sample rate (Hz).
    filter_hz : float
        Corner of the 4th-order Butterworth low-pass applied forwards and backwards (Hz).

    Returns
    -------
    numpy.ndarray, shape (N, 4)
        Position (µm), velocity (µm/s), acceleration (µm/s²), jerk (µm/s³).
    """
    if not 0 < filter_hz < fs_hz / 2:
        raise ValueError(f"filter_hz must be in (0, fs/2 = {fs_hz / 2:g} Hz), got {filter_hz}")
    sos = butter(4, filter_hz, fs=fs_hz, output="sos")
    y_f = sosfiltfilt(sos, np.asarray(y_um, dtype=float))
    t = np.arange(y_f.size) / fs_hz
    return trajectories.from_samples(t, y_f, fs_hz=fs_hz).features()


@dataclass(frozen=True, eq=False)
class Dataset:
    """Features and targets for training.

    Attributes
    ----------
    X : numpy.ndarray, shape (N, 4)
        Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    U : numpy.ndarray, shape (N,)
        Target control (V).
    features : {'reference', 'output'}
        Where the features come from.
    n_runs : int
        Number of runs the samples were taken from.
    groups : numpy.ndarray of int, shape (N,), optional
        The trajectory (run) each sample comes from, for cross-validation on held-out
        trajectories (:func:`~piezo_opt.training.folds.group_folds`); None: one group.
    """

    X: np.ndarray
    U: np.ndarray
    features: str = "reference"
    n_runs: int = 1
    groups: np.ndarray | None = None

    def __post_init__(self) -> None:
        X = check_features(self.X)
        U = check_targets(self.U, X.shape[0])
        if self.features not in FEATURE_SOURCES:
            raise ValueError(f"features must be one of {FEATURE_SOURCES}, got {self.features!r}")
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "U", U)
        if self.groups is not None:
            g = np.asarray(self.groups)
            if g.shape != U.shape or g.dtype.kind not in "iu":
                raise ValueError(
                    f"groups must be one integer label per sample ({U.size}), got "
                    f"shape {g.shape} of {g.dtype}"
                )
            object.__setattr__(self, "groups", g.astype(int))

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return int(self.U.size)

    def per_group(self, n: int) -> Dataset:
        """Return at most ``n`` samples of each group, every k-th of its samples.

        A regular stride (k = ceil(size/n)) keeps the phases of a group made of whole periods
        near-equally weighted, where an uneven pick would not (see :func:`learning_samples`).

        Without groups the whole set is one group. Cross-validation on a cheaper subset
        keeps every trajectory's share this way.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        groups = np.zeros(self.n_samples, dtype=int) if self.groups is None else self.groups
        keep = []
        for g in np.unique(groups):
            idx = np.flatnonzero(groups == g)
            if idx.size > n:
                idx = idx[:: math.ceil(idx.size / n)]
            keep.append(idx)
        idx = np.concatenate(keep)
        return Dataset(self.X[idx], self.U[idx], self.features, self.n_runs, groups[idx])

    @classmethod
    def concatenate(cls, parts: Sequence[Dataset]) -> Dataset:
        """Stack data sets with the same feature source.

        The groups of the result keep the parts apart: a part without groups becomes one
        group, a part's own groups are renumbered after those of the parts before it.
        """
        if not parts:
            raise ValueError("no data sets to concatenate")
        sources = {p.features for p in parts}
        if len(sources) != 1:
            raise ValueError(f"cannot mix feature sources {sorted(sources)}")
        groups, offset = [], 0
        for p in parts:
            g = np.zeros(p.n_samples, dtype=int) if p.groups is None else p.groups
            _, g = np.unique(g, return_inverse=True)
            groups.append(offset + g)
            offset += int(g.max()) + 1 if g.size else 0
        return cls(
            np.vstack([p.X for p in parts]),
            np.concatenate([p.U for p in parts]),
            parts[0].features,
            sum(p.n_runs for p in parts),
            np.concatenate(groups),
        )

    @classmethod
    def from_signals(
        cls,
        *,
        t_s: np.ndarray,
        r_um: np.ndarray,
        u_v: np.ndarray,
        y_um: np.ndarray,
        reference_features: np.ndarray | None = None,
        features: str = "reference",
        filter_hz: float = 1000.0,
        select: np.ndarray | None = None,
        max_samples: int | None = None,
    ) -> Dataset:
        """Build a data set from the signals of one run.

        Parameters
        ----------
        t_s, r_um, u_v, y_um : numpy.ndarray
            Time (s), reference (µm), total control u_ff + u_fb (V) and measured position
            (µm) at each sample (y[k] measured at sample k, before u[k] acts).
        reference_features : numpy.ndarray, optional
            Analytic reference features (N×4); default numerical derivatives of ``r_um``.
        features : {'reference', 'output'}
            Feature source. With 'output', u[k] is paired with the features of y[k + 1],
            the position it produced.
        filter_hz : float, default 1000
            Low-pass corner for output features (Hz).
        select : numpy.ndarray of bool, optional
            Samples to keep (e.g. the steady-state part of the run).
        max_samples : int, optional
            Keep at most this many samples, evenly spread.

        Returns
        -------
        Dataset
            The samples.
        """
        t_s = np.asarray(t_s, dtype=float)
        # one rule for recorded times: fs from the median spacing, jitter up to JITTER_RTOL
        fs = SampleClock.from_times(t_s).check().fs_hz
        n = t_s.size
        if features == "reference":
            X = (
                np.asarray(reference_features, dtype=float)
                if reference_features is not None
                else trajectories.from_samples(t_s, r_um, fs_hz=fs).features()
            )
            U = np.asarray(u_v, dtype=float)
        elif features == "output":
            fy = output_features(y_um, fs, filter_hz)
            X = np.vstack([fy[1:], fy[-1:]])
            U = np.asarray(u_v, dtype=float)
            X, U = X[: n - 1], U[: n - 1]
        else:
            raise ValueError(f"features must be one of {FEATURE_SOURCES}, got {features!r}")
        keep = np.ones(U.size, dtype=bool) if select is None else np.asarray(select)[: U.size]
        idx = np.flatnonzero(keep)
        if max_samples is not None and idx.size > max_samples:
            idx = idx[np.linspace(0, idx.size - 1, max_samples).round().astype(int)]
        return cls(X[idx], U[idx], features, 1)

    @classmethod
    def from_result(
        cls,
        result: Any,
        *,
        skip_periods: int = 1,
        u_v: np.ndarray | None = None,
        **kwargs: Any,
    ) -> Dataset:
        """Build a data set from a closed-loop ``TrackingResult``.

        Parameters
        ----------
        result : TrackingResult
            The run; its measured y is used (as on a real stage) and, for reference
            features, the trajectory's analytic derivatives.
        skip_periods : int, default 1
            Periods of a periodic reference dropped at the start (transient).
        u_v : numpy.ndarray, optional
            Targets to learn, one per sample (V); default the run's applied control ``u``
            (the paper's total control ``u_ff + u_fb``).
        **kwargs
            ``features`` and ``filter_hz`` of :meth:`from_signals`; ``max_samples``, the
            most samples kept, chosen by :func:`learning_samples` (whole periods of a
            periodic reference).
        """
        traj = result.trajectory
        max_samples = kwargs.pop("max_samples", None)
        select = np.zeros(traj.t.size, dtype=bool)
        select[learning_samples(traj, skip_periods, max_samples)] = True
        return cls.from_signals(
            t_s=traj.t,
            r_um=traj.r,
            u_v=result.u if u_v is None else u_v,
            y_um=result.y,
            reference_features=traj.features(),
            select=select,
            **kwargs,
        )

    @classmethod
    def from_recorded(cls, run: RecordedRun, **kwargs: Any) -> Dataset:
        """Build a data set from a recorded CSV run (``io.read_run_csv``).

        Reference features are numerical derivatives of the recorded reference.
        """
        return cls.from_signals(t_s=run.t_s, r_um=run.r_um, u_v=run.u_v, y_um=run.y_um, **kwargs)


def training_runs(
    plant: Any,
    feedback: Any,
    *,
    freqs_hz: Sequence[float] = TABLE3_FREQS_HZ,
    samples_per_freq: int = 5000,
    feedforward: Any = None,
    seed: int | None = 0,
    reference_um: tuple[float, float] | None = None,
) -> list[Any]:
    """Closed-loop runs tracking the Table III sines, long enough for the requested data.

    Parameters
    ----------
    plant : Plant
        The stage (any Plant).
    feedback : Feedback
        Feedback law (e.g. the designed PID).
    freqs_hz : sequence of float, default (1, 10, 50, 100)
        Sine frequencies (Hz).
    samples_per_freq : int, default 5000
        Steady-state samples wanted per frequency (after the first period).
    feedforward : optional
        Feedforward during the runs (None: feedback only, the paper's first run).
    seed : int, optional
        Noise seed.
    reference_um : (float, float), optional
        Span ``(low, high)`` of the sines (µm); default the Table III 10–90 µm.

    Returns
    -------
    list of TrackingResult
        One run per frequency.
    """
    lo, hi = REFERENCE_RANGE_UM if reference_um is None else reference_um
    span = hi - lo
    runs = []
    for f in freqs_hz:
        per = max(1, math.floor(plant.fs / f + 0.5))
        n_periods = 1 + max(1, math.ceil(samples_per_freq / per))
        traj = trajectories.sine(
            f,
            offset_um=0.5 * (lo + hi),
            amplitude_um=0.5 * span,
            n_periods=n_periods,
            fs_hz=plant.fs,
            stroke_um=(min(0.0, lo - span), max(100.0, hi + span)),
        )
        runs.append(simulate(plant, traj, feedforward, feedback, seed=seed))
    return runs


def dataset_from_runs(
    runs: Sequence[Any], *, samples_per_run: int | None = 5000, **kwargs: Any
) -> Dataset:
    """Concatenate the steady-state samples of closed-loop runs into one data set.

    Parameters
    ----------
    runs : sequence of TrackingResult
        Runs, e.g. from :func:`training_runs`.
    samples_per_run : int, optional
        Samples kept per run, evenly spread (None keeps all).
    **kwargs
        ``features`` and ``filter_hz`` of :meth:`Dataset.from_signals`.
    """
    return Dataset.concatenate(
        [Dataset.from_result(r, max_samples=samples_per_run, **kwargs) for r in runs]
    )
