"""Run-to-run learning (the paper's Algorithm 2): learner, run records, learning curve."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.compiled import ChunkedMap, ChunkedRunner, StepEvaluator, memoize
from piezo_opt.learning.law import (
    DEFAULT_OUTPUT_BOUNDS,
    DEFAULT_WIDTH_BOUNDS,
    STATUS_OK,
    _check_bounds,
    _check_hidden,
    auto_rates,
    run_update_law,
    update_law,
)
from piezo_opt.rbf.core import (
    N_FEATURES,
    per_group,
    rbf_forward,
    theta_slices,
    unpack_theta,
)
from piezo_opt.rbf.network import RBFNetwork
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.training.dataset import Dataset
from piezo_opt.training.init import initial_theta
from piezo_opt.training.problem import residual_jacobian_function

__all__ = [
    "MODES",
    "LearningCurve",
    "RunRecord",
    "RunToRunLearner",
]


# -- compiled evaluators -----------------------------------------------------------------------
def _as_step(law: ca.Function, n_hidden: int, n_samples: int) -> ca.Function:
    """Wrap a law as ``(x=θ, w=[x_1..x_N, U_1..U_N], p=[η, λ]) -> (θ⁺, [status, U_n])``.

    The shape :class:`~piezo_opt.compiled.StepEvaluator` and
    :class:`~piezo_opt.compiled.ChunkedRunner` evaluate.
    """
    theta = ca.MX.sym("x", 6 * n_hidden)
    w = ca.MX.sym("w", (N_FEATURES + 1) * n_samples)
    p = ca.MX.sym("p", 6)
    x = ca.reshape(w[: N_FEATURES * n_samples], N_FEATURES, n_samples)
    u = ca.reshape(w[N_FEATURES * n_samples :], 1, n_samples)
    th_next, u_n, status = law(theta, x, u, p[:3], p[3:])
    return ca.Function(
        f"{law.name()}_step",
        [theta, w, p],
        [th_next, ca.vertcat(status, ca.reshape(u_n, n_samples, 1))],
        ["x", "w", "p"],
        ["x_next", "out"],
    )


def _per_run_evaluator(
    n_hidden: int, n_samples: int, width_bounds: Sequence[float], output_bounds: Sequence[float]
) -> StepEvaluator:
    """Compiled per-run law for N samples (built once per shape and bounds)."""

    def build() -> StepEvaluator:
        law = run_update_law(
            n_hidden,
            n_samples,
            width_bounds=width_bounds,
            output_bounds=output_bounds,
            name=f"rbf_run_update_{n_hidden}_{n_samples}",
        )
        return StepEvaluator(_as_step(law, n_hidden, n_samples))

    key = ("run", n_hidden, n_samples, tuple(width_bounds), tuple(output_bounds))
    return memoize("learning", key, build)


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


INITS = ("least-squares", "zero")


STOP_REASONS = ("converged", "diverging", "n_runs", "not_triggered")


@dataclass(frozen=True)
class RunRecord:
    """One run of a learning curve.

    Attributes
    ----------
    run : int
        Run number (1-based).
    e_max_um, e_rms_um : float
        Maximum and RMS tracking error over the metric window (µm, true position where
        the plant tells it).
    e_max_measured_um, e_rms_measured_um : float
        The same for the measured position (µm).
    n_saturated : int
        Samples with a saturated total command.
    learned : bool
        Whether the network learned from this run (the next run uses the result).
    epochs : int
        Per-run steps (mode 'per-run') or passes over the run (mode 'per-sample') applied.
    loss_before_v2, loss_after_v2 : float or None
        Mean ½ (U − U_n)² over the run's samples before and after learning (V²).
    eta : tuple of float or None
        Learning rates (C, b, w) used: per sample for 'per-sample', on the *mean* gradient
        for 'per-run' (the law receives η / N for its sum).
    status : int or None
        Status of the last update (0 applied, 1 or 2: non-finite, θ kept).
    """

    run: int
    e_max_um: float
    e_rms_um: float
    e_max_measured_um: float
    e_rms_measured_um: float
    n_saturated: int
    learned: bool = False
    epochs: int = 0
    loss_before_v2: float | None = None
    loss_after_v2: float | None = None
    eta: tuple[float, float, float] | None = None
    status: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        out = dict(self.__dict__)
        out["eta"] = None if self.eta is None else list(self.eta)
        return out


@dataclass(frozen=True)
class LearningCurve:
    """Tracking error per run of a run-to-run learning session.

    Attributes
    ----------
    runs : tuple of RunRecord
        One record per run, in order.
    trajectory : str
        Name of the tracked reference.
    mode : str
        'per-run' or 'per-sample'.
    features : str
        'reference' or 'output'.
    triggered_at_run : int or None
        Run whose error started the learning (None: never triggered).
    stopped_at_run : int or None
        Run after which learning stopped (None: it did not stop before the last run).
    stop_reason : str
        'converged' (e_rms change below the tolerance), 'diverging' (e_rms rose above the
        best run by more than the allowed fraction: the best network was restored),
        'n_runs' (all runs done) or 'not_triggered'.
    best_run : int
        Run with the lowest e_rms.
    wall_time_s : float
        Wall time of the session (s).
    settings : dict
        The learner's hyper-parameters.
    """

    runs: tuple[RunRecord, ...]
    trajectory: str
    mode: str
    features: str
    triggered_at_run: int | None
    stopped_at_run: int | None
    stop_reason: str
    best_run: int
    wall_time_s: float
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def e_rms_um(self) -> np.ndarray:
        """RMS error per run (µm)."""
        return np.array([r.e_rms_um for r in self.runs])

    @property
    def e_max_um(self) -> np.ndarray:
        """Maximum error per run (µm)."""
        return np.array([r.e_max_um for r in self.runs])

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON-ready; no NaN)."""
        return {
            "trajectory": self.trajectory,
            "mode": self.mode,
            "features": self.features,
            "triggered_at_run": self.triggered_at_run,
            "stopped_at_run": self.stopped_at_run,
            "stop_reason": self.stop_reason,
            "best_run": self.best_run,
            "wall_time_s": self.wall_time_s,
            "e_max_um": self.e_max_um.tolist(),
            "e_rms_um": self.e_rms_um.tolist(),
            "runs": [r.to_dict() for r in self.runs],
            "settings": self.settings,
        }

    def summary(self) -> str:
        """Return the curve as a small text table (µm)."""
        lines = [f"{'run':>4} {'e_max (µm)':>11} {'e_rms (µm)':>11}  learned"]
        for r in self.runs:
            lines.append(
                f"{r.run:>4} {r.e_max_um:>11.4g} {r.e_rms_um:>11.4g}  {'yes' if r.learned else ''}"
            )
        lines.append(f"stop: {self.stop_reason} (best run {self.best_run})")
        return "\n".join(lines)


