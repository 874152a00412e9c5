"""The Plant protocol and adapters for user-supplied plants.

Everything downstream of the stage talks to a :class:`Plant`, so the built-in stage, a
user's own simulator or a real stage behind a driver can be controlled and learned from
alike (the model-free promise)::

    class Plant(Protocol):
        fs: float                                   # sample rate (Hz)
        def reset(self, seed: int | None = None) -> None: ...  # relaxed initial state
        def step(self, u: float) -> float: ...      # apply u (V) one sample; return y (µm)

``step`` returns the measured position *after* the sample; a feedback law uses it at the
next sample. A plant may offer more, and the code downstream asks for a capability, never
for a class:

- ``true_position_um`` (a simulator's noise-free position, µm): the closed-loop simulator
  then reports true-position metrics beside the measured ones;
- ``sensor_noise_um`` (σ of its white sensor noise, µm): :func:`sensor_noise_um`;
- ``run_closed_loop(...)``: a whole-run path (:class:`WholeRunPlant`), which
  :func:`piezo_opt.closed_loop.simulate` takes instead of the step loop;
- ``params``, ``linear_model(...)``, ``stroke_um()``: a plant that knows its own model and
  unit variation (:class:`ModelledPlant`: the built-in stage), whose loop is designed from
  that model instead of identified.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from piezo_opt.paper import REFERENCE_RANGE_UM, U_RANGE_V

__all__ = [
    "FunctionPlant",
    "ModelledPlant",
    "OpenLoopPlant",
    "Plant",
    "WholeRunPlant",
    "as_plant",
    "input_range_v",
    "open_loop",
    "reference_range_um",
    "sensor_noise_um",
]


@runtime_checkable
class Plant(Protocol):
    """A sampled plant from control voltage u (V) to measured position y (µm).

    A plant may also say its control input range with an attribute ``u_range_v``
    ``(u_min, u_max)`` (V); without it the paper's 0–10 V is assumed (:func:`input_range_v`).
    """

    fs: float

    def reset(self, seed: int | None = None) -> None:
        """Return to the relaxed initial state; ``seed`` fixes any randomness."""

    def step(self, u: float) -> float:
        """Apply ``u`` (V) for one sample and return the measured position (µm)."""


@runtime_checkable
class WholeRunPlant(Plant, Protocol):
    """A plant that runs a whole closed-loop record in one call (a compiled simulator).

    ``run_closed_loop(feedback, r_um, u_ff_v, seed, y_initial_um)`` returns ``(y, y_true,
    u_fb, u, n_saturated)`` as :meth:`piezo_opt.plant.stage.PiezoStage.run_closed_loop`;
    the plant saturates at its own ``u_range_v``.
    """

    def run_closed_loop(
        self, feedback: Any, r_um: Any, u_ff_v: Any, seed: int | None, y_initial_um: float
    ) -> tuple[Any, ...]:
        """Run the loop over the record; see the class docstring."""


@runtime_checkable
class ModelledPlant(Plant, Protocol):
    """A plant that knows its own model: parameters, linear model, stroke.

    The built-in :class:`~piezo_opt.plant.stage.PiezoStage` (``params`` a
    :class:`~piezo_opt.plant.params.StageParams`, with its unit variation): its feedback loop
    is designed from that model (:func:`piezo_opt.control.design.design_for_stage`) instead of
    identified on the plant as a black box.
    """

    params: Any

    def linear_model(self, slope_um_per_v: float | None = None) -> Any:
        """Linearised plant model (V to µm) at a given local slope (µm/V)."""

    def stroke_um(self) -> float:
        """Position span over the whole input range (µm)."""


def sensor_noise_um(plant: object) -> float | None:
    """Return a plant's sensor-noise σ (µm) if it declares one (``sensor_noise_um``), else None.

    Raises
    ------
    ValueError
        If the declared σ is not a finite number ≥ 0.
    """
    sigma = getattr(plant, "sensor_noise_um", None)
    if sigma is None:
        return None
    sigma = float(sigma)
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"the plant's sensor_noise_um must be a finite σ >= 0 µm, got {sigma}")
    return sigma


def _check_fs(fs: float) -> float:
    fs = float(fs)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"plant sample rate fs must be a positive number of Hz, got {fs}")
    return fs


class FunctionPlant:
    """Adapt a per-sample function ``f(u) -> y`` into a Plant.

    Parameters
    ----------
    step : callable
        ``step(u)`` applies ``u`` (V) for one sample and returns the measured position (µm).
    fs : float
        Sample rate (Hz).
    reset : callable, optional
        ``reset()`` or ``reset(seed)`` bringing the plant back to its initial state.

    """

    def __init__(
        self,
        step: Callable[[float], float],
        fs: float,
        reset: Callable[..., None] | None = None,
    ) -> None:
        if not callable(step):
            raise TypeError(f"step must be callable, got {type(step).__name__}")
        self._step = step
        self._reset = reset
        self.fs = _check_fs(fs)

    def reset(self, seed: int | None = None) -> None:
        """Call the user's reset, passing ``seed`` when it accepts one."""
        if self._reset is None:
            return
        try:
            self._reset(seed)
        except TypeError:
            self._reset()

    def step(self, u: float) -> float:
        """Apply ``u`` (V) for one sample and return the measured position (µm)."""
        y = float(self._step(float(u)))
        if not math.isfinite(y):
            raise ValueError(f"the plant returned a non-finite position {y} for u = {u} V")
        return y


