"""Closed-loop simulation: feedforward + feedback around any Plant.

At sample k the loop measures ``y[k]`` (the position the plant returned for the previous
sample; ``y_initial_um`` before the first), forms ``e[k] = r[k] − y[k]``, the feedback
``u_fb[k]`` and the total ``u[k] = sat(u_ff[k] + u_fb[k])`` in ``[u_min, u_max]`` V, and
applies it for one sample. Every controller of a study is a feedforward signal plus an
optional feedback block run through this one function, so their numbers are comparable.

On the built-in :class:`~piezo_opt.plant.stage.PiezoStage` the whole loop (feedforward signal,
feedback law and stage) runs in one call of a compiled record loop
(:class:`~piezo_opt.compiled.RecordLoop`); any other Plant runs in a Python step loop. Both
give the same numbers on the built-in stage.
"""

from __future__ import annotations

import functools
import hashlib
import numbers
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from piezo_opt.compiled import ChunkedRunner, memoize
from piezo_opt.metrics import e_max, e_rms, window_mask
from piezo_opt.plant.protocol import OpenLoopPlant, Plant, as_plant, input_range_v
from piezo_opt.plant.stage import PiezoStage, check_signal
from piezo_opt.signals.trajectories import Trajectory

__all__ = ["Feedback", "TrackingResult", "simulate"]


@runtime_checkable
class Feedback(Protocol):
    """A discrete feedback law from tracking error (µm) to feedback control (V)."""

    def reset(self) -> None:
        """Return to the initial controller state."""

    def step(self, e_um: float, u_ff_v: float = 0.0) -> float:
        """Return the feedback command (V) for error ``e_um`` and feedforward ``u_ff_v``."""


@dataclass(frozen=True, eq=False)
class TrackingResult:
    """Signals and metrics of one closed-loop run.

    Attributes
    ----------
    trajectory : Trajectory
        The reference that was tracked.
    y : numpy.ndarray
        Measured position at each sample (µm), as the controller saw it.
    y_true : numpy.ndarray or None
        Noise-free position at each sample (µm) when the plant can tell it.
    u_ff, u_fb, u : numpy.ndarray
        Feedforward, feedback and applied (saturated) control (V).
    n_saturated : int
        Samples whose total command ``u_ff + u_fb`` was outside the voltage range.
    window : numpy.ndarray of bool
        Samples the metrics are computed over (default the last full period).
    path : str
        ``'compiled'`` or ``'step'``, the simulator that produced the run.

    """

    trajectory: Trajectory
    y: np.ndarray
    y_true: np.ndarray | None
    u_ff: np.ndarray
    u_fb: np.ndarray
    u: np.ndarray
    n_saturated: int
    window: np.ndarray = field(repr=False)
    path: str = "step"

    @property
    def t(self) -> np.ndarray:
        """Sample times (s)."""
        return self.trajectory.t

    @property
    def r(self) -> np.ndarray:
        """Reference position (µm)."""
        return self.trajectory.r

    @property
    def e(self) -> np.ndarray:
        """Tracking error ``r − y_true`` where the true position is known, else ``r − y`` (µm)."""
        return self.r - (self.y_true if self.y_true is not None else self.y)

    @property
    def e_measured(self) -> np.ndarray:
        """Measured tracking error ``r − y`` (µm)."""
        return self.r - self.y

    @property
    def e_max_um(self) -> float:
        """Maximum absolute error over the window (µm), true position where known."""
        return e_max(self.e[self.window])

    @property
    def e_rms_um(self) -> float:
        """RMS error over the window (µm), true position where known."""
        return e_rms(self.e[self.window])

    @property
    def e_max_measured_um(self) -> float:
        """Maximum absolute measured error over the window (µm)."""
        return e_max(self.e_measured[self.window])

    @property
    def e_rms_measured_um(self) -> float:
        """RMS measured error over the window (µm)."""
        return e_rms(self.e_measured[self.window])

    def metrics(self) -> dict[str, float | int]:
        """Metrics as plain numbers (µm; counts), JSON-ready."""
        return {
            "e_max_um": self.e_max_um,
            "e_rms_um": self.e_rms_um,
            "e_max_measured_um": self.e_max_measured_um,
            "e_rms_measured_um": self.e_rms_measured_um,
            "n_saturated": self.n_saturated,
        }


