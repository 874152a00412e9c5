"""Run-to-run learning (the paper's Algorithm 2): learner, run records, learning curve."""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import control
import numpy as np

from piezo_opt.blas import single_threaded_blas
from piezo_opt.closed_loop import simulate
from piezo_opt.compiled import (
    ChunkedMap,
    ChunkedRunner,
    StepEvaluator,
    memoize,
    worker_count,
    worker_pool,
)
from piezo_opt.learning.curve import LearningCurve, RunRecord
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import (
    filter_for_trajectory,
    filtered_target,
    identified_loop_models,
    period_samples,
    tile_period,
)
from piezo_opt.learning.law import (
    DEFAULT_OUTPUT_BOUNDS,
    DEFAULT_WIDTH_BOUNDS,
    STATUS_OK,
    _check_bounds,
    _check_hidden,
    auto_rates,
    run_update_parts,
    update_law,
)
from piezo_opt.models.memory import MemoryRBFNetwork, MemoryTail
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import U_RANGE_V
from piezo_opt.plant.protocol import input_range_v
from piezo_opt.rbf.core import (
    N_FEATURES,
    per_group,
    rbf_forward,
    theta_slices,
    unpack_theta,
)
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.training.dataset import Dataset
from piezo_opt.training.init import initial_theta
from piezo_opt.training.problem import residual_jacobian_function

__all__ = [
    "HIDDEN_TOLERANCE",
    "MODES",
    "TARGETS",
    "RunToRunLearner",
    "Session",
    "hidden_candidates",
    "run_sessions",
]


# -- compiled evaluators -----------------------------------------------------------------------
class _PerRunDescent:
    """The per-run law (:func:`~piezo_opt.learning.law.run_update_law`) applied epoch after epoch.

    Each epoch sums the sample term over the run in a compiled loop (the sum is the loop's
    state: no per-sample gradients are stored, and one object serves every run length) and
    then takes the step on the sums; the halves are those of
    :func:`~piezo_opt.learning.law.run_update_parts`, the sums formed in sample order from 0
    as ``run_update_law`` forms them, so θ comes out bit for bit the same.
    """

    def __init__(self, n_hidden: int, width_bounds: Sequence[float]) -> None:
        term, step = run_update_parts(n_hidden, width_bounds=width_bounds)
        j = n_hidden
        acc = ca.SX.sym("x", 6 * j + 2)
        w = ca.SX.sym("w", N_FEATURES + 1)
        theta = ca.SX.sym("p", 6 * j)
        grad, u_n, bad_in, bad_out = term(theta, w[:N_FEATURES], w[N_FEATURES])
        accumulate = ca.Function(
            f"rbf_run_sum_{j}",
            [acc, w, theta],
            [acc + ca.vertcat(grad, bad_in, bad_out), u_n],
            ["x", "w", "p"],
            ["x_next", "out"],
        )
        th = ca.SX.sym("x", 6 * j)
        sums = ca.SX.sym("w", 6 * j + 2)
        rates = ca.SX.sym("p", 6)
        th_next, status = step(th, sums[: 6 * j], rates[:3], rates[3:], sums[6 * j :])
        self._sum = ChunkedRunner(accumulate, chunk=500)
        self._step = StepEvaluator(
            ca.Function(
                f"rbf_run_descent_{j}",
                [th, sums, rates],
                [th_next, status],
                ["x", "w", "p"],
                ["x_next", "out"],
            )
        )
        self._zeros = np.zeros(6 * j + 2)

    def __call__(
        self, theta: np.ndarray, x: np.ndarray, u: np.ndarray, p: np.ndarray, epochs: int
    ) -> tuple[np.ndarray, int]:
        """Apply up to ``epochs`` steps from ``theta`` on the samples (x (N, 4), u (N,)).

        ``p`` = [η (3) for the summed gradient, λ (3)]. Stops at the first step whose status
        is not :data:`~piezo_opt.learning.law.STATUS_OK`; returns (θ before that step, or
        after the last, and the last status).
        """
        w = np.ascontiguousarray(np.column_stack([x, u]), dtype=float)
        ev = self._step
        ev.p[:] = p
        ev.x[:] = theta
        status = STATUS_OK
        for _ in range(epochs):
            _, ev.w[:] = self._sum.run(self._zeros, w, ev.x)
            ev()
            status = int(ev.out[0])
            if status != STATUS_OK:
                break
            ev.x[:] = ev.x_next
        return ev.x.copy(), status


