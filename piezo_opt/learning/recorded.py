"""One learning step from a run recorded on a stage with its own controller (``piezo-opt learn``).

The run is a CSV as read by :func:`piezo_opt.io.read_run_csv` (``t_s, r_um, u_ff_v, u_fb_v,
y_um``) whose reference repeats after a whole number of samples. The step is the one the
in-process :class:`~piezo_opt.learning.learner.RunToRunLearner` takes with
``target='filtered'`` (:meth:`~piezo_opt.learning.learner.RunToRunLearner.learn_step`): the
next period ``Q·(u_ff + L·e) + mean(u_fb)`` of docs/design.md §8, clipped to the input range,
learned by the network with the update law. The learning filter ``L``, ``Q`` is designed
for the run's period over a :class:`~piezo_opt.learning.loop_file.LearningLoop`: the
discrete models of the user's loop (plant models u V → y µm, nominal first, and the feedback
controller e µm → u V), saved as JSON (kind ``'learning_loop'``). :func:`learn_from_recorded`
returns the next network and the next feedforward table of one period
(:func:`write_feedforward_csv`), which the controller plays with row ``j`` at the samples
``k ≡ j (mod N)`` counted from the run's first row.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.io import (
    RecordedRun,
    csv_number,
    write_run_csv,
    write_table_csv,
)
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.learner import RunToRunLearner
from piezo_opt.learning.loop_file import LearningLoop
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import U_RANGE_V
from piezo_opt.signals.trajectories import Trajectory

__all__ = [
    "FEEDFORWARD_COLUMNS",
    "PERIOD_RTOL",
    "LearningStep",
    "learn_from_recorded",
    "periodic_features",
    "periodic_run",
    "play_table",
    "read_feedforward_csv",
    "record_learn_play",
    "reference_period",
    "write_feedforward_csv",
]

#: Columns of the feedforward table, in file order, with their units.
FEEDFORWARD_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_s", "s"),
    ("r_um", "µm"),
    ("u_ff_v", "V"),
    ("u_target_v", "V"),
)

#: The reference repeats after N samples when every sample differs from the one N before by
#: at most this fraction of its peak-to-peak range.
PERIOD_RTOL = 1e-5


# -- the run as a periodic tracking result ----------------------------------------------------
def reference_period(
    r_um: np.ndarray, fs_hz: float, *, period_s: float | None = None, name: str = "the run"
) -> int:
    """Return the samples in one period of a recorded reference.

    Parameters
    ----------
    r_um : numpy.ndarray
        The reference (µm), one value per sample.
    fs_hz : float
        Sample rate (Hz).
    period_s : float, optional
        The period (s); it must be a whole number of samples (within 1e-6 of a sample).
        Default: the smallest number of samples ``N ≥ 4`` after which the reference repeats.
    name : str
        The run, for messages (e.g. the file name).

    Returns
    -------
    int
        ``N``: every sample is within :data:`PERIOD_RTOL` of the reference's range of the
        sample ``N`` before, and the run holds at least two periods.

    Raises
    ------
    ValueError
        For a constant reference, a period that is not a whole number of samples, a
        reference that does not repeat (naming the first row, 1-based, where it differs),
        or a run shorter than two periods.
    """
    r = np.asarray(r_um, dtype=float)
    span = float(np.ptp(r))
    if span == 0.0:
        raise ValueError(f"{name}: column 'r_um' is constant; the step needs a periodic reference")
    tol = PERIOD_RTOL * span
    if period_s is not None:
        exact = float(period_s) * fs_hz
        n = round(exact)
        if not math.isclose(exact, n, rel_tol=0.0, abs_tol=1e-6):
            raise ValueError(
                f"{name}: the period {period_s:g} s at {fs_hz:g} Hz is {exact:.6g} samples, "
                "not a whole number"
            )
        if n < 4:
            raise ValueError(f"{name}: the period is {n} samples; at least 4 are needed")
    else:
        n = _smallest_period(r, tol)
        if n is None:
            raise ValueError(
                f"{name}: column 'r_um' does not repeat after a whole number of samples "
                "(within half the record); the step needs a periodic reference whose period "
                "is a whole number of samples (give --period-s to see where it differs)"
            )
    if r.size < 2 * n:
        raise ValueError(
            f"{name}: {r.size} rows hold less than two periods of {n} samples; record at "
            "least two (the first is left out as transient)"
        )
    diff = np.abs(r[n:] - r[:-n])
    bad = np.flatnonzero(diff > tol)
    if bad.size:
        k = int(bad[0]) + n
        raise ValueError(
            f"{name}: row {k + 1}, column 'r_um': the reference differs by {diff[bad[0]]:.6g} µm "
            f"from row {k + 1 - n}, one period ({n} samples) before ({bad.size} rows differ); "
            "it must repeat every period"
        )
    return n


def _smallest_period(r: np.ndarray, tol: float) -> int | None:
    """Smallest lag N in [4, len/2] after which ``r`` repeats within ``tol`` (µm), or None."""
    size = r.size
    lags = np.arange(4, size // 2 + 1)
    if lags.size == 0:
        return None
    # cheap screen on the first samples, then the full check of the survivors in order
    probe = min(8, size - lags[-1])
    ok = np.ones(lags.size, dtype=bool)
    for i in range(probe):
        ok &= np.abs(r[lags + i] - r[i]) <= tol
    for n in lags[ok]:
        if np.all(np.abs(r[n:] - r[:-n]) <= tol):
            return int(n)
    return None


def periodic_features(
    r_period: np.ndarray, fs_hz: float, band_hz: float | None = None
) -> np.ndarray:
    """Return [r, v, a, jerk] of one period by spectral differentiation (µm, µm/s, µm/s², µm/s³).

    ``r_period`` (µm) is one period of a periodic reference sampled at ``fs_hz`` (Hz); only
    its harmonics up to ``band_hz`` (Hz, default all below Nyquist) are differentiated.
    """
    n = r_period.size
    spec = np.fft.rfft(r_period)
    freqs = np.fft.rfftfreq(n, 1.0 / fs_hz)
    keep = np.ones(freqs.size, dtype=bool)
    if n % 2 == 0:
        keep[-1] = False  # the real Nyquist bin carries no phase: no derivative
    if band_hz is not None:
        keep &= freqs <= band_hz
    jw = 2j * np.pi * freqs * keep
    out = [r_period]
    for order in (1, 2, 3):
        out.append(np.fft.irfft(spec * jw**order, n=n))
    return np.column_stack(out)


def periodic_run(
    run: RecordedRun,
    *,
    period_s: float | None = None,
    band_hz: float | None = None,
) -> TrackingResult:
    """Return a recorded run as the periodic tracking result a learning step takes.

    The trajectory's time is ``k / fs`` from the run's first row; its features are those of
    one period of the recorded reference, differentiated spectrally (exact for a reference
    recorded to full precision) and repeated over the run. The applied feedback is
    ``u_fb_v``, the error the measured ``r − y``, the metrics window the last period.

    Parameters
    ----------
    run : RecordedRun
        The run (:func:`piezo_opt.io.read_run_csv`).
    period_s : float, optional
        The reference's period (s); default found from the reference
        (:func:`reference_period`).
    band_hz : float, optional
        Differentiate only the reference's harmonics up to this frequency (Hz), for a
        reference recorded with quantisation noise; default every harmonic below Nyquist.

    Returns
    -------
    TrackingResult
        With a periodic trajectory (``period_s = N / fs``).
    """
    fs = run.fs_hz
    n = reference_period(run.r_um, fs, period_s=period_s, name=run.name)
    size = run.r_um.size
    k0 = (size // n - 1) * n  # a whole period starting at a multiple of n
    feats = periodic_features(run.r_um[k0 : k0 + n], fs, band_hz)
    tiled = feats[np.arange(size) % n]
    traj = Trajectory(
        t=np.arange(size) / fs,
        r=tiled[:, 0],
        v=tiled[:, 1],
        a=tiled[:, 2],
        jerk=tiled[:, 3],
        fs_hz=fs,
        name=run.name,
        period_s=n / fs,
    )
    window = np.zeros(size, dtype=bool)
    window[-n:] = True
    return TrackingResult(
        trajectory=traj,
        y=run.y_um.copy(),
        y_true=None,
        u_ff=run.u_ff_v.copy(),
        u_fb=run.u_fb_v.copy(),
        u=run.u_v,
        n_saturated=0,
        window=window,
    )


# -- the step -----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LearningStep:
    """Result of one learning step from a recorded run.

    Attributes
    ----------
    network : RBFNetwork
        The next network.
    table : numpy.ndarray, shape (N, 4)
        One period of the next feedforward: ``t_s`` (s, from 0), ``r_um`` (µm),
        ``u_ff_v`` (the network's output on the reference, saturated to its output
        bounds, V) and ``u_target_v`` (the filtered target it learned, V); row ``j`` is
        played at the samples ``k ≡ j (mod N)`` counted from the run's first row.
    n_period : int
        Samples per period N.
    fs_hz : float
        Sample rate (Hz).
    e_rms_um, e_max_um : float
        Measured RMS and maximum error of the run's last period (µm).
    filter : LearningFilter
        The learning filter used.
    filter_report : dict
        Its design report.
    info : dict
        The learner's record of the step (loss before and after, V², rates, status).
    """

    network: RBFNetwork
    table: np.ndarray
    n_period: int
    fs_hz: float
    e_rms_um: float
    e_max_um: float
    filter: LearningFilter
    filter_report: dict[str, Any]
    info: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        """Plain-data summary: period, error, filter γ and Q cut-off, losses (JSON-ready)."""
        return {
            "n_period": self.n_period,
            "period_s": self.n_period / self.fs_hz,
            "fs_hz": self.fs_hz,
            "e_rms_um": self.e_rms_um,
            "e_max_um": self.e_max_um,
            "n_hidden": int(self.network.n_hidden),
            "filter_gamma": float(self.filter.gamma),
            "filter_q_cutoff_hz": float(self.filter.q_cutoff_hz),
            "max_contraction": float(self.filter_report["max_contraction"]),
            "loss_before_v2": float(self.info["loss_before_v2"]),
            "loss_after_v2": float(self.info["loss_after_v2"]),
            "status": int(self.info["status"]),
        }


def learn_from_recorded(
    run: RecordedRun,
    loop: LearningLoop,
    network: RBFNetwork | None = None,
    *,
    period_s: float | None = None,
    band_hz: float | None = None,
    n_hidden: int | Sequence[int] = 15,
    epochs: int = 300,
    samples_per_run: int = 2000,
    skip_periods: int = 1,
    u_range_v: tuple[float, float] = U_RANGE_V,
    seed: int = 0,
) -> LearningStep:
    """Take one learning step from a recorded run: the next network and feedforward table.

    Parameters
    ----------
    run : RecordedRun
        The run, its reference periodic with a whole number of samples per period.
    loop : LearningLoop
        The loop's models and controller; its ``dt_s`` must be the run's sample period.
    network : RBFNetwork, optional
        The network that produced the run's ``u_ff`` (its scaling and bounds are kept).
        None: the first step, from a run with feedback only; a network of ``n_hidden``
        nodes is initialised on the run as the in-process learner does.
    period_s, band_hz
        As :func:`periodic_run`.
    n_hidden : int or sequence of int, default 15
        Nodes of the first step's network (candidates: chosen as the learner does).
    epochs : int, default 300
        Steps of the per-run update law.
    samples_per_run : int, default 2000
        Samples of the run learned from, evenly spread after ``skip_periods``.
    skip_periods : int, default 1
        Leading periods left out (transient).
    u_range_v : (float, float), default (0, 10)
        Input range (V) the target is clipped to.
    seed : int, default 0
        Seed of the first step's initialisation.

    Returns
    -------
    LearningStep
        The next network, the table and the step's figures.

    Raises
    ------
    ValueError
        For a sample period other than the loop's, a reference that is not periodic, a run
        shorter than ``skip_periods`` + 1 periods, a network for other features, or a loop
        on which no learning filter contracts.
    """
    fs = run.fs_hz
    if not math.isclose(1.0 / fs, loop.dt_s, rel_tol=1e-6):
        raise ValueError(
            f"{run.name}: sampled at dt = {1.0 / fs:.6g} s ({fs:.6g} Hz), the loop model at "
            f"dt_s = {loop.dt_s:.6g} s ({loop.fs_hz:.6g} Hz): record the run at the loop's "
            "sample rate or give the loop's models at the run's"
        )
    result = periodic_run(run, period_s=period_s, band_hz=band_hz)
    n = round(result.trajectory.period_s * fs)
    if run.r_um.size < (skip_periods + 1) * n:
        raise ValueError(
            f"{run.name}: {run.r_um.size} rows hold less than skip_periods + 1 = "
            f"{skip_periods + 1} periods of {n} samples"
        )
    filt, report = loop.design_filter(n)
    learner = RunToRunLearner(
        n_hidden,
        target="filtered",
        epochs=epochs,
        samples_per_run=samples_per_run,
        skip_periods=skip_periods,
        network=network,
        seed=seed,
    )
    nxt, info = learner.learn_step(result, learning_filter=filt, u_range_v=u_range_v)
    # phase j of the table is sample k ≡ j (mod n); the target is aligned with the last period
    target = np.roll(info["target_v"], (run.r_um.size - n) % n)
    feats = result.trajectory.features()[:n]
    u_ff = np.clip(nxt.predict(feats), *nxt.output_bounds)
    table = np.column_stack([np.arange(n) / fs, feats[:, 0], u_ff, target])
    e = result.e_measured[result.window]
    return LearningStep(
        network=nxt,
        table=table,
        n_period=n,
        fs_hz=fs,
        e_rms_um=float(np.sqrt(np.mean(e**2))),
        e_max_um=float(np.max(np.abs(e))),
        filter=filt,
        filter_report=report,
        info=info,
    )


def write_feedforward_csv(path: str | os.PathLike, step: LearningStep) -> Path:
    """Write a step's feedforward table as CSV (header ``t_s,r_um,u_ff_v,u_target_v``), atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination file.
    step : LearningStep
        The step (:func:`learn_from_recorded`).

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    columns = [c for c, _ in FEEDFORWARD_COLUMNS]
    return write_table_csv(path, columns, step.table, what="feedforward table")