FeedforwardLike = np.ndarray | Callable[[Trajectory], np.ndarray] | object | None


def feedforward_signal(feedforward: FeedforwardLike, trajectory: Trajectory) -> np.ndarray:
    """Evaluate a feedforward description on a trajectory.

    Parameters
    ----------
    feedforward : None, array_like, callable or object
        None (zero feedforward), the signal itself (V, one value per sample), an object
        with a ``feedforward(trajectory)`` method, or a callable ``f(trajectory)``.
    trajectory : Trajectory
        Reference to track.

    Returns
    -------
    numpy.ndarray, shape (N,)
        Feedforward control (V).

    """
    n = trajectory.n_samples
    if feedforward is None:
        return np.zeros(n)
    if hasattr(feedforward, "feedforward"):
        u_ff = feedforward.feedforward(trajectory)
    elif callable(feedforward):
        u_ff = feedforward(trajectory)
    else:
        u_ff = feedforward
    u_ff = check_signal(u_ff, "feedforward u_ff")
    if u_ff.size != n:
        raise ValueError(f"feedforward has {u_ff.size} samples, the trajectory {n}")
    return u_ff


class _NoFeedback:
    """Feedback that returns zero (open-loop feedforward)."""

    n_states = 1

    def reset(self) -> None:
        """Nothing to reset."""

    def step(self, e_um: float, u_ff_v: float = 0.0) -> float:
        """Return 0 V."""
        return 0.0

    def params_vector(self) -> np.ndarray:
        """No parameters (one dummy value)."""
        return np.zeros(1)

    def casadi_function(self) -> ca.Function:
        """Symbolic zero feedback with the ``pid_step`` signature."""
        xc, e, u_ff, p = (ca.SX.sym(n, k) for n, k in (("xc", 1), ("e", 1), ("u_ff", 1), ("p", 1)))
        return ca.Function(
            "no_feedback",
            [xc, e, u_ff, p],
            [xc, ca.SX(0)],
            ["xc", "e", "u_ff", "p"],
            ["xc_next", "u_fb"],
        )


def _closed_loop_step(stage: PiezoStage, fb_fun: ca.Function) -> ca.Function:
    """Symbolic one-sample closed loop: ``(xs, w=[r, u_ff, noise], p) -> (xs_next, out)``.

    ``xs = [stage state, controller state, y_meas]``; ``out = [y_meas, y_true, u_fb, u,
    saturated]`` at the current sample.
    """
    nx = stage.n_states
    nc = fb_fun.size1_in(0)
    n_ps = stage.params.vector().size
    n_pc = fb_fun.size1_in(3)
    xs = ca.SX.sym("xs", nx + nc + 1)
    w = ca.SX.sym("w", 3)
    p = ca.SX.sym("p", n_ps + n_pc)
    x, xc, y_meas = xs[:nx], xs[nx : nx + nc], xs[nx + nc]
    r, u_ff, noise = w[0], w[1], w[2]
    xc_next, u_fb = fb_fun(xc, r - y_meas, u_ff, p[n_ps:])
    x_next, st_out = stage.run_step_function(x, ca.vertcat(u_ff + u_fb, noise), p[:n_ps])
    y_true = x[nx - 2]
    out = ca.vertcat(y_meas, y_true, u_fb, st_out[2], st_out[3])
    return ca.Function(
        "piezo_closed_loop_step",
        [xs, w, p],
        [ca.vertcat(x_next, xc_next, st_out[0]), out],
        ["xs", "w", "p"],
        ["xs_next", "out"],
    )


