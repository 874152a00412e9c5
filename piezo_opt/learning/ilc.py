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
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from piezo_opt.closed_loop import TrackingResult, simulate
from piezo_opt.control.identification import identify_loop
from piezo_opt.learning.curve import LearningCurve, RunRecord
from piezo_opt.learning.filter import LearningFilter, design_learning_filter, loop_ps
from piezo_opt.learning.harmonic_session import HarmonicRule
from piezo_opt.learning.periodic import period_samples, tile_period
from piezo_opt.plant.protocol import input_range_v
from piezo_opt.seeding import run_seed, scoring_seed

__all__ = [
    "ILC_METHODS",
    "LEARNING_MODE_SHIFT",
    "PeriodicILC",
    "filter_for_trajectory",
    "filtered_target",
    "identified_loop_models",
    "predicted_contraction",
]


#: Smallest relative mode-frequency uncertainty (±) the model set of an identified loop covers
#: for the learning filter: the identification of one unit measures its mode to ~0.2 %
#: (the built-in stage: 2103 Hz for 2100 Hz), and 1 % leaves room for the drift of a session.
#: The loop design covers much more (unit-to-unit spread, load), which would keep Q below the
#: mode; the learning filter is for the unit it was identified on.
LEARNING_MODE_SHIFT = 0.01


#: Learning rules of :class:`PeriodicILC`.
ILC_METHODS = ("harmonic", "filter")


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


