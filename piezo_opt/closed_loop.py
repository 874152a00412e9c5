"""Closed-loop simulation: feedforward + feedback around any Plant.

At sample k the loop measures ``y[k]`` (the position the plant returned for the previous
sample; ``y_initial_um`` before the first), forms ``e[k] = r[k] − y[k]``, the feedback
``u_fb[k]`` and the total ``u[k] = sat(u_ff[k] + u_fb[k])`` in ``[u_min, u_max]`` V, and
applies it for one sample. Every controller of a study is a feedforward signal plus an
optional feedback block run through this one function, so their numbers are comparable.

On a plant with a whole-run path (:class:`~piezo_opt.plant.protocol.WholeRunPlant`: the
built-in :class:`~piezo_opt.plant.stage.PiezoStage`) the whole loop (feedforward signal,
feedback law and stage) runs in one call of a compiled record loop
(:mod:`piezo_opt.plant.whole_run`); any other Plant runs in a Python step loop. Both give the
same numbers on the built-in stage.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from piezo_opt.metrics import e_max, e_rms, window_mask
from piezo_opt.plant.protocol import (
    OpenLoopPlant,
    Plant,
    WholeRunPlant,
    as_plant,
    input_range_v,
)
from piezo_opt.plant.stage import check_signal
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
        Any Plant; one with a whole-run path (the built-in ``PiezoStage``) runs compiled.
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
    whole_run = isinstance(plant, WholeRunPlant)
    own_range = input_range_v(plant)
    if u_limits_v is None:
        u_limits_v = own_range
    elif whole_run and tuple(float(v) for v in u_limits_v) != own_range:
        raise ValueError(
            f"u_limits_v = {tuple(u_limits_v)} V differs from the plant's own input range "
            f"{own_range} V, at which it saturates; change the plant's range instead "
            "(StageParams.u_min_v / u_max_v on the built-in stage)"
        )
    compiled_ok = whole_run and hasattr(fb, "casadi_function")
    if path == "compiled" and not compiled_ok:
        raise ValueError(
            "the compiled path needs a plant with a whole-run path (run_closed_loop, as the "
            "built-in PiezoStage) and a feedback block with casadi_function(); use path='step'"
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
        y, y_true, u_fb, u, n_sat = plant.run_closed_loop(
            fb, trajectory.r, u_ff, seed, y_initial_um
        )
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
