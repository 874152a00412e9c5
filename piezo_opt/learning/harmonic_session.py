"""A session of noise-aware learning: the rule's inputs, its state, and the drift ramp.

:class:`HarmonicRule` holds what a session needs (the identified loop, σ, the settings of
:class:`~piezo_opt.learning.harmonic.HarmonicLearning`, whether to learn the ramp);
:meth:`HarmonicRule.start` builds the :class:`HarmonicSession` that turns each run into the
next period's table. :class:`DriftCompensation` is the ramp over the record that cancels the
scored period's mean error (docs/design.md §8). :class:`~piezo_opt.learning.ilc.PeriodicILC`
and :class:`~piezo_opt.learning.learner.RunToRunLearner` learn through a session.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import control
import numpy as np

from piezo_opt.control.identification import LoopIdentification, identify_loop
from piezo_opt.learning.filter import controller_model
from piezo_opt.learning.harmonic import HarmonicLearning, HarmonicSettings
from piezo_opt.learning.periodic import period_samples
from piezo_opt.plant.protocol import input_range_v, sensor_noise_um
from piezo_opt.validation import finite_positive, positive_int

__all__ = ["DriftCompensation", "HarmonicRule", "HarmonicSession"]


class DriftCompensation:
    """A ramp over the record that cancels the scored period's mean error (V).

    Over a short record the integrator is still following creep, and the scored (last)
    period keeps a mean error that no periodic table can remove (``L`` is 0 at DC). The ramp
    ``α·t/T`` through ``P·S`` moves that mean by ``α·s``, ``s`` the loop model's mean response
    to the unit ramp over the last period; each step sets ``α ← α + γ·ē/s``.

    Parameters
    ----------
    plant_model : control.LTI
        Discrete nominal loop model u (V) → y (µm).
    controller : object
        The feedback law, as :class:`HarmonicLearning` takes it.
    n_samples : int
        Samples of the record.
    fs_hz : float
        Sample rate (Hz).
    n_period : int
        Samples of the scored period (the last).
    gain : float, default 0.7
        Learning gain γ (-).
    """

    def __init__(
        self,
        plant_model: Any,
        controller: Any,
        n_samples: int,
        fs_hz: float,
        n_period: int,
        *,
        gain: float = 0.7,
    ) -> None:
        n = positive_int("n_samples", n_samples)
        self.n_period = positive_int("n_period", n_period)
        self.gain = finite_positive("gain", gain)
        t = np.arange(n) / finite_positive("fs_hz", fs_hz)
        self.shape = t / t[-1] if n > 1 else np.zeros(n)
        ps = control.feedback(plant_model, controller_model(controller))
        y = control.forced_response(ps, T=t, U=self.shape).outputs
        self.sensitivity_um_per_v = float(np.mean(np.asarray(y)[-self.n_period :]))
        self.alpha_v = 0.0

    def step(self, e_um: np.ndarray) -> np.ndarray:
        """Update α from a run's measured error over the record (µm); return the ramp (V)."""
        mean_e = float(np.mean(np.asarray(e_um, dtype=float)[-self.n_period :]))
        s = self.sensitivity_um_per_v
        if math.isfinite(mean_e) and abs(s) > 0.0:
            self.alpha_v += self.gain * mean_e / s
        return self.alpha_v * self.shape