def read_feedforward_csv(path: str | os.PathLike) -> np.ndarray:
    """Read a feedforward table written by :func:`write_feedforward_csv`.

    Parameters
    ----------
    path : str or os.PathLike
        CSV file with the columns of :data:`FEEDFORWARD_COLUMNS`.

    Returns
    -------
    numpy.ndarray, shape (N, 4)
        ``t_s`` (s), ``r_um`` (µm), ``u_ff_v`` (V), ``u_target_v`` (V) per row.

    Raises
    ------
    ValueError
        For another header, or a value that is not a finite number (naming row and column).
    """
    path = Path(path)
    lines = path.read_text().splitlines()
    header = [h.strip() for h in lines[0].split(",")] if lines else []
    expected = [c for c, _ in FEEDFORWARD_COLUMNS]
    if header != expected:
        raise ValueError(f"{path}: header {header} is not {expected}")
    rows = []
    for i, line in enumerate(lines[1:], start=1):
        cells = line.split(",")
        if len(cells) != len(expected):
            raise ValueError(f"{path}: row {i} has {len(cells)} values, expected {len(expected)}")
        rows.append(
            [csv_number(path, i, col, cell) for col, cell in zip(expected, cells, strict=True)]
        )
    if len(rows) < 4:
        raise ValueError(f"{path}: needs at least 4 rows (one period), found {len(rows)}")
    return np.array(rows)


