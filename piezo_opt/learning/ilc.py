"""Filtered run-to-run learning of ``u_ff`` on a periodic reference, and plain periodic ILC.

The learning target of docs/design.md §8: after a run in periodic steady state, the next
period's feedforward is

    u_ff ← Q·(u_ff + L·e) + mean(u_fb),

with ``L = γ·(P̂·Ŝ)⁻¹`` and ``Q`` of :func:`~piezo_opt.learning.filter.design_learning_filter`
applied per period in the DFT domain, ``e = r − y`` the *measured* error of the last period
(what a real stage gives) and the mean of the feedback's output moved into the feedforward
(the integrator holds the operating point; ``L`` is 0 at DC), clipped to the plant's input
range. :class:`PeriodicILC` applies it to a table of one period (plain ILC + feedback, the
reference a control engineer would try); the run-to-run learner's ``target='filtered'``
makes its network learn the same target (:mod:`~piezo_opt.learning.learner`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.control.identification import identify_loop
from piezo_opt.learning.curve import LearningCurve, RunRecord
from piezo_opt.learning.filter import LearningFilter, design_learning_filter, loop_ps
from piezo_opt.plant.protocol import input_range_v

__all__ = [
    "LEARNING_MODE_SHIFT",
    "PeriodicILC",
    "filter_for_trajectory",
    "filtered_target",
    "identified_loop_models",
    "period_samples",
    "predicted_contraction",
    "tile_period",
]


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


#: Smallest relative mode-frequency uncertainty (±) the model set of an identified loop covers
#: for the learning filter: the identification of one unit measures its mode to ~0.2 %
#: (the built-in stage: 2103 Hz for 2100 Hz), and 1 % leaves room for the drift of a session.
#: The loop design covers much more (unit-to-unit spread, load), which would keep Q below the
#: mode; the learning filter is for the unit it was identified on.
LEARNING_MODE_SHIFT = 0.01


def identified_loop_models(
    plant: Any, *, seed: int | None = 0, mode_shift: float = LEARNING_MODE_SHIFT
) -> list[Any]:
    """Identify a plant's loop and return the model set its learning filter is designed over.

    The plant is treated as a black box (:func:`~piezo_opt.control.identification.identify_loop`:
    a step, then multisines at three operating points, ~2 s of plant time on the built-in
    stage). The set spans the measured slopes and the mode shifted by ± the larger of
    ``mode_shift`` and the identification's own uncertainty (three standard deviations of the
    fitted mode frequency or its spread over the operating points).

    Parameters
    ----------
    plant : Plant
        Any Plant.
    seed : int, optional
        Seed of the identification experiments.
    mode_shift : float, default :data:`LEARNING_MODE_SHIFT`
        Smallest relative mode shift covered (±, -).

    Returns
    -------
    list of control.StateSpace
        Discrete models u (V) → y (µm), nominal first.
    """
    return list(identify_loop(plant, seed=seed, min_mode_shift=mode_shift).models().values())


def filter_for_trajectory(
    trajectory: Any,
    loop_models: Sequence[Any],
    feedback: Any,
    *,
    gammas: Sequence[float] = (1.0, 0.5),
    margin: float = 0.9,
) -> tuple[LearningFilter, dict[str, Any]]:
    """Design the learning filter for one period of a trajectory over a loop's model set.

    Parameters
    ----------
    trajectory : Trajectory
        Periodic reference; its period must be a whole number of samples.
    loop_models : sequence of control.LTI
        Discrete models u (V) → y (µm) at the trajectory's sample rate, nominal first.
    feedback : object
        The feedback law: a controller LTI, ``PIDGains``, or an object with
        ``transfer_function()`` or ``.gains``.
    gammas, margin
        As :func:`~piezo_opt.learning.filter.design_learning_filter`.

    Returns
    -------
    LearningFilter, dict
        The filter and its design report.
    """
    n = period_samples(trajectory)
    return design_learning_filter(
        list(loop_models), feedback, trajectory.fs_hz, n, gammas=gammas, margin=margin
    )


def predicted_contraction(
    filt: LearningFilter, plant_models: Sequence[Any], feedback: Any
) -> tuple[np.ndarray, float]:
    """Return the convergence check of a learning filter on other plant models.

    The factor of harmonic ``k`` on a model ``P`` is ``|Q_k|·|1 − L_k·P·S|``, i.e.
    ``|Q|·|1 − γ·P·S/(P̂·Ŝ)|`` with the filter's own ``P̂·Ŝ`` (docs/design.md §8); the
    learned harmonics are those of :func:`~piezo_opt.learning.filter.design_learning_filter`
    (1 … below Nyquist). Below 1 at every harmonic, the iteration contracts monotonically
    on these models.

    Parameters
    ----------
    filt : LearningFilter
        The filter.
    plant_models : sequence of control.LTI
        Discrete models u (V) → y (µm), ``dt = 1/filt.fs_hz`` (e.g. one unit's models at its
        slope extremes, :func:`~piezo_opt.control.robust.slope_extreme_models`).
    feedback : object
        The feedback law the filter was designed with (LTI, ``PIDGains`` or an object with
        ``transfer_function()`` or ``.gains``).

    Returns
    -------
    per_harmonic : numpy.ndarray
        The maximum over the models of the factor at each learned harmonic
        ``k·fs/N``, ``k = 1 … (N − 1)//2`` (-).
    worst : float
        Its maximum (-).

    Raises
    ------
    ValueError
        For no models, a bad model or feedback, or a loop that is unstable on a model.
    """
    models = list(plant_models)
    if not models:
        raise ValueError("plant_models must hold at least one model")
    learned = np.arange(1, (filt.n_period - 1) // 2 + 1)
    freqs = filt.freqs_hz[learned]
    q, l_gain = filt.q_gain[learned], filt.l_gain[learned]
    factors = [q * np.abs(1.0 - l_gain * loop_ps(m, feedback, freqs, filt.fs_hz)) for m in models]
    per_harmonic = np.max(factors, axis=0)
    return per_harmonic, float(per_harmonic.max())


def _last_period(signal: np.ndarray, n: int) -> np.ndarray:
    return np.asarray(signal, dtype=float)[-n:]


def filtered_target(
    filt: LearningFilter,
    result: TrackingResult,
    *,
    u_range_v: tuple[float, float] | None = None,
) -> np.ndarray:
    """Return the next period's feedforward ``Q·(u_ff + L·e) + mean(u_fb)`` of a run (V).

    Parameters
    ----------
    filt : LearningFilter
        Filter for one period of the run's reference.
    result : TrackingResult
        The run; its last period is taken as periodic steady state, ``e`` is the measured
        error ``r − y`` (µm).
    u_range_v : tuple of float, optional
        ``(u_min, u_max)`` (V) the result is clipped to.

    Returns
    -------
    numpy.ndarray
        One period, ``filt.n_period`` samples (V), phase-aligned with the run's last period.
    """
    n = filt.n_period
    u_ff = _last_period(result.u_ff, n)
    e = _last_period(result.e_measured, n)
    dc_fb = float(np.mean(_last_period(result.u_fb, n)))
    nxt = filt.update(u_ff, e) + dc_fb
    if u_range_v is not None:
        lo, hi = u_range_v
        nxt = np.clip(nxt, lo, hi)
    return nxt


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


class PeriodicILC:
    """Plain periodic ILC of ``u_ff`` with feedback (``ILC+FB``), through the learning filter.

    Run 1 uses feedback only (or ``u_ff0``); after each run the feedforward table of one
    period becomes :func:`filtered_target` of that run, repeated over the record. No
    network: this is the model-based learning a control engineer would try, the reference
    the learned network is judged against. A run worse than the best so far by more than
    ``rise_tol`` stops learning and restores the best run's table for the remaining runs
    (a filter used on a plant outside its check, e.g. identified on another unit, grows the
    error by ~3× per run).

    Parameters
    ----------
    n_runs : int, default 10
        Runs in the session (run 1 included); the feedforward after the last run is
        ``feedforward_``.
    loop_models : sequence of control.LTI, optional
        Models u (V) → y (µm) of the loop, nominal first; default identified on the plant
        (:func:`identified_loop_models`).
    learning_filter : LearningFilter, optional
        Use this filter instead of designing one from ``loop_models``.
    gammas : sequence of float, default (1.0, 0.5)
        Candidate learning gains γ (-).
    margin : float, default 0.9
        Largest allowed predicted contraction (-).
    rise_tol : float or None, default 0.1
        Divergence guard (-): stop when e_rms exceeds the best run's by this fraction; None
        learns after every run whatever happens.

    Attributes
    ----------
    feedforward_ : numpy.ndarray
        The learned feedforward over the trajectory (V).
    filter_ : LearningFilter
        The filter used; ``filter_report_`` its design report (None when given).
    curve_ : LearningCurve
        e_max, e_rms per run (µm).
    last_result_ : TrackingResult
        The last run.
    """

    def __init__(
        self,
        n_runs: int = 10,
        *,
        loop_models: Sequence[Any] | None = None,
        learning_filter: LearningFilter | None = None,
        gammas: Sequence[float] = (1.0, 0.5),
        margin: float = 0.9,
        rise_tol: float | None = 0.1,
    ) -> None:
        self.n_runs = n_runs
        self.loop_models = loop_models
        self.learning_filter = learning_filter
        self.gammas = gammas
        self.margin = margin
        self.rise_tol = rise_tol

    def run(
        self,
        plant: Any,
        trajectory: Any,
        feedback: Any,
        *,
        u_ff0: np.ndarray | None = None,
        seed: int | None = None,
    ) -> LearningCurve:
        """Run ``n_runs`` closed-loop runs of ``trajectory``, learning ``u_ff`` between runs.

        Parameters
        ----------
        plant : Plant
            Any Plant.
        trajectory : Trajectory
            Periodic reference.
        feedback : Feedback
            The feedback law the filter was designed with (e.g. ``design.controller()``).
        u_ff0 : numpy.ndarray, optional
            Feedforward of run 1 (V, one value per sample); default zero.
        seed : int, optional
            Noise seed of every run.

        Returns
        -------
        LearningCurve
            One record per run (mode ``'ilc'``).
        """
        if not (isinstance(self.n_runs, (int, np.integer)) and self.n_runs >= 1):
            raise ValueError(f"n_runs must be a positive integer, got {self.n_runs!r}")
        t0 = time.perf_counter()
        filt, report = self._filter(plant, trajectory, feedback)
        u_range = input_range_v(plant)
        u_ff = np.zeros(trajectory.n_samples) if u_ff0 is None else np.asarray(u_ff0, float)
        records = []
        best = (math.inf, 0, u_ff)
        stopped, reason = None, "n_runs"
        for k in range(1, self.n_runs + 1):
            res = simulate(plant, trajectory, u_ff, feedback, seed=seed)
            self.last_result_ = res
            e_rms = res.e_rms_um
            if e_rms < best[0]:
                best = (e_rms, k, u_ff)
            tol = self.rise_tol
            if stopped is None and tol is not None and e_rms > (1 + tol) * best[0]:
                stopped, reason, u_ff = k, "diverging", best[2]
            learned = stopped is None
            records.append(
                RunRecord(
                    run=k,
                    e_max_um=res.e_max_um,
                    e_rms_um=e_rms,
                    e_max_measured_um=res.e_max_measured_um,
                    e_rms_measured_um=res.e_rms_measured_um,
                    n_saturated=int(res.n_saturated),
                    learned=learned,
                )
            )
            if learned:
                nxt = filtered_target(filt, res, u_range_v=u_range)
                u_ff = tile_period(nxt, trajectory.n_samples)
        self.feedforward_ = u_ff
        self.filter_, self.filter_report_ = filt, report
        self.curve_ = LearningCurve(
            runs=tuple(records),
            trajectory=getattr(trajectory, "name", ""),
            mode="ilc",
            features="reference",
            triggered_at_run=1,
            stopped_at_run=stopped,
            stop_reason=reason,
            best_run=int(np.argmin([r.e_rms_um for r in records]) + 1),
            wall_time_s=time.perf_counter() - t0,
            settings={
                "n_runs": int(self.n_runs),
                "gamma": filt.gamma,
                "q_cutoff_hz": filt.q_cutoff_hz,
                "margin": float(self.margin),
                "rise_tol": self.rise_tol,
            },
        )
        return self.curve_

    def _filter(
        self, plant: Any, trajectory: Any, feedback: Any
    ) -> tuple[LearningFilter, dict[str, Any] | None]:
        if self.learning_filter is not None:
            filt = self.learning_filter
            if filt.n_period != period_samples(trajectory):
                raise ValueError(
                    f"learning_filter is for {filt.n_period} samples per period, the "
                    f"trajectory has {period_samples(trajectory)}"
                )
            return filt, None
        models = self.loop_models
        if models is None:
            models = identified_loop_models(plant)
        return filter_for_trajectory(
            trajectory, models, feedback, gammas=self.gammas, margin=self.margin
        )