def _per_run_descent(n_hidden: int, width_bounds: Sequence[float]) -> _PerRunDescent:
    """Compiled per-run law of J nodes (built once per J and bounds)."""
    key = ("run-descent", n_hidden, tuple(width_bounds))
    return memoize("learning", key, lambda: _PerRunDescent(n_hidden, tuple(width_bounds)))


def _per_sample_runner(
    n_hidden: int, width_bounds: Sequence[float], output_bounds: Sequence[float]
) -> ChunkedRunner:
    """Compiled per-sample law streamed over a run (``mapaccum`` over chunks)."""

    def build() -> ChunkedRunner:
        law = update_law(
            n_hidden,
            width_bounds=width_bounds,
            output_bounds=output_bounds,
            name=f"rbf_update_{n_hidden}",
        )
        theta = ca.SX.sym("x", 6 * n_hidden)
        w = ca.SX.sym("w", N_FEATURES + 1)
        p = ca.SX.sym("p", 6)
        th_next, u_n, status = law(theta, w[:N_FEATURES], w[N_FEATURES], p[:3], p[3:])
        step = ca.Function(
            f"rbf_update_stream_{n_hidden}",
            [theta, w, p],
            [th_next, ca.vertcat(status, u_n)],
            ["x", "w", "p"],
            ["x_next", "out"],
        )
        return ChunkedRunner(step, chunk=500)

    return memoize(
        "learning", ("sample", n_hidden, tuple(width_bounds), tuple(output_bounds)), build
    )


# -- run-to-run learning (Algorithm 2) ---------------------------------------------------------
MODES = ("per-run", "per-sample")


INITS = ("least-squares", "zero", "refit")

#: A candidate node count is kept when its predicted tracking error is at most this factor
#: times the best candidate's (the smallest such J wins).
HIDDEN_TOLERANCE = 1.2

#: What the network learns after a run: the filtered feedforward of docs/design.md §8
#: (``Q·(u_ff + L·e) + mean(u_fb)``) or the paper's total control ``u_ff + u_fb``.
TARGETS = ("filtered", "paper")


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


def _mean_loss(theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int) -> float:
    c, b, w = unpack_theta(theta, n_hidden)
    with np.errstate(all="ignore"):
        e = u - rbf_forward(x, c, b, w)
        return float(0.5 * np.mean(e * e))