@functools.lru_cache(maxsize=16)
def _function_digest(fun: ca.Function) -> str:
    """SHA-256 of a serialized CasADi function (cached per function object)."""
    return hashlib.sha256(fun.serialize().encode()).hexdigest()


def _compiled_runner(stage: PiezoStage, fb_fun: ca.Function) -> ChunkedRunner:
    """Build (once per model structure) the compiled closed-loop runner."""
    key = (stage.params.structure, _function_digest(fb_fun), stage.use_compiler)
    return memoize(
        "closed_loop",
        key,
        lambda: ChunkedRunner(_closed_loop_step(stage, fb_fun), use_compiler=stage.use_compiler),
    )


_NOISE_CACHE: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
_NOISE_CACHE_SIZE = 8


def _unit_noise(seed: object, n: int) -> np.ndarray:
    """Return ``default_rng(seed).standard_normal(n)``, read-only, cached for integer seeds.

    A study simulates many loops with the same seed and length; drawing the noise again
    each time cost about a tenth of a compiled run. The few most recent draws are kept.
    """
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool):
        return np.random.default_rng(seed).standard_normal(n)
    key = (int(seed), int(n))
    noise = _NOISE_CACHE.get(key)
    if noise is None:
        noise = np.random.default_rng(key[0]).standard_normal(n)
        noise.setflags(write=False)
        _NOISE_CACHE[key] = noise
        while len(_NOISE_CACHE) > _NOISE_CACHE_SIZE:
            _NOISE_CACHE.popitem(last=False)
    else:
        _NOISE_CACHE.move_to_end(key)
    return noise


def _run_compiled(
    stage: PiezoStage,
    fb: object,
    trajectory: Trajectory,
    u_ff: np.ndarray,
    seed: int | None,
    y_initial_um: float,
) -> tuple[np.ndarray, ...]:
    fb_fun = fb.casadi_function()
    runner = _compiled_runner(stage, fb_fun)
    n = trajectory.n_samples
    w = np.empty((n, 3))
    w[:, 0] = trajectory.r
    w[:, 1] = u_ff
    w[:, 2] = _unit_noise(stage.seed if seed is None else seed, n)
    xc0 = np.zeros(fb_fun.size1_in(0))
    if hasattr(fb, "state"):
        xc0[:] = np.asarray(fb.state, dtype=float)
    x0 = np.concatenate([stage.x0, xc0, [y_initial_um]])
    p = np.concatenate([stage._p, np.asarray(fb.params_vector(), dtype=float)])
    out, _ = runner.run(x0, w, p)
    return out[:, 0], out[:, 1], out[:, 2], out[:, 3], int(out[:, 4].sum())


def _run_steps(
    plant: Plant,
    fb: Feedback,
    trajectory: Trajectory,
    u_ff: np.ndarray,
    seed: int | None,
    y_initial_um: float,
    u_limits: tuple[float, float],
) -> tuple[np.ndarray | None, ...]:
    n = trajectory.n_samples
    r = trajectory.r
    y = np.empty(n)
    u_fb = np.empty(n)
    u = np.empty(n)
    has_true = hasattr(plant, "true_position_um")
    y_true = np.empty(n) if has_true else None
    lo, hi = u_limits
    n_sat = 0
    plant.reset(seed)
    y_k = float(y_initial_um)
    for k in range(n):
        if has_true:
            y_true[k] = plant.true_position_um
        y[k] = y_k
        fb_k = fb.step(r[k] - y_k, u_ff[k])
        cmd = u_ff[k] + fb_k
        if cmd < lo or cmd > hi:
            n_sat += 1
        u_k = min(max(cmd, lo), hi)
        u_fb[k] = fb_k
        u[k] = u_k
        y_k = float(plant.step(u_k))
    return y, y_true, u_fb, u, n_sat


