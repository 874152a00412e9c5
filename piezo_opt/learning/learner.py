"""Run-to-run learning (the paper's Algorithm 2): the learner of the RBF feedforward.

:class:`RunToRunLearner` is the paper's Algorithm 2 on any Plant, each run simulated by
:func:`piezo_opt.closed_loop.simulate`: run 1 with feedback only (or a given offline
network); after each run the network learns a target from that run with the online update
law (:mod:`~piezo_opt.learning.law`) and the next run uses it. A trigger starts learning
only when the tracking error exceeds a threshold (the paper's unknown-trajectory case) and a
stopping rule ends it. The learning curve (e_max, e_rms per run, µm) comes back as a
:class:`~piezo_opt.learning.curve.LearningCurve`. Its hyper-parameters are one
:class:`~piezo_opt.learning.settings.LearnerSettings`; independent sessions run together
with :func:`~piezo_opt.learning.sessions.run_sessions`. Why the learner is built as it is:
docs/design.md §8.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.blas import single_threaded_blas
from piezo_opt.closed_loop import simulate
from piezo_opt.learning.curve import LearningCurve, RunRecord
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.harmonic_session import HarmonicRule, HarmonicSession
from piezo_opt.learning.ilc import filter_for_trajectory, filtered_target, identified_loop_models
from piezo_opt.learning.law_evaluators import learn_samples
from piezo_opt.learning.periodic import period_samples, tile_period
from piezo_opt.learning.settings import INITS, MODES, TARGETS, LearnerSettings
from piezo_opt.models.memory import MemoryRBFNetwork, MemoryTail
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import U_RANGE_V
from piezo_opt.plant.protocol import input_range_v
from piezo_opt.rbf.core import rbf_forward, theta_slices, unpack_theta
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.seeding import run_seed
from piezo_opt.training.dataset import Dataset
from piezo_opt.training.init import initial_theta

__all__ = [
    "HIDDEN_TOLERANCE",
    "INITS",
    "MODES",
    "TARGETS",
    "LearnerSettings",
    "RunToRunLearner",
    "hidden_candidates",
]

#: A candidate node count is kept when its predicted tracking error is at most this factor
#: times the best candidate's (the smallest such J wins).
HIDDEN_TOLERANCE = 1.2

STOP_REASONS = ("converged", "diverging", "n_runs", "not_triggered")


def hidden_candidates(candidates: Sequence[int], n_phases: int) -> tuple[int, ...]:
    """Return the node counts worth trying on a period of ``n_phases`` distinct samples.

    Each candidate J is reduced to ``min(J, n_phases)``: a period of N samples holds N
    distinct feature points, and more nodes than that only repeat them, while N nodes
    carry any table of one period. Duplicates after the reduction are dropped; the order
    is kept.

    Parameters
    ----------
    candidates : sequence of int
        Candidate node counts J (≥ 1).
    n_phases : int
        Distinct samples the network is fitted on (one period's, ≥ 1).

    Returns
    -------
    tuple of int
        The reduced candidates, each at most ``n_phases``.

    Raises
    ------
    ValueError
        If ``n_phases`` is not a positive integer.
    """
    if not (isinstance(n_phases, (int, np.integer)) and n_phases >= 1):
        raise ValueError(f"n_phases must be a positive integer, got {n_phases!r}")
    out: list[int] = []
    for j in candidates:
        k = min(int(j), int(n_phases))
        if k not in out:
            out.append(k)
    return tuple(out)


@dataclass
class _SessionState:
    """Mutable state of one learning session (:meth:`RunToRunLearner.run`).

    ``settings`` are the learner's, validated at the start; ``best`` is (lowest e_rms (µm),
    its run, the θ that run used, the scaling it used).
    """

    settings: LearnerSettings
    scaler: FeatureScaler | None
    theta: np.ndarray | None
    rng: np.random.Generator
    active: bool
    triggered: int | None
    best: tuple[float, int, np.ndarray | None, FeatureScaler | None]
    stopped: int | None = None
    reason: str = "n_runs"
    last_learned_rms: float | None = None
    refit_pending: bool = False
    filter: LearningFilter | None = None
    u_range_v: tuple[float, float] | None = None
    last_target: np.ndarray | None = None
    hidden_choice: dict[str, Any] | None = None
    base_u: np.ndarray | None = None
    base_features: np.ndarray | None = None
    session: HarmonicSession | None = None
    features: np.ndarray | None = None
    first_rms: float | None = None


class RunToRunLearner:
    """Run-to-run learning of the RBF feedforward (the paper's Algorithm 2) on any Plant.

    Run 1 uses feedback only (or the given ``network``). After a run whose RMS error has
    reached ``trigger_um`` (default: after every run), the network learns a target from that
    run with the online update law and the next run uses the new feedforward. The target
    (``target``) is either the filtered feedforward ``Q·(u_ff + L·e) + mean(u_fb)`` of
    docs/design.md §8, clipped to the plant's input range, whose learning filter
    ``L = γ·(P̂·Ŝ)⁻¹``, ``Q`` is designed over the loop's model set so that the iteration
    contracts (:func:`~piezo_opt.learning.ilc.filter_for_trajectory`); or, as the paper's
    Algorithm 2 writes it, the total control U = u_ff + u_fb of the run, an ILC whose
    learning filter is the feedback controller (``e ← S·e``), which amplifies every harmonic
    where ``|S| > 1``. Learning stops for good when e_rms changes by less than ``rtol``
    between two runs ('converged') or when a run is worse than the best so far by more than
    ``rise_tol`` ('diverging': the best run's network is restored). Every one of the
    ``n_runs`` runs is simulated, so the curve always has ``n_runs`` entries.

    scikit-learn conventions: the constructor only stores the hyper-parameters
    (``get_params``/``set_params`` round-trip them); they are validated as one frozen
    :class:`~piezo_opt.learning.settings.LearnerSettings` (``settings``) when a session
    starts; the fitted attributes end in ``_``.

    Parameters
    ----------
    n_hidden : int or sequence of int, default 15
        Hidden nodes J, or candidates (also positional).
    **hyper_parameters
        The other fields of :class:`~piezo_opt.learning.settings.LearnerSettings`, by
        keyword, with the same defaults: ``target``, ``loop_models``, ``learning_filter``,
        ``mode``, ``epochs``, ``eta``, ``step_fraction``, ``lam``, ``features``,
        ``trigger_um`` (µm), ``rtol``, ``rise_tol``, ``n_runs``, ``samples_per_run``,
        ``skip_periods``, ``init``, ``network``, ``width_bounds``, ``output_bounds`` (V),
        ``compress``, ``filter_hz`` (Hz), ``base``, ``rule``, ``fresh_noise``, ``seed``. Their
        meaning and units are documented there.

    Attributes
    ----------
    network_ : RBFNetwork or None
        The network after the session (the best run's if learning diverged); None when
        there was neither a start network nor a learning run. With ``base`` the residual.
    feedforward_ : RBFNetwork, MemoryRBFNetwork or None
        What the session's feedforward is: ``network_``, or with ``base`` the
        :class:`~piezo_opt.models.memory.MemoryRBFNetwork` of ``base`` and ``network_``.
    ramp_v_ : numpy.ndarray or None
        With the noise-aware target, the ramp over the record the next run adds to
        ``feedforward_`` (V, :class:`~piezo_opt.learning.harmonic_session.DriftCompensation`); else
        None.
    curve_ : LearningCurve
        The learning curve of the last session.
    last_result_ : TrackingResult
        The last run.
    """

    def __init__(
        self,
        n_hidden: int | Sequence[int] = 15,
        *,
        target: str = "filtered",
        loop_models: Sequence[Any] | None = None,
        learning_filter: LearningFilter | None = None,
        mode: str = "per-run",
        epochs: int = 300,
        eta: str | Sequence[float] = "auto",
        step_fraction: float = 0.5,
        lam: float | Sequence[float] = 1e-6,
        features: str = "reference",
        trigger_um: float | None = None,
        rtol: float = 0.01,
        rise_tol: float = 0.1,
        n_runs: int = 10,
        samples_per_run: int = 2000,
        skip_periods: int = 1,
        init: str = "least-squares",
        network: RBFNetwork | None = None,
        width_bounds: Sequence[float] | None = None,
        output_bounds: Sequence[float] | None = None,
        compress: str = "linear",
        filter_hz: float = 1000.0,
        base: MemoryTail | None = None,
        rule: HarmonicRule | None = None,
        fresh_noise: bool = True,
        seed: int = 0,
    ) -> None:
        self.n_hidden = n_hidden
        self.target = target
        self.loop_models = loop_models
        self.learning_filter = learning_filter
        self.mode = mode
        self.epochs = epochs
        self.eta = eta
        self.step_fraction = step_fraction
        self.lam = lam
        self.features = features
        self.trigger_um = trigger_um
        self.rtol = rtol
        self.rise_tol = rise_tol
        self.n_runs = n_runs
        self.samples_per_run = samples_per_run
        self.skip_periods = skip_periods
        self.init = init
        self.network = network
        self.width_bounds = width_bounds
        self.output_bounds = output_bounds
        self.compress = compress
        self.filter_hz = filter_hz
        self.base = base
        self.rule = rule
        self.fresh_noise = fresh_noise
        self.seed = seed

    # -- hyper-parameters -------------------------------------------------------------------
    @classmethod
    def _param_names(cls) -> list[str]:
        return [n for n in inspect.signature(cls.__init__).parameters if n != "self"]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Hyper-parameters as set, by name: ``RunToRunLearner(**get_params())`` is a copy.

        The values are those given (the start network, the loop models and ``base`` as the
        objects themselves); ``deep`` is accepted for scikit-learn compatibility. The plain-
        data record a learning curve keeps is ``settings.summary()``.
        """
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params: Any) -> RunToRunLearner:
        """Set hyper-parameters by name (scikit-learn); an unknown name raises ``ValueError``.

        Returns
        -------
        RunToRunLearner
            ``self``.
        """
        names = self._param_names()
        unknown = sorted(set(params) - set(names))
        if unknown:
            raise ValueError(
                f"unknown RunToRunLearner hyper-parameter(s) {unknown}; valid: {names}"
            )
        for name, value in params.items():
            setattr(self, name, value)
        return self

    @property
    def settings(self) -> LearnerSettings:
        """The hyper-parameters as one validated, frozen :class:`LearnerSettings`.

        Raises
        ------
        ValueError
            Naming the first invalid hyper-parameter.
        """
        return LearnerSettings(**self.get_params())

    @classmethod
    def from_settings(cls, settings: LearnerSettings) -> RunToRunLearner:
        """Return a learner with the hyper-parameters of ``settings``."""
        if not isinstance(settings, LearnerSettings):
            raise TypeError(f"settings must be LearnerSettings, got {type(settings).__name__}")
        return cls(**{name: getattr(settings, name) for name in LearnerSettings.names()})

    # -- the session --------------------------------------------------------------------------
    def run(
        self,
        plant: Any,
        trajectory: Any,
        feedback: Any = None,
        *,
        seed: int | None = None,
    ) -> LearningCurve:
        """Run ``n_runs`` closed-loop runs of ``trajectory``, learning between runs.

        Parameters
        ----------
        plant : Plant
            Any Plant (the built-in stage runs compiled).
        trajectory : Trajectory
            Reference tracked in every run.
        feedback : Feedback, optional
            Feedback law, e.g. ``design_for_stage(stage).controller()``.
        seed : int, optional
            Noise seed of every run (``closed_loop.simulate``).

        Returns
        -------
        LearningCurve
            e_max and e_rms per run (µm); also stored as ``curve_``, the network as
            ``network_``.
        """
        # one OpenBLAS thread: the eigenvalues of the learning rates and the least squares of
        # the start are much faster so on a busy machine, and the results do not depend on
        # the machine's thread count
        with single_threaded_blas():
            return self._run(plant, trajectory, feedback, seed=seed)

    def _run(self, plant: Any, trajectory: Any, feedback: Any, *, seed: int | None) -> Any:
        """Run the session of :meth:`run` (its LearningCurve) with the BLAS settings as they are."""
        s = self.settings
        t_start = time.perf_counter()
        state = _start(s, trajectory)
        if s.target == "filtered":
            state.u_range_v = input_range_v(plant)
            if s.learning_filter is not None or s.loop_models is not None:
                state.filter = _filter(s, plant, trajectory, feedback)
            else:
                if feedback is None:
                    raise ValueError("target='filtered' needs the feedback the loop closes")
                rule = s.rule if s.rule is not None else HarmonicRule()
                state.session = rule.start(plant, trajectory, feedback, seed=s.seed)
        records: list[RunRecord] = []
        for k in range(1, s.n_runs + 1):
            noise = run_seed(seed, k) if s.fresh_noise else seed
            res = simulate(plant, trajectory, _run_feedforward(state), feedback, seed=noise)
            records.append(_after_run(state, res, k))
            self.last_result_ = res
        if state.triggered is None:
            state.reason = "not_triggered"
        self.network_ = _final_network(state)
        self.feedforward_ = _combined(s, self.network_)
        self.ramp_v_ = None if state.session is None else state.session.ramp_v.copy()
        self.curve_ = LearningCurve(
            runs=tuple(records),
            trajectory=getattr(trajectory, "name", ""),
            mode=s.mode,
            features=s.features,
            triggered_at_run=state.triggered,
            stopped_at_run=state.stopped,
            stop_reason=state.reason,
            best_run=int(np.argmin([r.e_rms_um for r in records]) + 1),
            wall_time_s=time.perf_counter() - t_start,
            settings=_summary(state),
        )
        return self.curve_

    def learn_step(
        self,
        result: Any,
        *,
        learning_filter: LearningFilter | None = None,
        u_range_v: tuple[float, float] = U_RANGE_V,
    ) -> tuple[RBFNetwork, dict[str, Any]]:
        """Learn once from one run and return the network the next run uses.

        The step a session (:meth:`run`) takes after a learning run, without running the
        plant: from ``network`` (or, without one, a network initialised on the run as at a
        session's first learning run), the update law learns the run's target — with
        ``target='filtered'`` the next period ``Q·(u_ff + L·e) + mean(u_fb)`` clipped to
        ``u_range_v`` (docs/design.md §8). The stopping rules of a session are left to the
        caller.

        Parameters
        ----------
        result : TrackingResult
            The run (its measured y, u_ff, u_fb and a trajectory with the reference's
            features; periodic for target 'filtered').
        learning_filter : LearningFilter, optional
            The filter for one period of the run's reference (needed by target 'filtered'
            unless the learner's ``learning_filter`` is set).
        u_range_v : (float, float), default (0, 10)
            Input range (V) the filtered target is clipped to.

        Returns
        -------
        RBFNetwork
            The next network.
        dict
            The step's record: ``epochs``, ``loss_before_v2``, ``loss_after_v2`` (V²),
            ``eta``, ``status``, and with target 'filtered' ``target_v`` (the learned
            period, V, phase-aligned with the run's last period) and ``hidden_choice``
            when several node counts were candidates.
        """
        s = self.settings
        with single_threaded_blas():
            state = _start(s, result.trajectory)
            if s.target == "filtered":
                filt = learning_filter if learning_filter is not None else s.learning_filter
                if filt is None:
                    raise ValueError("target='filtered' needs the learning filter of the run")
                n = period_samples(result.trajectory)
                if filt.n_period != n:
                    raise ValueError(
                        f"the learning filter is for {filt.n_period} samples per period, the "
                        f"run's reference has {n}"
                    )
                state.filter, state.u_range_v = filt, tuple(float(v) for v in u_range_v)
            info = _learn_from_run(state, result)
        if state.last_target is not None:
            info["target_v"] = state.last_target
        if state.hidden_choice is not None:
            info["hidden_choice"] = state.hidden_choice
        return _make_network(s, state.theta, state.scaler), info


# -- the session's steps ---------------------------------------------------------------------
def _start(s: LearnerSettings, trajectory: Any) -> _SessionState:
    """State before run 1: the start network's θ and scaling, or none yet."""
    if s.network is not None:
        scaler: FeatureScaler | None = s.network.scaler_
        theta: np.ndarray | None = s.network.theta_.copy()
    else:
        scaler = None if s.features == "output" else _scaler(s, trajectory.features())
        theta = None
    active = s.trigger_um is None
    base_u = None if s.base is None else s.base.predict(trajectory)
    return _SessionState(
        settings=s,
        scaler=scaler,
        theta=theta,
        rng=np.random.default_rng(s.seed),
        active=active,
        triggered=1 if active else None,
        best=(math.inf, 0, theta, scaler),
        refit_pending=s.network is not None and s.init == "refit",
        base_u=base_u,
        base_features=None if base_u is None else trajectory.features(),
        features=trajectory.features(),
    )


def _filter(s: LearnerSettings, plant: Any, trajectory: Any, feedback: Any) -> LearningFilter:
    """Return the learning filter of target 'filtered' for one period of ``trajectory``."""
    n = period_samples(trajectory)
    if s.learning_filter is not None:
        if s.learning_filter.n_period != n:
            raise ValueError(
                f"learning_filter is for {s.learning_filter.n_period} samples per "
                f"period, the trajectory has {n}"
            )
        return s.learning_filter
    if feedback is None:
        raise ValueError("target='filtered' needs the feedback the loop models close")
    models = s.loop_models
    if models is None:
        models = identified_loop_models(plant, seed=s.seed)
    filt, _ = filter_for_trajectory(trajectory, list(models), feedback)
    return filt


def _summary(state: _SessionState) -> dict[str, Any]:
    """Return the curve's record of the settings, with the filter's and the node count's choice."""
    settings = state.settings.summary()
    if state.filter is not None:
        settings["filter_gamma"] = float(state.filter.gamma)
        settings["filter_q_cutoff_hz"] = float(state.filter.q_cutoff_hz)
    if state.session is not None:
        settings["harmonic"] = state.session.report()
    if state.settings.fresh_noise:
        settings["fresh_noise"] = True
    if state.hidden_choice is not None:
        settings["hidden_choice"] = state.hidden_choice
    return settings


def _run_feedforward(state: _SessionState) -> Any:
    """Feedforward of the next run: the network, or ``base`` plus it, plus the ramp (V)."""
    s = state.settings
    net = None if state.theta is None else _make_network(s, state.theta, state.scaler)
    ramp = None if state.session is None else state.session.ramp_v
    if state.base_u is None and (ramp is None or not ramp.any()):
        return net
    u = np.zeros(state.features.shape[0]) if state.base_u is None else state.base_u
    if net is not None:
        u = u + net.predict(state.features)
    if ramp is not None:
        u = u + ramp
    lo, hi = state.u_range_v or U_RANGE_V
    return np.clip(u, lo, hi)


def _combined(s: LearnerSettings, network: RBFNetwork | None) -> Any:
    """Return the session's feedforward: ``network``, or the memory model of ``base`` and it."""
    if s.base is None:
        return network
    return MemoryRBFNetwork.from_parts(s.base, network, output_bounds=U_RANGE_V)


def _after_run(state: _SessionState, res: Any, k: int) -> RunRecord:
    """Record run k, update trigger and stopping rule, learn from it if still learning."""
    s = state.settings
    e_rms = res.e_rms_um
    rec = RunRecord.of_run(k, res)
    if e_rms < state.best[0]:
        theta = None if state.theta is None else state.theta.copy()
        state.best = (e_rms, k, theta, state.scaler)
    if state.stopped is None and not state.active and e_rms > s.trigger_um:
        state.active, state.triggered = True, k
    if state.stopped is not None or not state.active:
        return rec
    last = state.last_learned_rms
    state.first_rms = e_rms if state.first_rms is None else state.first_rms
    # the noise-aware target's monitor undoes a run that grew; the guard is for runs worse
    # than run 1 (the fixed filter's: worse than the best run)
    ref = state.first_rms if state.session is not None else state.best[0]
    if last is not None and e_rms > (1 + s.rise_tol) * ref:
        state.stopped, state.reason = k, "diverging"
        state.theta = None if state.best[2] is None else state.best[2].copy()
        state.scaler = state.best[3]
    elif last is not None and abs(e_rms - last) <= s.rtol * last:
        state.stopped, state.reason = k, "converged"
    else:
        info = _learn_from_run(state, res)
        rec = dataclasses.replace(rec, learned=True, **info)
        state.last_learned_rms = e_rms
    return rec


def _learn_from_run(state: _SessionState, res: Any) -> dict[str, Any]:
    """Learn from one run's data (scaling and start θ on first use); record fields."""
    s = state.settings
    data = _dataset(state, res)
    if state.refit_pending:
        state.scaler, state.theta, state.refit_pending = None, None, False
    if state.scaler is None:
        state.scaler = _scaler(s, data.X)
    x = state.scaler.transform(data.X)
    if state.theta is None:
        cands = s.candidates
        if len(cands) == 1:
            state.theta = _initial_theta(s, x, data.U, cands[0], state.rng)
        else:
            state.theta = _choose_hidden(state, res, x, data.U, cands)
    state.theta, info = learn_samples(
        state.theta,
        x,
        data.U,
        mode=s.mode,
        epochs=s.epochs,
        eta=s.eta,
        step_fraction=s.step_fraction,
        lam=s.lambdas,
        width_bounds=s.effective_width_bounds,
        output_bounds=s.effective_output_bounds,
    )
    return info


def _choose_hidden(
    state: _SessionState, res: Any, x: np.ndarray, u: np.ndarray, candidates: Sequence[int]
) -> np.ndarray:
    """Start θ of the candidate J whose fit residual costs the least tracking error.

    Each candidate is initialised on the run's samples (:func:`_initial_theta`); its
    residual over the run's last period, ``target − U_n``, moves the error by
    ``P̂·Ŝ·residual`` (``P̂·Ŝ = γ/L`` on the filter's learned harmonics). The smallest J
    within :data:`HIDDEN_TOLERANCE` of the best predicted error (µm rms) is kept. A
    candidate with more nodes than a period has samples (or than the run has learning
    samples) is reduced to that many, one node per phase: the largest network the
    period can tell apart, which carries any table of one period (plain ILC's).
    """
    filt = state.filter if state.filter is not None else state.session
    n = filt.n_period
    x_period = state.scaler.transform(res.trajectory.features()[-n:])
    ps = filt.loop_model
    # a period of n samples holds n distinct phases: more nodes than that only repeat them
    candidates = hidden_candidates(candidates, min(n, x.shape[0]))
    thetas, errors = {}, {}
    learned = state.last_target
    if state.base_u is not None:
        learned = learned - state.base_u[-n:]
    for j in candidates:
        theta = _initial_theta(state.settings, x, u, j, state.rng)
        c, b, w = unpack_theta(theta, j)
        resid = learned - rbf_forward(x_period, c, b, w)
        moved = np.fft.irfft(ps * np.fft.rfft(resid), n=n)
        thetas[j], errors[j] = theta, float(np.sqrt(np.mean(moved**2)))
    best = min(errors.values())
    chosen = min(j for j in candidates if errors[j] <= HIDDEN_TOLERANCE * best)
    state.hidden_choice = {
        "n_hidden": chosen,
        "candidates": list(candidates),
        "predicted_e_rms_um": {str(j): errors[j] for j in candidates},
    }
    return thetas[chosen]


def _final_network(state: _SessionState) -> RBFNetwork | None:
    """Return the network after the session (the best run's if learning diverged)."""
    if state.theta is None or state.scaler is None:
        return None
    if state.reason == "diverging" and state.best[2] is not None:
        return _make_network(state.settings, state.best[2], state.best[3])
    return _make_network(state.settings, state.theta, state.scaler)


# -- pieces ----------------------------------------------------------------------------------
def _scaler(s: LearnerSettings, X: np.ndarray) -> FeatureScaler:
    return FeatureScaler.from_data(X, s.compress)


def _dataset(state: _SessionState, res: Any) -> Any:
    """Return the run's learning samples: the filtered target (minus ``base``) or the paper's."""
    s = state.settings
    u_v = None
    if state.filter is not None or state.session is not None:
        if state.filter is not None:
            nxt = filtered_target(state.filter, res, u_range_v=state.u_range_v)
        else:
            nxt = state.session.next_table(res)
        state.last_target = nxt
        u_v = tile_period(nxt, res.u.size)
        if state.base_u is not None:
            u_v = u_v - state.base_u
    return Dataset.from_result(
        res,
        u_v=u_v,
        skip_periods=s.skip_periods,
        features=s.features,
        filter_hz=s.filter_hz,
        max_samples=s.samples_per_run,
    )


def _initial_theta(
    s: LearnerSettings, x: np.ndarray, u: np.ndarray, n_hidden: int, rng: np.random.Generator
) -> np.ndarray:
    theta = initial_theta(x, u, n_hidden, s.effective_width_bounds, rng)
    if s.init == "zero":
        theta[theta_slices(n_hidden)[2]] = 0.0
    return theta


def _make_network(s: LearnerSettings, theta: np.ndarray, scaler: FeatureScaler) -> RBFNetwork:
    n_hidden = theta.size // 6
    if s.network is not None:
        params = {**s.network.get_params(), "compress": scaler.compress}
        params["n_hidden"] = n_hidden
    else:
        params = {
            "n_hidden": n_hidden,
            "width_bounds": s.effective_width_bounds,
            "output_bounds": s.effective_output_bounds,
            "regularization": tuple(s.lambdas),
            "compress": scaler.compress,
            "seed": s.seed,
        }
    return RBFNetwork.from_theta(theta, scaler, **params)
