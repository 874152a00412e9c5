"""Data-driven baselines on any Plant: identification experiments and the two controllers.

:func:`identify_baselines` runs two open-loop experiments on the plant through
:func:`piezo_opt.closed_loop.simulate` and identifies everything from the *measured* output
(the plant's own sensor noise; σ = 2.5 nm on the built-in stage), never from the plant's
parameters:

1. static experiment (:func:`static_excitation`): a 1 Hz full-range cosine,
   ``u = 5 − A(t) cos(2π t)`` V with ``A = 4.8`` V for 2 s, then shrinking linearly to
   1.6 V at 4 s (first-order reversal curves); 4 s, 80 000 samples at 20 kHz. It gives the
   MPI model (7 play operators, 3 dead zones: fewer than the built-in stage's 10 and 4).
2. dynamic experiment (:func:`dynamic_excitation`): a smooth 0.1 s ramp to 5 V, 50 ms hold,
   then a periodic multisine of 25 tones (log-spaced harmonics of 20 Hz up to 4 kHz, 0.05 V
   each, random phases from the seed, peak ≈ 0.6 V) for 9 periods of 50 ms (the first
   discarded); 0.6 s, 12 000 samples. It gives the linear part of the Hammerstein model.

The two controllers of the paper's Table III are then

* **IFF**: inverse Hammerstein feedforward, open loop (:class:`HammersteinFeedforward`);
* **IFF+FB**: inverse MPI feedforward (:class:`MPIFeedforward`) plus the feedback loop
  (by default the loop that :func:`piezo_opt.control.design.design_for_stage` designs for the
  built-in stage), and **PID** (that feedback alone) for comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezo_opt.baselines.feedforward import HammersteinFeedforward, MPIFeedforward
from piezo_opt.baselines.hammerstein import HammersteinModel, identify_hammerstein
from piezo_opt.baselines.mpi import DEFAULT_N_DZ, DEFAULT_N_PLAY, MPIModel
from piezo_opt.baselines.mpi_fit import identify_mpi
from piezo_opt.closed_loop import Feedback, TrackingResult, simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.plant.protocol import (
    ModelledPlant,
    Plant,
    as_plant,
    input_range_v,
    sensor_noise_um,
)
from piezo_opt.signals.excitation import multisine_samples, random_phases
from piezo_opt.signals.trajectories import Trajectory

__all__ = [
    "BaselineController",
    "Baselines",
    "dynamic_excitation",
    "identify_baselines",
    "static_excitation",
]


def static_excitation(
    fs_hz: float,
    *,
    freq_hz: float = 1.0,
    duration_s: float = 4.0,
    u_range_v: tuple[float, float] = (0.2, 9.8),
    full_s: float = 2.0,
    final_fraction: float = 1.0 / 3.0,
) -> np.ndarray:
    """Slow large-signal input for the static MPI: a cosine with a shrinking amplitude (V).

    ``u = c − A(t) cos(2π f t)``, ``c`` the middle of ``u_range_v``, ``A`` half its width for
    ``full_s`` seconds, then shrinking linearly to ``final_fraction`` of it at the end.

    Parameters
    ----------
    fs_hz : float
        Sample rate (Hz).
    freq_hz : float, default 1.0
        Frequency (Hz), slow enough for the dynamics to be negligible.
    duration_s : float, default 4.0
        Length (s).
    u_range_v : tuple of float, default (0.2, 9.8)
        Input range of the full-amplitude part (V).
    full_s : float, default 2.0
        Duration of the full-amplitude part (s).
    final_fraction : float, default 1/3
        Amplitude at the end relative to the full amplitude.

    Returns
    -------
    numpy.ndarray
        Input samples (V).

    """
    n = round(duration_s * fs_hz)
    t = np.arange(n) / fs_hz
    lo, hi = u_range_v
    c, a_full = 0.5 * (lo + hi), 0.5 * (hi - lo)
    frac = np.clip((t - full_s) / max(duration_s - full_s, 1e-12), 0.0, 1.0)
    amp = a_full * (1.0 - (1.0 - final_fraction) * frac)
    return c - amp * np.cos(2 * np.pi * freq_hz * t)


def dynamic_excitation(
    fs_hz: float,
    *,
    u_mid_v: float = 5.0,
    f0_hz: float = 20.0,
    f_max_hz: float = 4000.0,
    n_tones: int = 30,
    amplitude_v: float = 0.05,
    n_periods: int = 8,
    seed: int = 0,
) -> tuple[np.ndarray, int, int]:
    """Small-signal broadband input for the linear dynamics: ramp, hold, periodic multisine.

    Parameters
    ----------
    fs_hz : float
        Sample rate (Hz); ``fs_hz / f0_hz`` must be an integer number of samples.
    u_mid_v : float, default 5.0
        Operating point (V).
    f0_hz : float, default 20.0
        Frequency resolution and period ``1/f0`` of the multisine (Hz).
    f_max_hz : float, default 4000.0
        Highest tone (Hz).
    n_tones : int, default 30
        Log-spaced tone count before removing duplicate harmonics.
    amplitude_v : float, default 0.05
        Amplitude of each tone (V).
    n_periods : int, default 8
        Periods used for the estimate (one more is played first and discarded).
    seed : int, default 0
        Seed of the random tone phases.

    Returns
    -------
    u : numpy.ndarray
        Input samples (V).
    skip_samples : int
        Samples before the analysed periods (ramp, hold and the first period).
    period_samples : int
        Samples per multisine period.

    """
    period = round(fs_hz / f0_hz)
    if abs(period - fs_hz / f0_hz) > 1e-9 * period:
        raise ValueError(f"fs_hz / f0_hz = {fs_hz / f0_hz} must be an integer")
    harm = np.unique(np.round(np.logspace(0, math.log10(f_max_hz / f0_hz), n_tones)))
    harm = harm.astype(int)
    phases = random_phases(harm.size, seed)
    n_ramp = round(0.1 * fs_hz)
    n_hold = round(0.05 * fs_hz)
    ramp = u_mid_v * 0.5 * (1 - np.cos(np.pi * np.arange(n_ramp) / n_ramp))
    hold = np.full(n_hold, float(u_mid_v))
    t = np.arange(period * (n_periods + 1)) / fs_hz
    tones = multisine_samples(
        t, f0_hz * harm, np.full(harm.size, amplitude_v), phases, offset=u_mid_v
    )
    u = np.concatenate([ramp, hold, tones])
    return u, n_ramp + n_hold + period, period


def _signal_trajectory(u: np.ndarray, fs_hz: float, name: str) -> Trajectory:
    """Return a zero reference of the right length (the open-loop experiments ignore it)."""
    n = u.size
    zeros = np.zeros(n)
    return Trajectory(
        t=np.arange(n) / fs_hz, r=zeros, v=zeros, a=zeros, jerk=zeros, fs_hz=fs_hz, name=name
    )


@dataclass(eq=False)
class BaselineController:
    """A feedforward block plus an optional feedback law, run by ``closed_loop.simulate``.

    It is itself a feedforward object (``feedforward(trajectory) -> u_ff`` in V), so
    ``simulate(plant, traj, controller, controller.fb)`` runs it; :meth:`simulate` does so.

    Attributes
    ----------
    name : str
        Label (``'IFF'``, ``'IFF+FB'``, ``'PID'``).
    ff : object or None
        Feedforward object with ``.feedforward(trajectory)`` (V), or None.
    fb : Feedback or None
        Feedback law, or None for open loop.

    """

    name: str
    ff: Any = None
    fb: Feedback | None = None

    def feedforward(self, trajectory: Trajectory) -> np.ndarray:
        """Feedforward control for the trajectory (V); zeros without a feedforward block."""
        if self.ff is None:
            return np.zeros(trajectory.n_samples)
        return np.asarray(self.ff.feedforward(trajectory), dtype=float)

    def simulate(self, plant: Plant, trajectory: Trajectory, **kwargs: Any) -> TrackingResult:
        """Run the controller on a plant, see :func:`piezo_opt.closed_loop.simulate`."""
        return simulate(plant, trajectory, self, self.fb, **kwargs)


@dataclass(eq=False)
class Baselines:
    """Identified baseline models and controllers (see :func:`identify_baselines`).

    Attributes
    ----------
    mpi : MPIModel
        Static hysteresis model identified from the static experiment.
    hammerstein : HammersteinModel
        The MPI followed by the identified linear dynamics.
    iff : BaselineController
        Inverse Hammerstein feedforward, open loop.
    iff_fb : BaselineController
        Inverse MPI feedforward plus feedback.
    pid : BaselineController
        The feedback alone.
    report : dict
        Experiments (amount of data, noise, seeds), identification RMSEs and parameters.

    """

    mpi: MPIModel
    hammerstein: HammersteinModel
    iff: BaselineController
    iff_fb: BaselineController
    pid: BaselineController
    report: dict[str, Any] = field(default_factory=dict)

    def controllers(self) -> dict[str, BaselineController]:
        """Return the three controllers by name: IFF, IFF+FB, PID."""
        return {c.name: c for c in (self.iff, self.iff_fb, self.pid)}


def identify_baselines(
    plant: Plant,
    *,
    seed: int = 0,
    feedback: Any = None,
    n_play: int = DEFAULT_N_PLAY,
    n_dz: int = DEFAULT_N_DZ,
    u_limits_v: tuple[float, float] | None = None,
    static_duration_s: float = 4.0,
    static_freq_hz: float = 1.0,
) -> Baselines:
    """Identify the IFF and IFF+FB baselines from measurements on a plant.

    Runs the static and dynamic experiments (module notes) open loop through
    :func:`piezo_opt.closed_loop.simulate`, identifies the MPI from the static record and
    the Hammerstein linear part from the dynamic one, using the measured (noisy) output and
    the applied input only.

    Parameters
    ----------
    plant : Plant
        Any steppable plant (the built-in stage runs compiled).
    seed : int, default 0
        Seeds the measurement noise (``seed + 1`` static, ``seed + 2`` dynamic) and the
        multisine phases.
    feedback : Feedback or FeedbackDesign, optional
        Feedback law of IFF+FB and PID. Default: for a :class:`~piezo_opt.plant.stage.PiezoStage`
        the design of :func:`piezo_opt.control.design.design_for_stage`; required otherwise.
    n_play, n_dz : int, default 7 and 3
        Play operators and dead zones of the identified MPI.
    u_limits_v : tuple of float, optional
        Input range of the plant (V), default its own
        (:func:`~piezo_opt.plant.protocol.input_range_v`: ``u_range_v``, else 0–10 V); the
        static experiment spans 2 %–98 % of it and the feedforward is clipped to it.
    static_duration_s : float, default 4.0
        Length of the static experiment (s).
    static_freq_hz : float, default 1.0
        Frequency of the static experiment (Hz).

    Returns
    -------
    Baselines
        Models, controllers and the identification report.

    Raises
    ------
    ValueError
        Without ``feedback`` for a plant other than the built-in stage.

    """
    plant = as_plant(plant)
    fs = float(plant.fs)
    feedback, fb_design = _feedback_law(plant, feedback)
    if u_limits_v is None:
        u_limits_v = input_range_v(plant)
    lo, hi = u_limits_v
    span = hi - lo
    res_s, res_d, skip, period = _run_experiments(
        plant, seed, u_limits_v, static_duration_s, static_freq_hz
    )
    mpi_fit = identify_mpi(res_s.u, res_s.y, n_play=n_play, n_dz=n_dz, delay_samples=1)
    ham_fit = identify_hammerstein(
        res_s.u,
        res_s.y,
        fs,
        u_dynamic_v=res_d.u,
        y_dynamic_um=res_d.y,
        skip_samples=skip,
        period_samples=period,
        mpi_fit=mpi_fit,
    )
    noise = (
        f"the plant's sensor noise, σ = {1e3 * sensor_noise_um(plant):g} nm"
        if sensor_noise_um(plant) is not None
        else "the plant's own measurement noise"
    )
    mpi_on_dynamic = mpi_fit.predict(res_d.u)
    report = {
        "static_experiment": _static_report(
            res_s, fs, u_limits_v, static_duration_s, static_freq_hz, noise, seed + 1
        ),
        "dynamic_experiment": _dynamic_report(
            res_d, fs, lo + 0.5 * span, skip, period, noise, seed + 2
        ),
        "mpi": mpi_fit.report(),
        "mpi_rmse_on_dynamic_um": float(
            np.sqrt(np.mean((mpi_on_dynamic[skip:] - res_d.y[skip:]) ** 2))
        ),
        "hammerstein": ham_fit.report(),
        "feedback": fb_design,
    }
    return Baselines(
        mpi=mpi_fit.model,
        hammerstein=ham_fit.model,
        iff=BaselineController(
            "IFF", HammersteinFeedforward(ham_fit.model, u_limits_v=u_limits_v), None
        ),
        iff_fb=BaselineController(
            "IFF+FB",
            MPIFeedforward(mpi_fit.model, delay_samples=1, u_limits_v=u_limits_v),
            feedback,
        ),
        pid=BaselineController("PID", None, feedback),
        report=report,
    )


def _run_experiments(
    plant: Plant,
    seed: int,
    u_limits_v: tuple[float, float],
    static_duration_s: float,
    static_freq_hz: float,
) -> tuple[TrackingResult, TrackingResult, int, int]:
    """Run the static and dynamic experiments open loop (noise seeds ``seed + 1``, ``+ 2``).

    Returns the two records, the samples before the analysed multisine periods and the
    samples per period.
    """
    fs = float(plant.fs)
    lo, hi = u_limits_v
    span = hi - lo
    u_s = static_excitation(
        fs,
        freq_hz=static_freq_hz,
        duration_s=static_duration_s,
        u_range_v=(lo + 0.02 * span, hi - 0.02 * span),
        full_s=0.5 * static_duration_s,
    )
    res_s = simulate(
        plant, _signal_trajectory(u_s, fs, "static identification"), u_s, seed=seed + 1
    )
    u_d, skip, period = dynamic_excitation(fs, u_mid_v=lo + 0.5 * span, seed=seed)
    res_d = simulate(
        plant, _signal_trajectory(u_d, fs, "dynamic identification"), u_d, seed=seed + 2
    )
    return res_s, res_d, skip, period


def _feedback_law(plant: Plant, feedback: Any) -> tuple[Feedback, dict[str, Any] | None]:
    """Return the feedback law to run and its design (or gains) as plain data.

    ``None`` means the design of :func:`~piezo_opt.control.design.design_for_stage` (the
    built-in stage only); a design object (with ``controller()``) gives its controller.
    """
    if feedback is None:
        if not isinstance(plant, ModelledPlant):
            raise ValueError(
                "pass feedback= (a Feedback such as DiscretePID, or a FeedbackDesign) for a "
                "plant that does not know its own model (the built-in PiezoStage does)"
            )
        feedback = design_for_stage(plant)
    if hasattr(feedback, "controller") and not hasattr(feedback, "step"):
        fb_design = feedback.to_dict() if hasattr(feedback, "to_dict") else None
        return feedback.controller(), fb_design
    return feedback, (feedback.gains.to_dict() if hasattr(feedback, "gains") else None)


def _static_report(
    res: TrackingResult,
    fs: float,
    u_limits_v: tuple[float, float],
    duration_s: float,
    freq_hz: float,
    noise: str,
    noise_seed: int,
) -> dict[str, Any]:
    """Report of the static experiment: signal, length, input range (V), noise."""
    lo, hi = u_limits_v
    span = hi - lo
    return {
        "signal": (
            f"u = {lo + 0.5 * span:g} − A(t) cos(2π·{freq_hz:g} Hz·t) V, "
            f"A = {0.48 * span:g} V for {0.5 * duration_s:g} s, then shrinking "
            f"linearly to {0.16 * span:g} V"
        ),
        "duration_s": res.u.size / fs,
        "n_samples": int(res.u.size),
        "u_range_v": [float(res.u.min()), float(res.u.max())],
        "noise": noise,
        "noise_seed": noise_seed,
    }


def _dynamic_report(
    res: TrackingResult,
    fs: float,
    u_mid_v: float,
    skip: int,
    period: int,
    noise: str,
    noise_seed: int,
) -> dict[str, Any]:
    """Report of the dynamic experiment: signal, length, analysed samples, input range (V)."""
    return {
        "signal": (
            f"0.1 s ramp to {u_mid_v:g} V, 50 ms hold, periodic multisine "
            f"(harmonics of 20 Hz to 4 kHz, 0.05 V per tone), {period} samples per period"
        ),
        "duration_s": res.u.size / fs,
        "n_samples": int(res.u.size),
        "n_analysed_samples": int(res.u.size - skip),
        "u_range_v": [float(res.u.min()), float(res.u.max())],
        "noise": noise,
        "noise_seed": noise_seed,
    }