def simulate(
    plant: Plant,
    trajectory: Trajectory,
    feedforward: FeedforwardLike = None,
    feedback: Feedback | None = None,
    *,
    seed: int | None = None,
    window: str | tuple[float, float] | np.ndarray = "last_period",
    y_initial_um: float = 0.0,
    u_limits_v: tuple[float, float] | None = None,
    path: str = "auto",
) -> TrackingResult:
    """Simulate the closed loop tracking a trajectory.

    Parameters
    ----------
    plant : Plant
        Any Plant; the built-in ``PiezoStage`` runs compiled.
    trajectory : Trajectory
        Reference (µm) sampled at the plant's rate.
    feedforward : None, array_like, callable or object, optional
        Feedforward control: see :func:`feedforward_signal` (V).
    feedback : Feedback, optional
        Feedback law (e.g. ``DiscretePID``); None runs the feedforward open loop. It is
        reset before the run.
    seed : int, optional
        Noise seed passed to ``plant.reset``; None uses the plant's default.
    window : str, tuple or mask, default 'last_period'
        Samples the metrics use, see :func:`piezo_opt.metrics.window_mask`.
    y_initial_um : float, default 0.0
        Measurement assumed before the first sample (µm); the relaxed built-in stage is at
        0 µm.
    u_limits_v : tuple of float, optional
        Saturation of the total control (V); default the plant's input range
        (:func:`~piezo_opt.plant.protocol.input_range_v`: its ``u_range_v``, else 0–10 V).
        The built-in stage saturates at its own ``u_min_v``/``u_max_v``; another range for
        it is an error.
    path : {'auto', 'compiled', 'step'}
        Simulator: ``'auto'`` compiles on the built-in stage and steps otherwise.

    Returns
    -------
    TrackingResult
        Signals and metrics (µm, V).

    """
    plant = as_plant(plant)
    if abs(plant.fs - trajectory.fs_hz) > 1e-9 * plant.fs:
        raise ValueError(
            f"trajectory sampled at {trajectory.fs_hz:g} Hz but the plant runs at {plant.fs:g} Hz"
        )
    if path not in ("auto", "compiled", "step"):
        raise ValueError(f"path must be 'auto', 'compiled' or 'step', got {path!r}")
    u_ff = feedforward_signal(feedforward, trajectory)
    fb = _NoFeedback() if feedback is None else feedback
    fb.reset()
    is_stage = isinstance(plant, PiezoStage)
    own_range = input_range_v(plant)
    if u_limits_v is None:
        u_limits_v = own_range
    elif is_stage and tuple(float(v) for v in u_limits_v) != own_range:
        raise ValueError(
            f"u_limits_v = {tuple(u_limits_v)} V differs from the built-in stage's input range "
            f"{own_range} V; set StageParams.u_min_v / u_max_v instead"
        )
    compiled_ok = is_stage and hasattr(fb, "casadi_function")
    if path == "compiled" and not compiled_ok:
        raise ValueError(
            "the compiled path needs the built-in PiezoStage and a feedback block with "
            "casadi_function(); use path='step'"
        )
    use_compiled = compiled_ok and path != "step"
    if isinstance(plant, OpenLoopPlant):
        if feedback is not None:
            plant.step(0.0)  # raises the explanatory TypeError
        lo, hi = u_limits_v
        u = np.clip(u_ff, lo, hi)
        y_after = plant.simulate(u)
        y = np.concatenate([[float(y_initial_um)], y_after[:-1]])
        y_true, u_fb = None, np.zeros_like(u)
        n_sat = int(np.count_nonzero((u_ff < lo) | (u_ff > hi)))
    elif use_compiled:
        y, y_true, u_fb, u, n_sat = _run_compiled(plant, fb, trajectory, u_ff, seed, y_initial_um)
    else:
        y, y_true, u_fb, u, n_sat = _run_steps(
            plant, fb, trajectory, u_ff, seed, y_initial_um, u_limits_v
        )
    return TrackingResult(
        trajectory=trajectory,
        y=y,
        y_true=y_true,
        u_ff=u_ff,
        u_fb=u_fb,
        u=u,
        n_saturated=n_sat,
        window=window_mask(trajectory, window),
        path="compiled" if use_compiled else "step",
    )