@dataclass
class _SessionState:
    """Mutable state of one learning session (:meth:`RunToRunLearner.run`).

    ``best`` is (lowest e_rms (µm), its run, the θ that run used, the scaling it used).
    """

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

    Parameters
    ----------
    n_hidden : int or sequence of int, default 15
        Hidden nodes J (with a ``network``: ignored, unless ``init='refit'``, which re-fits a
        network of J nodes). Several candidates (target 'filtered' only): at the first
        learning run each is fitted to the run's target by least squares and the smallest J
        whose fit residual over one period, mapped through the loop model ``P̂·Ŝ = γ/L`` of
        the learning filter, costs at most :data:`HIDDEN_TOLERANCE` × the best candidate's
        tracking error is kept (the capacity the tracked trajectory needs); a candidate
        larger than the period's sample count N is tried as N nodes
        (:func:`hidden_candidates`).
    target : {'filtered', 'paper'}, default 'filtered'
        What the network learns after a run (see above). 'filtered' needs a periodic
        reference whose period is a whole number of samples and reference features.
    loop_models : sequence of control.LTI, optional
        Discrete models u (V) → y (µm) of the loop, nominal first, from which the learning
        filter is designed (target 'filtered'). Default: identified on the plant at the start
        of the session (:func:`~piezo_opt.learning.ilc.identified_loop_models`, the plant as
        a black box); the loop design's wider model set also works, with a lower Q.
    learning_filter : LearningFilter, optional
        Use this filter (for one period of the tracked reference) instead of designing one.
    mode : {'per-run', 'per-sample'}, default 'per-run'
        'per-run': the per-run law (sums of eqs. 16–18 over the run) applied ``epochs``
        times after each run; 'per-sample': the per-sample law streamed over the run's
        samples in time order, ``epochs`` passes.
    epochs : int, default 300
        Steps (or passes) per learning run.
    eta : 'auto' or (float, float, float), default 'auto'
        Learning rates (C, b, w). 'auto': ``step_fraction / L_g`` per group, L_g the
        largest eigenvalue of the group's block of the mean Gauss–Newton matrix JᵀJ/N on
        the run's samples (recomputed each run). Given rates act on the mean gradient in
        'per-run' mode and per sample in 'per-sample' mode.
    step_fraction : float, default 0.5
        α of the 'auto' rates (< 2 for a stable step on one group).
    lam : float or (float, float, float), default 1e-6
        λ of eq. 15 per group (C, b, w), on the run's sum ½ Σ e² (per-run mode) or on each
        sample's ½ e² (per-sample mode).
    features : {'reference', 'output'}, default 'reference'
        Features the network learns from: the reference's (the paper) or the measured
        output's (direct inverse learning, docs/design.md §5). The feedforward always uses the
        reference's.
    trigger_um : float, optional
        Start learning only after a run with e_rms above this (µm): the paper's unknown-
        trajectory case. None learns from run 1 on.
    rtol : float, default 0.01
        Convergence: relative change of e_rms between consecutive learning runs.
    rise_tol : float, default 0.1
        Divergence guard: stop and restore the best network when e_rms exceeds the best run
        by this fraction.
    n_runs : int, default 10
        Runs in the session (run 1 included).
    samples_per_run : int, default 2000
        Samples of a run used for learning, evenly spread (after ``skip_periods``).
    skip_periods : int, default 1
        Leading periods of a periodic reference left out of the learning data.
    init : {'least-squares', 'zero', 'refit'}, default 'least-squares'
        Start when no ``network`` is given: k-means++ centres and neighbour-distance widths
        on the first learning run's scaled features with weights by bounded least squares
        (:func:`~piezo_opt.training.init.initial_theta`), or the same with w = 0
        (the paper's zero feedforward). With a ``network``, 'least-squares' and 'zero'
        keep it (the paper: the online law refines the offline network); 'refit' runs
        run 1 with it and then, at the first learning run, places the nodes and the
        scaling anew on the tracked trajectory as 'least-squares' does, fitted to that
        run's target: an offline network spread over many trajectories has few nodes on
        any one of them, and the law alone moves them slowly.
    network : RBFNetwork, optional
        Fitted offline network to start from (its scaling and bounds are kept unless
        ``init='refit'``).
    width_bounds : (float, float), optional
        [b_min, b_max]; default the network's, else (0.05, 2).
    output_bounds : (float, float), optional
        Bounds of U_n (V); default the network's, else (0, 10).
    compress : {'linear', 'asinh', 'cbrt'}, default 'linear'
        Feature compression of the learner's own scaling (no ``network`` given), fitted to
        the tracked trajectory's features. Compression exists so that one network can serve
        1–100 Hz at once (slow trajectories have tiny derivative features); here the
        scaling comes from the one trajectory being learned, whose features already fill
        [−1, 1], and compression only distorts them. Measured at 100 Hz (3 periods, 10
        runs, PID start): best e_rms 0.53 µm 'linear', 1.28 µm 'cbrt', 2.38 µm 'asinh';
        at 1 Hz 'linear' also lowers e_max (0.06 → 0.01 µm) where the others raise it.
    filter_hz : float, default 1000
        Low-pass corner for output features (Hz).
    base : MemoryTail, optional
        A fixed feedforward the network adds to (target 'filtered', no start ``network``):
        every run plays ``base + U_n`` (saturated to the plant's input range) and the network
        learns the target minus ``base``, with output bounds ±(hi − lo) of ``output_bounds``
        by default (docs/design.md §9). Run 1 plays ``base`` alone.
    seed : int, default 0
        Seed of the initialisation.

    Attributes
    ----------
    network_ : RBFNetwork or None
        The network after the session (the best run's if learning diverged); None when
        there was neither a start network nor a learning run. With ``base`` the residual.
    feedforward_ : RBFNetwork, MemoryRBFNetwork or None
        What the session's feedforward is: ``network_``, or with ``base`` the
        :class:`~piezo_opt.models.memory.MemoryRBFNetwork` of ``base`` and ``network_``.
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
        self.seed = seed

    # -- settings ---------------------------------------------------------------------------
    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters as plain data (the start network as its node count)."""
        eta = self.eta if isinstance(self.eta, str) else [float(v) for v in self.eta]
        lam = np.broadcast_to(np.asarray(self.lam, dtype=float), (3,)).tolist()
        return {
            "n_hidden": self._n_hidden(),
            "target": self.target,
            "mode": self.mode,
            "epochs": int(self.epochs),
            "eta": eta,
            "step_fraction": float(self.step_fraction),
            "lam": lam,
            "features": self.features,
            "trigger_um": self.trigger_um,
            "rtol": float(self.rtol),
            "rise_tol": float(self.rise_tol),
            "n_runs": int(self.n_runs),
            "samples_per_run": int(self.samples_per_run),
            "skip_periods": int(self.skip_periods),
            "init": self._init_name(),
            "width_bounds": list(self._width_bounds()),
            "output_bounds": list(self._output_bounds()),
            "compress": self.compress,
            "filter_hz": float(self.filter_hz),
            "base": None if self.base is None else self.base.to_dict(),
            "seed": int(self.seed),
        }

    def _init_name(self) -> str:
        if self.network is None:
            return self.init
        return "refit" if self.init == "refit" else "network"

    def _candidates(self) -> tuple[int, ...]:
        """Candidate node counts of the learned network (the start network's unless re-fitted)."""
        if self.network is not None and self.init != "refit":
            return (int(self.network.n_hidden),)
        if isinstance(self.n_hidden, (Sequence, np.ndarray)):
            return tuple(self.n_hidden)
        return (self.n_hidden,)

    def _n_hidden(self) -> int | list[int]:
        """Hidden nodes as set: one J, or the candidates."""
        cands = self._candidates()
        return cands[0] if len(cands) == 1 else list(cands)

    def _width_bounds(self) -> tuple[float, float]:
        if self.width_bounds is not None:
            return tuple(float(v) for v in self.width_bounds)
        if self.network is not None:
            return tuple(float(v) for v in self.network.width_bounds)
        return DEFAULT_WIDTH_BOUNDS

    def _output_bounds(self) -> tuple[float, float]:
        if self.output_bounds is not None:
            return tuple(float(v) for v in self.output_bounds)
        if self.network is not None:
            return tuple(float(v) for v in self.network.output_bounds)
        if self.base is not None:
            lo, hi = DEFAULT_OUTPUT_BOUNDS
            return (lo - hi, hi - lo)
        return DEFAULT_OUTPUT_BOUNDS

    def _check(self) -> None:
        cands = self._candidates()
        if not cands:
            raise ValueError("n_hidden must hold at least one candidate node count")
        for j in cands:
            _check_hidden(j)
        if len(cands) > 1 and self.target != "filtered":
            raise ValueError(
                "several n_hidden candidates are chosen through the learning filter's loop "
                f"model: they need target='filtered', got target={self.target!r}"
            )
        _check_bounds(self._width_bounds(), self._output_bounds())
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if self.target == "filtered" and self.features != "reference":
            raise ValueError(
                "target='filtered' learns the feedforward of the reference: it needs "
                f"features='reference', got {self.features!r} (or use target='paper')"
            )
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        if self.init == "refit" and self.network is None:
            raise ValueError("init='refit' re-fits a start network: pass network=")
        if self.base is not None:
            if not isinstance(self.base, MemoryTail):
                raise TypeError(f"base must be a MemoryTail, got {type(self.base).__name__}")
            if self.target != "filtered" or self.network is not None:
                raise ValueError(
                    "base (a fixed feedforward under the network) needs target='filtered' "
                    "and no start network"
                )
        if self.features not in ("reference", "output"):
            raise ValueError(f"features must be 'reference' or 'output', got {self.features!r}")
        for name in ("epochs", "n_runs", "samples_per_run"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if isinstance(self.eta, str):
            if self.eta != "auto":
                raise ValueError(f"eta must be 'auto' or three rates, got {self.eta!r}")
        else:
            eta = np.asarray(self.eta, dtype=float)
            if eta.shape != (3,) or np.any(eta < 0) or not np.all(np.isfinite(eta)):
                raise ValueError(f"eta must be three finite rates >= 0, got {self.eta!r}")
        lam = np.broadcast_to(np.asarray(self.lam, dtype=float), (3,))
        if np.any(lam < 0) or not np.all(np.isfinite(lam)):
            raise ValueError(f"lam must be >= 0 and finite, got {self.lam!r}")
        if not (math.isfinite(self.step_fraction) and self.step_fraction > 0):
            raise ValueError(f"step_fraction must be > 0, got {self.step_fraction!r}")
        if self.trigger_um is not None and not self.trigger_um >= 0:
            raise ValueError(f"trigger_um must be >= 0 µm or None, got {self.trigger_um!r}")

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
        # the start take ~1 s per call with two threads on a busy 2-core machine, 10 ms with
        # one, and the results do not depend on the machine's thread count
        with single_threaded_blas():
            return self._run(plant, trajectory, feedback, seed=seed)

    def _run(self, plant: Any, trajectory: Any, feedback: Any, *, seed: int | None) -> Any:
        """Run the session of :meth:`run` (its LearningCurve) with the BLAS settings as they are."""
        self._check()
        t_start = time.perf_counter()
        state = self._start(trajectory)
        if self.target == "filtered":
            state.filter = self._filter(plant, trajectory, feedback)
            state.u_range_v = input_range_v(plant)
        records: list[RunRecord] = []
        for k in range(1, self.n_runs + 1):
            res = simulate(plant, trajectory, self._run_feedforward(state), feedback, seed=seed)
            records.append(self._after_run(state, res, k))
            self.last_result_ = res
        if state.triggered is None:
            state.reason = "not_triggered"
        self.network_ = self._final_network(state)
        self.feedforward_ = self._combined(self.network_)
        self.curve_ = LearningCurve(
            runs=tuple(records),
            trajectory=getattr(trajectory, "name", ""),
            mode=self.mode,
            features=self.features,
            triggered_at_run=state.triggered,
            stopped_at_run=state.stopped,
            stop_reason=state.reason,
            best_run=int(np.argmin([r.e_rms_um for r in records]) + 1),
            wall_time_s=time.perf_counter() - t_start,
            settings=self._settings(state),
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
        self._check()
        with single_threaded_blas():
            state = self._start(result.trajectory)
            if self.target == "filtered":
                filt = learning_filter if learning_filter is not None else self.learning_filter
                if filt is None:
                    raise ValueError("target='filtered' needs the learning filter of the run")
                n = period_samples(result.trajectory)
                if filt.n_period != n:
                    raise ValueError(
                        f"the learning filter is for {filt.n_period} samples per period, the "
                        f"run's reference has {n}"
                    )
                state.filter, state.u_range_v = filt, tuple(float(v) for v in u_range_v)
            info = self._learn_from_run(state, result)
        if state.last_target is not None:
            info["target_v"] = state.last_target
        if state.hidden_choice is not None:
            info["hidden_choice"] = state.hidden_choice
        return self._make_network(state.theta, state.scaler), info

    def _filter(self, plant: Any, trajectory: Any, feedback: Any) -> LearningFilter:
        """Return the learning filter of target 'filtered' for one period of ``trajectory``."""
        n = period_samples(trajectory)
        if self.learning_filter is not None:
            if self.learning_filter.n_period != n:
                raise ValueError(
                    f"learning_filter is for {self.learning_filter.n_period} samples per "
                    f"period, the trajectory has {n}"
                )
            return self.learning_filter
        if feedback is None:
            raise ValueError("target='filtered' needs the feedback the loop models close")
        models = self.loop_models
        if models is None:
            models = identified_loop_models(plant, seed=self.seed)
        filt, _ = filter_for_trajectory(trajectory, list(models), feedback)
        return filt

    def _settings(self, state: _SessionState) -> dict[str, Any]:
        settings = self.get_params()
        if state.filter is not None:
            settings["filter_gamma"] = float(state.filter.gamma)
            settings["filter_q_cutoff_hz"] = float(state.filter.q_cutoff_hz)
        if state.hidden_choice is not None:
            settings["hidden_choice"] = state.hidden_choice
        return settings

    # -- the session's steps -------------------------------------------------------------------
    def _run_feedforward(self, state: _SessionState) -> Any:
        """Feedforward of the next run: the network, or ``base`` plus it (V)."""
        net = None if state.theta is None else self._make_network(state.theta, state.scaler)
        if state.base_u is None:
            return net
        lo, hi = state.u_range_v or U_RANGE_V
        u = state.base_u if net is None else state.base_u + net.predict(state.base_features)
        return np.clip(u, lo, hi)

    def _combined(self, network: RBFNetwork | None) -> Any:
        """Return the session's feedforward: ``network``, or the memory model of ``base`` and it."""
        if self.base is None:
            return network
        return MemoryRBFNetwork.from_parts(self.base, network, output_bounds=U_RANGE_V)

    def _start(self, trajectory: Any) -> _SessionState:
        """State before run 1: the start network's θ and scaling, or none yet."""
        if self.network is not None:
            scaler: FeatureScaler | None = self.network.scaler_
            theta: np.ndarray | None = self.network.theta_.copy()
        else:
            scaler = None if self.features == "output" else self._scaler(trajectory.features())
            theta = None
        active = self.trigger_um is None
        base_u = None if self.base is None else self.base.predict(trajectory)
        return _SessionState(
            scaler=scaler,
            theta=theta,
            rng=np.random.default_rng(self.seed),
            active=active,
            triggered=1 if active else None,
            best=(math.inf, 0, theta, scaler),
            refit_pending=self.network is not None and self.init == "refit",
            base_u=base_u,
            base_features=None if base_u is None else trajectory.features(),
        )

    def _after_run(self, state: _SessionState, res: Any, k: int) -> RunRecord:
        """Record run k, update trigger and stopping rule, learn from it if still learning."""
        e_rms = res.e_rms_um
        rec = RunRecord(
            run=k,
            e_max_um=res.e_max_um,
            e_rms_um=e_rms,
            e_max_measured_um=res.e_max_measured_um,
            e_rms_measured_um=res.e_rms_measured_um,
            n_saturated=int(res.n_saturated),
        )
        if e_rms < state.best[0]:
            theta = None if state.theta is None else state.theta.copy()
            state.best = (e_rms, k, theta, state.scaler)
        if state.stopped is None and not state.active and e_rms > self.trigger_um:
            state.active, state.triggered = True, k
        if state.stopped is not None or not state.active:
            return rec
        last = state.last_learned_rms
        if last is not None and e_rms > (1 + self.rise_tol) * state.best[0]:
            state.stopped, state.reason = k, "diverging"
            state.theta = None if state.best[2] is None else state.best[2].copy()
            state.scaler = state.best[3]
        elif last is not None and abs(e_rms - last) <= self.rtol * last:
            state.stopped, state.reason = k, "converged"
        else:
            info = self._learn_from_run(state, res)
            rec = dataclasses.replace(rec, learned=True, **info)
            state.last_learned_rms = e_rms
        return rec

    def _learn_from_run(self, state: _SessionState, res: Any) -> dict[str, Any]:
        """Learn from one run's data (scaling and start θ on first use); record fields."""
        data = self._dataset(res, state)
        if state.refit_pending:
            state.scaler, state.theta, state.refit_pending = None, None, False
        if state.scaler is None:
            state.scaler = self._scaler(data.X)
        x = state.scaler.transform(data.X)
        if state.theta is None:
            cands = self._candidates()
            if len(cands) == 1:
                state.theta = self._initial_theta(x, data.U, cands[0], state.rng)
            else:
                state.theta = self._choose_hidden(state, res, x, data.U, cands)
        state.theta, info = self._learn(state.theta, x, data.U, state.theta.size // 6)
        return info

    def _choose_hidden(
        self,
        state: _SessionState,
        res: Any,
        x: np.ndarray,
        u: np.ndarray,
        candidates: Sequence[int],
    ) -> np.ndarray:
        """Start θ of the candidate J whose fit residual costs the least tracking error.

        Each candidate is initialised on the run's samples (:meth:`_initial_theta`); its
        residual over the run's last period, ``target − U_n``, moves the error by
        ``P̂·Ŝ·residual`` (``P̂·Ŝ = γ/L`` on the filter's learned harmonics). The smallest J
        within :data:`HIDDEN_TOLERANCE` of the best predicted error (µm rms) is kept. A
        candidate with more nodes than a period has samples (or than the run has learning
        samples) is reduced to that many, one node per phase: the largest network the
        period can tell apart, which carries any table of one period (plain ILC's).
        """
        filt = state.filter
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
            theta = self._initial_theta(x, u, j, state.rng)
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

    def _final_network(self, state: _SessionState) -> RBFNetwork | None:
        """Return the network after the session (the best run's if learning diverged)."""
        if state.theta is None or state.scaler is None:
            return None
        if state.reason == "diverging" and state.best[2] is not None:
            return self._make_network(state.best[2], state.best[3])
        return self._make_network(state.theta, state.scaler)

    # -- pieces ----------------------------------------------------------------------------
    def _scaler(self, X: np.ndarray) -> FeatureScaler:
        return FeatureScaler.from_data(X, self.compress)

    def _dataset(self, res: Any, state: _SessionState) -> Any:
        u_v = None
        if state.filter is not None:
            nxt = filtered_target(state.filter, res, u_range_v=state.u_range_v)
            state.last_target = nxt
            u_v = tile_period(nxt, res.u.size)
            if state.base_u is not None:
                u_v = u_v - state.base_u
        return Dataset.from_result(
            res,
            u_v=u_v,
            skip_periods=self.skip_periods,
            features=self.features,
            filter_hz=self.filter_hz,
            max_samples=self.samples_per_run,
        )

    def _initial_theta(
        self, x: np.ndarray, u: np.ndarray, n_hidden: int, rng: np.random.Generator
    ) -> np.ndarray:

        theta = initial_theta(x, u, n_hidden, self._width_bounds(), rng)
        if self.init == "zero":
            theta[theta_slices(n_hidden)[2]] = 0.0
        return theta

    def _make_network(self, theta: np.ndarray, scaler: FeatureScaler) -> RBFNetwork:
        n_hidden = theta.size // 6
        if self.network is not None:
            params = {**self.network.get_params(), "compress": scaler.compress}
            params["n_hidden"] = n_hidden
        else:
            params = {
                "n_hidden": n_hidden,
                "width_bounds": self._width_bounds(),
                "output_bounds": self._output_bounds(),
                "regularization": tuple(np.broadcast_to(np.asarray(self.lam, float), (3,))),
                "compress": scaler.compress,
                "seed": self.seed,
            }
        return RBFNetwork.from_theta(theta, scaler, **params)

    def _rates(self, theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int) -> np.ndarray:
        """Learning rates per group: given, or α / L_g from the Gauss–Newton blocks."""
        if not isinstance(self.eta, str):
            return np.asarray(self.eta, dtype=float)

        jac_map = memoize(
            "learning",
            ("jac", n_hidden),
            lambda: ChunkedMap(residual_jacobian_function(n_hidden), chunk=500),
        )
        jac = jac_map(theta, np.column_stack([x, u]))[:, 1:]
        return auto_rates(jac, n_hidden, self.step_fraction)

    def _learn(
        self, theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Apply the update law to one run's samples; returns (θ, record fields)."""
        n = x.shape[0]
        lam = np.broadcast_to(np.asarray(self.lam, dtype=float), (3,))
        lam_full = per_group(lam, n_hidden) / (n if self.mode == "per-run" else 1)

        def regulariser(th: np.ndarray) -> float:
            # the regulariser's share of E_l of the mode divided by N (E_l / N = mean ½ e² + it)
            return 0.5 * float(np.sum(lam_full * th * th))

        loss0 = _mean_loss(theta, x, u, n_hidden)
        obj0 = loss0 + regulariser(theta)
        eta = self._rates(theta, x, u, n_hidden)
        wb, ob = self._width_bounds(), self._output_bounds()
        status = STATUS_OK
        for _ in range(6):  # halve the rates if the loss went up
            if self.mode == "per-run":
                descent = _per_run_descent(n_hidden, wb)
                new, status = descent(theta, x, u, np.concatenate([eta / n, lam]), self.epochs)
            else:
                runner = _per_sample_runner(n_hidden, wb, ob)
                w = np.column_stack([x, u])
                p = np.concatenate([eta, lam])
                new = theta.copy()
                for _ in range(self.epochs):
                    out, th = runner.run(new, w, p)
                    bad = np.flatnonzero(out[:, 0] != STATUS_OK)
                    status = int(out[bad[0], 0]) if bad.size else STATUS_OK
                    if bad.size:
                        break
                    new = th
            if status == STATUS_OK:
                loss1 = _mean_loss(new, x, u, n_hidden)
                if loss1 + regulariser(new) <= obj0:
                    break
            eta = eta / 2
        else:
            new, loss1 = theta, loss0
        info = {
            "epochs": int(self.epochs),
            "loss_before_v2": loss0,
            "loss_after_v2": loss1,
            "eta": tuple(float(v) for v in eta),
            "status": status,
        }
        return new, info


# -- independent sessions ------------------------------------------------------------------
#: One learning session for :func:`run_sessions`: the learner, the plant, the trajectory,
#: the feedback and the noise seed of :meth:`RunToRunLearner.run`.
Session = tuple[RunToRunLearner, Any, Any, Any, "int | None"]


@dataclass(frozen=True)
class _StateSpaceData:
    """A discrete state-space model as plain arrays (python-control's own does not pickle)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dt: Any

    def model(self) -> Any:
        return control.ss(self.a, self.b, self.c, self.d, self.dt)


def _portable(models: Sequence[Any] | None) -> list[Any] | None:
    """``models`` with each state-space model as :class:`_StateSpaceData`."""
    if models is None:
        return None
    return [
        _StateSpaceData(m.A, m.B, m.C, m.D, m.dt) if isinstance(m, control.StateSpace) else m
        for m in models
    ]


def _run_session(
    learner: RunToRunLearner, plant: Any, trajectory: Any, feedback: Any, seed: int | None
) -> dict[str, Any]:
    """Run one session in a pool's process; return the learner's fitted attributes."""
    if learner.loop_models is not None:
        learner.loop_models = [
            m.model() if isinstance(m, _StateSpaceData) else m for m in learner.loop_models
        ]
    learner.run(plant, trajectory, feedback, seed=seed)
    return {k: v for k, v in vars(learner).items() if k.endswith("_") and not k.startswith("_")}


def run_sessions(sessions: Sequence[Session], *, workers: int | None = 1) -> list[RunToRunLearner]:
    """Run independent learning sessions, here one after the other or in spawned processes.

    Each session is ``learner.run(plant, trajectory, feedback, seed=seed)``
    (:meth:`RunToRunLearner.run`). A session starts from its own plant reset and noise
    seed and runs with one BLAS thread, so its results are the same bits wherever and in
    whatever order it runs.

    Parameters
    ----------
    sessions : sequence of (RunToRunLearner, Plant, Trajectory, feedback, int or None)
        The sessions: learner, plant, reference, feedback law and noise seed.
    workers : int or None, default 1
        Processes: 1 runs the sessions here, in order; more run them in the process-wide
        pool of that many spawned processes (:func:`~piezo_opt.compiled.worker_pool`: a
        copy of the learner, the plant, trajectory and feedback are pickled to it, the
        fitted attributes come back; a session that cannot run there, e.g. on a plant whose
        class the spawned process cannot import, or that fails there, is run here); None
        takes the CPUs the other processes leave idle now
        (:func:`~piezo_opt.compiled.idle_cpus`).

    Returns
    -------
    list of RunToRunLearner
        The learners of ``sessions``, in their order, fitted (``curve_``, ``network_``,
        ``last_result_``).

    Raises
    ------
    ValueError
        If ``workers`` is not a positive integer or None, or a session is not a 5-tuple.
    """
    jobs = list(sessions)
    for i, job in enumerate(jobs):
        if not (isinstance(job, tuple) and len(job) == 5 and isinstance(job[0], RunToRunLearner)):
            raise ValueError(
                f"sessions[{i}] must be (RunToRunLearner, plant, trajectory, feedback, seed)"
            )
    workers = worker_count(workers, len(jobs))
    learners = [job[0] for job in jobs]
    if workers == 1:
        for learner, plant, trajectory, feedback, seed in jobs:
            learner.run(plant, trajectory, feedback, seed=seed)
        return learners
    pool = worker_pool(workers)
    futures = []
    for learner, *rest in jobs:
        clone = copy.copy(learner)
        clone.loop_models = _portable(learner.loop_models)
        futures.append(pool.submit(_run_session, clone, *rest))
    try:
        for (learner, plant, trajectory, feedback, seed), fut in zip(jobs, futures, strict=True):
            try:
                fitted = fut.result()
            except Exception:
                # not runnable there (a plant class a spawned process cannot import or
                # unpickle, a pool that broke) or failing: run it here, as workers=1 would
                learner.run(plant, trajectory, feedback, seed=seed)
                continue
            for name, value in fitted.items():
                setattr(learner, name, value)
    finally:
        for fut in futures:
            fut.cancel()
    return learners