class PeriodicILC:
    """Plain periodic ILC of ``u_ff`` with feedback (``ILC+FB``).

    Run 1 uses feedback only (or ``u_ff0``); after each run the feedforward table of one
    period is learned from that run and repeated over the record. No network: this is the
    model-based learning a control engineer would try, the reference the learned network is
    judged against. Every run draws its own sensor noise (:func:`~piezo_opt.seeding.run_seed`
    of the session's seed and the run), as a real sensor does.

    Two learning rules (``method``):

    - ``'harmonic'`` (the default): noise-aware learning per harmonic with a contraction
      monitor that refits the loop's mode from the runs when the error grows
      (:class:`~piezo_opt.learning.harmonic.HarmonicLearning`), plus the ramp that cancels the
      scored period's mean error (:class:`~piezo_opt.learning.harmonic_session.DriftCompensation`),
      as ``rule`` says (:class:`~piezo_opt.learning.harmonic_session.HarmonicRule`: over the loop
      identified on the plant unless it gives one);
    - ``'filter'``: the fixed filter :func:`filtered_target` of ``learning_filter`` or of the
      filter designed over ``loop_models`` (docs/design.md §8).

    A run worse than run 1 by more than ``rise_tol`` (``'harmonic'``) or than the best run
    so far (``'filter'``) stops learning and restores the best run's table for the remaining
    runs.

    Parameters
    ----------
    n_runs : int, default 10
        Runs in the session (run 1 included); the feedforward after the last run is
        ``feedforward_``.
    method : {'harmonic', 'filter'}, optional
        The learning rule; default ``'filter'`` when ``learning_filter`` or ``loop_models``
        is given, else ``'harmonic'``.
    rule : HarmonicRule, optional
        ``'harmonic'``: the loop, σ, settings and ramp of the rule; default
        ``HarmonicRule()`` (everything from the plant).
    loop_models : sequence of control.LTI, optional
        ``'filter'``: models u (V) → y (µm) of the loop, nominal first; default identified on
        the plant (:func:`identified_loop_models`).
    learning_filter : LearningFilter, optional
        ``'filter'``: use this filter instead of designing one from ``loop_models``.
    gammas : sequence of float, default (1.0, 0.5)
        ``'filter'``: candidate learning gains γ (-).
    margin : float, default 0.9
        ``'filter'``: largest allowed predicted contraction (-).
    rise_tol : float or None, default 0.1
        Divergence guard (-); None learns after every run whatever happens.
    fresh_noise : bool, default True
        Draw each run's sensor noise from :func:`~piezo_opt.seeding.run_seed` of the
        session's seed and the run (a real sensor); False gives every run the session's seed,
        the one realisation release 0.2's studies learned on (``reproduce`` keeps it for its
        fixed-filter rows until they move to the harmonic rule; docs/design.md §8).

    Attributes
    ----------
    feedforward_ : numpy.ndarray
        The learned feedforward over the trajectory (V).
    filter_ : LearningFilter or None
        ``'filter'``: the filter used; ``filter_report_`` its design report (None when given).
    learning_ : HarmonicLearning or None
        ``'harmonic'``: the per-harmonic learning after the session (its monitor's events).
    session_ : HarmonicSession or None
        ``'harmonic'``: the session (the learning, the ramp ``ramp_v`` of the last run).
    curve_ : LearningCurve
        e_max, e_rms per run (µm).
    last_result_ : TrackingResult
        The last run.
    """

    def __init__(
        self,
        n_runs: int = 10,
        *,
        method: str | None = None,
        rule: HarmonicRule | None = None,
        loop_models: Sequence[Any] | None = None,
        learning_filter: LearningFilter | None = None,
        gammas: Sequence[float] = (1.0, 0.5),
        margin: float = 0.9,
        rise_tol: float | None = 0.1,
        fresh_noise: bool = True,
    ) -> None:
        self.n_runs = n_runs
        self.fresh_noise = fresh_noise
        if method is None:
            given = learning_filter is not None or loop_models is not None
            method = "filter" if given else "harmonic"
        self.method = method
        self.rule = rule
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
            The feedback law the learning was designed with (e.g. ``design.controller()``).
        u_ff0 : numpy.ndarray, optional
            Feedforward of run 1 (V, one value per sample); default zero.
        seed : int, optional
            The session's seed: run ``k`` draws its noise from
            :func:`~piezo_opt.seeding.run_seed` ``(seed, k)`` (``fresh_noise``), else every
            run from ``seed``.

        Returns
        -------
        LearningCurve
            One record per run (mode ``'ilc'``).
        """
        if not (isinstance(self.n_runs, (int, np.integer)) and self.n_runs >= 1):
            raise ValueError(f"n_runs must be a positive integer, got {self.n_runs!r}")
        if self.method not in ILC_METHODS:
            raise ValueError(f"method must be one of {ILC_METHODS}, got {self.method!r}")
        if self.method == "harmonic" and (
            self.learning_filter is not None or self.loop_models is not None
        ):
            raise ValueError(
                "learning_filter and loop_models belong to method='filter'; "
                "method='harmonic' takes rule=HarmonicRule(loop=...)"
            )
        t0 = time.perf_counter()
        u_range = input_range_v(plant)
        u_ff = np.zeros(trajectory.n_samples) if u_ff0 is None else np.asarray(u_ff0, float)
        rule = self._rule(plant, trajectory, feedback)
        records = []
        best = (math.inf, 0, u_ff)
        first = math.inf
        stopped, reason = None, "n_runs"
        for k in range(1, self.n_runs + 1):
            run_noise = run_seed(seed, k) if self.fresh_noise else seed
            res = simulate(plant, trajectory, u_ff, feedback, seed=run_noise)
            self.last_result_ = res
            e_rms = res.e_rms_um
            first = e_rms if k == 1 else first
            if e_rms < best[0]:
                best = (e_rms, k, u_ff)
            tol = self.rise_tol
            ref = first if self.method == "harmonic" else best[0]
            if stopped is None and tol is not None and e_rms > (1 + tol) * ref:
                stopped, reason, u_ff = k, "diverging", best[2]
            learned = stopped is None
            records.append(RunRecord.of_run(k, res, learned=learned))
            if learned:
                u_ff = np.clip(rule(res), *u_range)
        self.feedforward_ = u_ff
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
            settings=self._settings(),
        )
        return self.curve_

    def score(
        self, plant: Any, trajectory: Any, feedback: Any, *, seed: int | None = None
    ) -> TrackingResult:
        """Track the learned table once more, on noise no learning run of the session saw.

        The run after :meth:`run` with the same ``seed``: ``feedforward_`` played with the
        noise of :func:`~piezo_opt.seeding.scoring_seed` ``(seed)``, the session's score.
        """
        return simulate(plant, trajectory, self.feedforward_, feedback, seed=scoring_seed(seed))

    def _settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "n_runs": int(self.n_runs),
            "method": self.method,
            "rise_tol": self.rise_tol,
            "fresh_noise": bool(self.fresh_noise),
        }
        if self.method == "filter":
            out.update(
                gamma=self.filter_.gamma,
                q_cutoff_hz=self.filter_.q_cutoff_hz,
                margin=float(self.margin),
            )
        else:
            out.update(self.session_.report())
        return out

    def _rule(
        self, plant: Any, trajectory: Any, feedback: Any
    ) -> Callable[[TrackingResult], np.ndarray]:
        """Build the learning rule: a run's result → the next feedforward over the record (V)."""
        n_rec = trajectory.n_samples
        u_range = input_range_v(plant)
        if self.method == "filter":
            filt, report = self._filter(plant, trajectory, feedback)
            self.filter_, self.filter_report_, self.learning_ = filt, report, None
            self.session_ = None

            def by_filter(res: TrackingResult) -> np.ndarray:
                return tile_period(filtered_target(filt, res, u_range_v=u_range), n_rec)

            return by_filter
        rule = self.rule if self.rule is not None else HarmonicRule()
        session = rule.start(plant, trajectory, feedback)
        self.filter_, self.filter_report_, self.learning_ = None, None, session.learning
        self.session_ = session

        def by_harmonic(res: TrackingResult) -> np.ndarray:
            return tile_period(session.next_table(res), n_rec) + session.ramp_v

        return by_harmonic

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