def play_table(table: np.ndarray, n_samples: int) -> np.ndarray:
    """Return a table's ``u_ff_v`` over a run: sample ``k`` gets row ``k mod N`` (V)."""
    u = np.asarray(table, dtype=float)[:, 2]
    return u[np.arange(int(n_samples)) % u.size]


def record_learn_play(
    plant: Any,
    trajectory: Any,
    feedback: Any,
    learn: Callable[[Path, Path | None, Path, Path], Any],
    workdir: str | os.PathLike,
    *,
    n_runs: int,
    seed: int | None = None,
) -> list[TrackingResult]:
    """Drive a plant in the loop record → learn → play, the learning step on files.

    Run 1 uses feedback only. After each run but the last, the run is written as a recorded
    run CSV (``run<k>.csv``, the measured y, as a real stage records it) and
    ``learn(run_csv, model_json_or_None, next_json, next_table_csv)`` takes the learning
    step (e.g. ``piezo-opt learn`` through :func:`piezo_opt.cli.main`); the next run plays
    the table it wrote (:func:`play_table`) and the next step starts from its network.

    Parameters
    ----------
    plant : Plant
        Any Plant.
    trajectory : Trajectory
        The periodic reference of every run.
    feedback : Feedback
        The loop's feedback law.
    learn : callable
        The learning step on files; it must write the network and the table.
    workdir : str or os.PathLike
        Folder of the files (created).
    n_runs : int
        Runs (run 1 included).
    seed : int, optional
        Noise seed of every run.

    Returns
    -------
    list of TrackingResult
        The runs, in order.
    """
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    results: list[TrackingResult] = []
    u_ff: np.ndarray | None = None
    model: Path | None = None
    for k in range(1, int(n_runs) + 1):
        res = simulate(plant, trajectory, u_ff, feedback, seed=seed)
        results.append(res)
        if k == n_runs:
            break
        run_csv = write_run_csv(work / f"run{k}.csv", RecordedRun.from_result(res, name=f"run{k}"))
        out, table = work / f"net{k + 1}.json", work / f"ff{k + 1}.csv"
        learn(run_csv, model, out, table)
        model = out
        u_ff = play_table(read_feedforward_csv(table), trajectory.n_samples)
    return results