class OpenLoopPlant:
    """Adapt a whole-run simulator ``simulate(u_array, fs) -> y_array`` (open loop only).

    Such a plant cannot be stepped inside a feedback loop; it serves feedforward-only runs
    and data collection through :meth:`simulate`.

    Parameters
    ----------
    simulate : callable
        ``simulate(u, fs)`` with ``u`` the control samples (V) returning the measured
        position after each sample (µm), same length.
    fs : float
        Sample rate (Hz).

    """

    def __init__(self, simulate: Callable[[np.ndarray, float], np.ndarray], fs: float):
        if not callable(simulate):
            raise TypeError(f"simulate must be callable, got {type(simulate).__name__}")
        self._simulate = simulate
        self.fs = _check_fs(fs)

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset: every ``simulate`` call starts from rest."""

    def step(self, u: float) -> float:
        """Refuse: a whole-run simulator cannot be stepped in a loop."""
        raise TypeError(
            "this plant wraps a whole-run simulate(u, fs) function and is open loop only: "
            "it cannot run with feedback. Wrap a per-sample step function (FunctionPlant) "
            "for closed-loop runs; feedforward-only runs (feedback=None) work as they are."
        )

    def simulate(self, u: np.ndarray) -> np.ndarray:
        """Run the user's simulator on ``u`` (V); return the measured positions (µm)."""
        u = np.asarray(u, dtype=float)
        y = np.asarray(self._simulate(u, self.fs), dtype=float)
        if y.shape != u.shape:
            raise ValueError(
                f"the plant's simulate returned shape {y.shape} for input shape {u.shape}"
            )
        if not np.all(np.isfinite(y)):
            raise ValueError("the plant's simulate returned non-finite positions")
        return y


def input_range_v(plant: object) -> tuple[float, float]:
    """Return the control input range (V) of a plant: its ``u_range_v``, else 0–10 V.

    Parameters
    ----------
    plant : object
        A Plant, optionally with an attribute ``u_range_v = (u_min, u_max)`` in V (the
        built-in :class:`~piezo_opt.plant.stage.PiezoStage` has one).

    Returns
    -------
    tuple of float
        ``(u_min, u_max)`` (V); :data:`piezo_opt.paper.U_RANGE_V` when the plant does not say.

    Raises
    ------
    ValueError
        If ``u_range_v`` is not two finite numbers with ``u_min < u_max``.
    """
    return _declared_range(plant, "u_range_v", ("u_min", "u_max"), "V", U_RANGE_V)