@dataclass(frozen=True)
class HarmonicRule:
    """The inputs of noise-aware learning for a session: the loop, σ, the settings, the ramp.

    :meth:`start` builds the :class:`HarmonicSession` of one session on a plant, a periodic
    reference and a feedback law; :class:`~piezo_opt.learning.ilc.PeriodicILC` and
    :class:`~piezo_opt.learning.learner.RunToRunLearner` (target 'filtered') learn through it.

    Parameters
    ----------
    loop : LoopIdentification, optional
        The identified loop; default identified on the plant at the start of the session
        (:func:`~piezo_opt.control.identification.identify_loop`, mode set
        ``settings.mode_shift``).
    noise_um : float, optional
        σ of the sensor noise (µm); default the plant's ``sensor_noise_um``, else the noise
        the identification measured.
    settings : HarmonicSettings, optional
        The rule's settings.
    drift : bool, default True
        Learn the ramp of :class:`DriftCompensation`.
    """

    loop: LoopIdentification | None = None
    noise_um: float | None = None
    settings: HarmonicSettings | None = None
    drift: bool = True

    def start(
        self, plant: Any, trajectory: Any, feedback: Any, *, seed: int | None = 0
    ) -> HarmonicSession:
        """Return the session's learning state on ``plant`` for one period of ``trajectory``.

        ``seed`` seeds the identification when ``loop`` is not given (None: 0).
        """
        settings = self.settings if self.settings is not None else HarmonicSettings()
        n = period_samples(trajectory)
        loop = self.loop
        if loop is None:
            loop = identify_loop(
                plant, seed=0 if seed is None else seed, min_mode_shift=settings.mode_shift
            )
        sigma = self.noise_um if self.noise_um is not None else sensor_noise_um(plant)
        if sigma is None or not sigma > 0.0:
            sigma = float(loop.step.noise_um)
        learning = HarmonicLearning(loop, feedback, trajectory.fs_hz, n, sigma, settings=settings)
        drift = (
            DriftCompensation(
                loop.nominal.model(), feedback, trajectory.n_samples, trajectory.fs_hz, n
            )
            if self.drift
            else None
        )
        return HarmonicSession(learning, drift, trajectory.n_samples, input_range_v(plant))


class HarmonicSession:
    """One session's noise-aware learning: each run's result → the next period's table.

    Parameters
    ----------
    learning : HarmonicLearning
        The per-harmonic learning of the period.
    drift : DriftCompensation or None
        The ramp over the record, or none.
    n_samples : int
        Samples of the record.
    u_range_v : tuple of float
        The plant's input range (V) the table is clipped to.

    Attributes
    ----------
    ramp_v : numpy.ndarray
        The ramp the next run adds to the periodic feedforward over the record (V).
    """

    def __init__(
        self,
        learning: HarmonicLearning,
        drift: DriftCompensation | None,
        n_samples: int,
        u_range_v: tuple[float, float],
    ) -> None:
        self.learning = learning
        self.drift = drift
        self.n_period = learning.n_period
        self.u_range_v = u_range_v
        self.ramp_v = np.zeros(positive_int("n_samples", n_samples))

    @property
    def loop_model(self) -> np.ndarray:
        """``P̂·Ŝ`` per rfft bin of the period (µm/V, 0 at DC and Nyquist), as refined."""
        ps = np.zeros(self.n_period // 2 + 1, dtype=complex)
        ps[self.learning.learned] = self.learning.ps
        return ps

    def next_table(self, result: Any) -> np.ndarray:
        """Return the next period's table (V, clipped) from a run; update the ramp.

        The table the run played is its feedforward over the last period minus the ramp;
        the next one is :meth:`HarmonicLearning.step` of it plus the mean feedback of the
        period (the integrator's operating point moved into the feedforward).
        """
        n = self.n_period
        e = np.asarray(result.e_measured, dtype=float)
        table = np.asarray(result.u_ff, dtype=float)[-n:] - self.ramp_v[-n:]
        nxt = self.learning.step(table, e[-n:], result.e_rms_um)
        nxt = nxt + float(np.mean(np.asarray(result.u_fb, dtype=float)[-n:]))
        if self.drift is not None:
            self.ramp_v = self.drift.step(e)
        lo, hi = self.u_range_v
        return np.clip(nxt, lo, hi)

    def report(self) -> dict[str, Any]:
        """Plain-data summary (:meth:`HarmonicLearning.report`, the ramp's gain in V)."""
        out = self.learning.report()
        out["drift_alpha_v"] = None if self.drift is None else self.drift.alpha_v
        return out