def _mean_loss(theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int) -> float:
    c, b, w = unpack_theta(theta, n_hidden)
    with np.errstate(all="ignore"):
        e = u - rbf_forward(x, c, b, w)
        return float(0.5 * np.mean(e * e))


@dataclass
class _SessionState:
    """Mutable state of one learning session (:meth:`RunToRunLearner.run`).

    ``best`` is (lowest e_rms (µm), its run, the θ that run used).
    """

    scaler: FeatureScaler | None
    theta: np.ndarray | None
    rng: np.random.Generator
    active: bool
    triggered: int | None
    best: tuple[float, int, np.ndarray | None]
    stopped: int | None = None
    reason: str = "n_runs"
    last_learned_rms: float | None = None


class RunToRunLearner:
    """Run-to-run learning of the RBF feedforward (the paper's Algorithm 2) on any Plant.

    Run 1 uses feedback only (or the given ``network``). After a run whose RMS error has
    reached ``trigger_um`` (default: after every run), the network learns the total control
    U = u_ff + u_fb of that run with the online update law and the next run uses the new
    feedforward. Learning stops for good when e_rms changes by less than ``rtol`` between
    two runs ('converged') or when a run is worse than the best so far by more than
    ``rise_tol`` ('diverging': the best run's network is restored, since learning the total
    control is an ILC-like iteration that can amplify errors where the loop's sensitivity
    exceeds 1). Every one of the ``n_runs`` runs is simulated, so the curve always has
    ``n_runs`` entries.

    Parameters
    ----------
    n_hidden : int, default 15
        Hidden nodes J (ignored when ``network`` is given).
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
    init : {'least-squares', 'zero'}, default 'least-squares'
        Start when no ``network`` is given: k-means++ centres and neighbour-distance widths
        on the first learning run's scaled features with weights by bounded least squares
        (:func:`~piezo_opt.training.init.initial_theta`), or the same with w = 0
        (the paper's zero feedforward).
    network : RBFNetwork, optional
        Fitted offline network to start from (its scaling and bounds are kept).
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
    seed : int, default 0
        Seed of the initialisation.

    Attributes
    ----------
    network_ : RBFNetwork or None
        The network after the session (the best run's if learning diverged); None when
        there was neither a start network nor a learning run.
    curve_ : LearningCurve
        The learning curve of the last session.
    last_result_ : TrackingResult
        The last run.
    """

    def __init__(
        self,
        n_hidden: int = 15,
        *,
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
        seed: int = 0,
    ) -> None:
        self.n_hidden = n_hidden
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
        self.seed = seed

    # -- settings ---------------------------------------------------------------------------
    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters as plain data (the start network as its node count)."""
        eta = self.eta if isinstance(self.eta, str) else [float(v) for v in self.eta]
        lam = np.broadcast_to(np.asarray(self.lam, dtype=float), (3,)).tolist()
        return {
            "n_hidden": self._n_hidden(),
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
            "init": "network" if self.network is not None else self.init,
            "width_bounds": list(self._width_bounds()),
            "output_bounds": list(self._output_bounds()),
            "compress": self.compress,
            "filter_hz": float(self.filter_hz),
            "seed": int(self.seed),
        }

    def _n_hidden(self) -> int:
        return int(self.network.n_hidden) if self.network is not None else int(self.n_hidden)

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
        return DEFAULT_OUTPUT_BOUNDS

    def _check(self) -> None:
        _check_hidden(self._n_hidden())
        _check_bounds(self._width_bounds(), self._output_bounds())
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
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
        self._check()
        t_start = time.perf_counter()
        state = self._start(trajectory)
        records: list[RunRecord] = []
        for k in range(1, self.n_runs + 1):
            ff = None if state.theta is None else self._make_network(state.theta, state.scaler)
            res = simulate(plant, trajectory, ff, feedback, seed=seed)
            records.append(self._after_run(state, res, k))
            self.last_result_ = res
        if state.triggered is None:
            state.reason = "not_triggered"
        self.network_ = self._final_network(state)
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
            settings=self.get_params(),
        )
        return self.curve_

    # -- the session's steps -------------------------------------------------------------------
    def _start(self, trajectory: Any) -> _SessionState:
        """State before run 1: the start network's θ and scaling, or none yet."""
        if self.network is not None:
            scaler: FeatureScaler | None = self.network.scaler_
            theta: np.ndarray | None = self.network.theta_.copy()
        else:
            scaler = None if self.features == "output" else self._scaler(trajectory.features())
            theta = None
        active = self.trigger_um is None
        return _SessionState(
            scaler=scaler,
            theta=theta,
            rng=np.random.default_rng(self.seed),
            active=active,
            triggered=1 if active else None,
            best=(math.inf, 0, theta),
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
            state.best = (e_rms, k, None if state.theta is None else state.theta.copy())
        if state.stopped is None and not state.active and e_rms > self.trigger_um:
            state.active, state.triggered = True, k
        if state.stopped is not None or not state.active:
            return rec
        last = state.last_learned_rms
        if last is not None and e_rms > (1 + self.rise_tol) * state.best[0]:
            state.stopped, state.reason = k, "diverging"
            state.theta = None if state.best[2] is None else state.best[2].copy()
        elif last is not None and abs(e_rms - last) <= self.rtol * last:
            state.stopped, state.reason = k, "converged"
        else:
            info = self._learn_from_run(state, res)
            rec = dataclasses.replace(rec, learned=True, **info)
            state.last_learned_rms = e_rms
        return rec

    def _learn_from_run(self, state: _SessionState, res: Any) -> dict[str, Any]:
        """Learn from one run's data (scaling and start θ on first use); record fields."""
        j = self._n_hidden()
        data = self._dataset(res)
        if state.scaler is None:
            state.scaler = self._scaler(data.X)
        x = state.scaler.transform(data.X)
        if state.theta is None:
            state.theta = self._initial_theta(x, data.U, j, state.rng)
        state.theta, info = self._learn(state.theta, x, data.U, j)
        return info

    def _final_network(self, state: _SessionState) -> RBFNetwork | None:
        """Return the network after the session (the best run's if learning diverged)."""
        if state.theta is None or state.scaler is None:
            return None
        best = state.best[2]
        final = best if state.reason == "diverging" and best is not None else state.theta
        return self._make_network(final, state.scaler)

    # -- pieces ----------------------------------------------------------------------------
    def _scaler(self, X: np.ndarray) -> FeatureScaler:
        return FeatureScaler.from_data(X, self.compress)

    def _dataset(self, res: Any) -> Any:

        return Dataset.from_result(
            res,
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
        if self.network is not None:
            params = self.network.get_params()
        else:
            params = {
                "n_hidden": self._n_hidden(),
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

        def objective(th: np.ndarray) -> float:
            # E_l of the mode divided by N: mean ½ e² plus the regulariser's share
            return _mean_loss(th, x, u, n_hidden) + 0.5 * float(np.sum(lam_full * th * th))

        loss0 = _mean_loss(theta, x, u, n_hidden)
        obj0 = objective(theta)
        eta = self._rates(theta, x, u, n_hidden)
        wb, ob = self._width_bounds(), self._output_bounds()
        status = STATUS_OK
        for _ in range(6):  # halve the rates if the loss went up
            if self.mode == "per-run":
                ev = _per_run_evaluator(n_hidden, n, wb, ob)
                ev.w[:] = np.concatenate([x.ravel(), u])
                ev.p[:] = np.concatenate([eta / n, lam])
                ev.x[:] = theta
                for _ in range(self.epochs):
                    ev()
                    status = int(ev.out[0])
                    if status != STATUS_OK:
                        break
                    ev.x[:] = ev.x_next
                new = ev.x.copy()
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
            if status == STATUS_OK and objective(new) <= obj0:
                break
            eta = eta / 2
        else:
            new = theta
        loss1 = _mean_loss(new, x, u, n_hidden)
        info = {
            "epochs": int(self.epochs),
            "loss_before_v2": loss0,
            "loss_after_v2": loss1,
            "eta": tuple(float(v) for v in eta),
            "status": status,
        }
        return new, info