def reference_range_um(plant: object) -> tuple[float, float]:
    """Return the span of the studies' references on a plant (µm): its own, else 10–90 µm.

    A plant whose stroke does not hold the paper's 10–90 µm (e.g. a 10 µm scanner) declares
    ``reference_range_um = (low, high)``; the Table III sines then run between ``low`` and
    ``high`` and the polynomial profile spans them.

    Parameters
    ----------
    plant : object
        A Plant, optionally with ``reference_range_um`` (µm).

    Returns
    -------
    tuple of float
        ``(low, high)`` (µm), :data:`piezo_opt.paper.REFERENCE_RANGE_UM` when the plant does
        not say.

    Raises
    ------
    ValueError
        If ``reference_range_um`` is not two finite numbers with ``low < high``.
    """
    return _declared_range(plant, "reference_range_um", ("low", "high"), "µm", REFERENCE_RANGE_UM)


def _declared_range(
    plant: object,
    attr: str,
    names: tuple[str, str],
    unit: str,
    default: tuple[float, float],
) -> tuple[float, float]:
    """Return a plant's optional ``(low, high)`` attribute, checked, or ``default``."""
    value = getattr(plant, attr, None)
    if value is None:
        return default
    lo_name, hi_name = names
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        shape = f"({lo_name}, {hi_name}) in {unit}"
        raise ValueError(f"{attr} must be {shape}, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(
            f"{attr} must be finite with {lo_name} < {hi_name} ({unit}), got {value!r}"
        )
    return (lo, hi)


def as_plant(obj: object, fs: float | None = None) -> Plant:
    """Return ``obj`` as a Plant, wrapping plain functions.

    Parameters
    ----------
    obj : object
        A Plant (has ``fs``, ``reset`` and ``step``), or a per-sample callable
        ``f(u) -> y`` (then ``fs`` is required).
    fs : float, optional
        Sample rate (Hz) for a callable.

    Returns
    -------
    Plant
        The object itself or an adapter.

    Raises
    ------
    TypeError
        If ``obj`` is neither, naming the missing attribute.

    """
    if isinstance(obj, Plant):
        _check_fs(obj.fs)
        return obj
    missing = [name for name in ("fs", "reset", "step") if not hasattr(obj, name)]
    if hasattr(obj, "step") and missing:
        raise TypeError(f"{type(obj).__name__} is not a Plant: it lacks {', '.join(missing)}")
    if callable(obj):
        if fs is None:
            raise TypeError("a plain step function needs fs (Hz): as_plant(f, fs=20000)")
        return FunctionPlant(obj, fs)
    raise TypeError(
        f"{type(obj).__name__} is not a Plant: it needs fs (Hz), reset(seed) and step(u) -> y"
    )


def open_loop(plant: Plant, u: np.ndarray, *, seed: int | None = None) -> np.ndarray:
    """Apply a control signal open loop and return the measured positions.

    Parameters
    ----------
    plant : Plant
        Any Plant; whole-run simulators (the built-in stage, ``OpenLoopPlant``) are run in
        one call, others sample by sample after ``reset(seed)``.
    u : numpy.ndarray, shape (N,)
        Control voltage (V).
    seed : int, optional
        Noise seed for ``reset``.

    Returns
    -------
    numpy.ndarray, shape (N,)
        Measured position after each sample (µm).
    """
    u = np.asarray(u, dtype=float)
    if u.ndim != 1 or not np.all(np.isfinite(u)):
        raise ValueError("u must be a 1-D array of finite voltages (V)")
    if isinstance(plant, OpenLoopPlant):
        return plant.simulate(u)
    whole_run = getattr(plant, "simulate", None)
    if whole_run is not None and hasattr(plant, "params"):  # the built-in PiezoStage
        return whole_run(u, seed=seed).y_um
    plant = as_plant(plant)
    plant.reset(seed)
    return np.array([plant.step(v) for v in u])
