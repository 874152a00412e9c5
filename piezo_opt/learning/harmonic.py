"""Learning per harmonic in noise and under drift (docs/design.md §8).

Which harmonics to learn, how fast, and when the loop model no longer holds. A real sensor
gives every run its own noise, and each measured error ``e`` that a run-to-run rule feeds back
puts that run's noise into the next feedforward table. A fixed filter ``u_ff ← Q·(u_ff + L·e)``
with ``Q`` open to Nyquist learns the noise at every harmonic on
every run, and its floor is set by the noise it keeps injecting. :class:`HarmonicLearning`
decides per harmonic ``k`` of the period, from the run's own measured error ``E_k`` and the
variance ``v_k = N·σ²·|Ŝ_k|²`` that white sensor noise of σ (µm) gives that DFT bin through
the loop's sensitivity:

- **which harmonics to learn**: a harmonic enters learning once ``|E_k|²/v_k`` exceeds the
  threshold at which a noise-only bin would enter with probability ``false_alarm`` over the
  whole period (``|E_k|²/v_k`` of noise alone is exponential with mean 1); the others are
  never touched, so their noise is never learned;
- **how fast**: while ``|E_k|²/v_k > fast_snr`` (the error is well above the noise) at the
  largest gain γ_k of :data:`HARMONIC_GAMMAS` whose contraction ``|1 − γ_k·P·S/(P̂·Ŝ)|`` is
  at most ``margin`` on every model of the set; below it, averaging (γ = 1/(m + 1) after m
  runs near the noise), which makes the table converge to the mean instead of the last
  noise;
- **the loop's response on the operating trajectory**: a change of the error far above the
  noise (``|ΔE_k|²/v_k > secant_snr``) that the harmonic's own table change explains refines
  its ``P·S`` estimate by the secant ``−ΔE_k/ΔU_k`` (hysteresis makes the large-signal
  response differ from the small-signal model's);
- **when the model no longer holds**: a run whose error grows by more than ``growth_tol``
  over the previous one is the monitor's trigger. The mode of the loop model is then refitted
  (``f_n``, ζ) to the secants of the harmonics within ``mode_window`` of it — a
  re-identification from the runs' own data — the model set and the gains are redesigned
  around it, and the learning restarts from the better previous table. Without a mode (or too
  few harmonics near it) the gains of the harmonics that grew are halved instead.

:class:`~piezo_opt.learning.harmonic_session.DriftCompensation` handles the part no
periodic table reaches: the mean error of the
scored period that the integrator leaves while it follows creep over a short record (``L`` is
0 at DC). It adds a ramp over the record, ``α·t/T``, whose gain is learned from that mean
error through the loop model's response to the ramp.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from piezo_opt.control.identification import LoopIdentification
from piezo_opt.learning.filter import controller_model, response_at
from piezo_opt.validation import finite_array, finite_positive, positive_int

__all__ = [
    "HARMONIC_GAMMAS",
    "HarmonicLearning",
    "HarmonicSettings",
    "MonitorEvent",
    "noise_floor_um",
]

#: Runs over which the mean test of a harmonic not learning yet keeps its false-alarm rate.
MEAN_TEST_RUNS = 50

#: Two consecutive secants of one harmonic agree when they differ by less than this (-).
SECANT_PAIR_AGREEMENT = 0.3

#: A pair of agreeing secants may move a harmonic's estimate this many times (or 1/this) (-).
SECANT_PAIR_RANGE = 3.0

#: Candidate learning gains γ per harmonic, largest first: each harmonic takes the largest
#: one its model set certifies.
HARMONIC_GAMMAS: tuple[float, ...] = (1.0, 0.85, 0.7, 0.5, 0.35, 0.25)


@dataclass(frozen=True)
class HarmonicSettings:
    """Settings of :class:`HarmonicLearning` (all dimensionless).

    Parameters
    ----------
    gammas : tuple of float, default :data:`HARMONIC_GAMMAS`
        Candidate gains γ per harmonic.
    margin : float, default 0.9
        Largest certified contraction ``|1 − γ·P·S/(P̂·Ŝ)|`` over the model set.
    false_alarm : float, default 0.05
        Probability that a noise-only harmonic of the period enters learning.
    fast_snr : float, default 25
        ``|E_k|²/v_k`` above which a harmonic learns at its certified gain ((5σ)²); below it,
        averaging.
    secant_snr : float, default 1e4
        ``|ΔE_k|²/v_k`` above which a change refines the harmonic's ``P·S`` by its secant
        ((100σ)²).
    secant_trust : float, default 0.5
        A secant is accepted within this relative distance of the current estimate, and when
        the harmonic's own table change predicts at least half the change of its error.
    growth_tol : float, default 0.05
        A run whose e_rms exceeds the previous run's by this fraction triggers the monitor.
    mode_window : float, default 0.3
        Harmonics within this relative distance of the mode refit it.
    mode_shift : float, default 0.01
        Mode shift (±) of the model set built around a refitted mode.
    """

    gammas: tuple[float, ...] = HARMONIC_GAMMAS
    margin: float = 0.9
    false_alarm: float = 0.05
    fast_snr: float = 25.0
    secant_snr: float = 1e4
    secant_trust: float = 0.5
    growth_tol: float = 0.05
    mode_window: float = 0.3
    mode_shift: float = 0.01

    def __post_init__(self) -> None:
        gammas = tuple(finite_positive("gammas", g) for g in self.gammas)
        if not gammas:
            raise ValueError("gammas must not be empty")
        object.__setattr__(self, "gammas", gammas)
        for name in ("fast_snr", "secant_snr", "growth_tol", "mode_window", "mode_shift"):
            finite_positive(name, getattr(self, name))
        for name in ("margin", "false_alarm", "secant_trust"):
            v = finite_positive(name, getattr(self, name))
            if v >= 1.0:
                raise ValueError(f"{name} must be in (0, 1), got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "gammas": list(self.gammas),
            "margin": self.margin,
            "false_alarm": self.false_alarm,
            "fast_snr": self.fast_snr,
            "secant_snr": self.secant_snr,
            "secant_trust": self.secant_trust,
            "growth_tol": self.growth_tol,
            "mode_window": self.mode_window,
            "mode_shift": self.mode_shift,
        }


@dataclass(frozen=True)
class MonitorEvent:
    """What the contraction monitor did after a run whose error grew.

    Attributes
    ----------
    run : int
        The run (1-based) whose error grew.
    grown_hz : tuple of float
        Harmonics whose error grew beyond the noise (Hz).
    action : str
        ``'mode refit'``, ``'gains halved'`` (the harmonics that grew away from the mode take
        their secant and half their gain) or both, joined by ``' + '``.
    mode_hz, zeta : float or None
        The refitted mode (Hz) and damping, for a refit.
    n_secants : int
        Harmonics whose secants the refit used.
    """

    run: int
    grown_hz: tuple[float, ...]
    action: str
    mode_hz: float | None = None
    zeta: float | None = None
    n_secants: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "run": self.run,
            "grown_hz": list(self.grown_hz),
            "action": self.action,
            "mode_hz": self.mode_hz,
            "zeta": self.zeta,
            "n_secants": self.n_secants,
        }


def _loop_responses(
    models: list[Any], c: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``P·S`` of every model (models × points) and ``S`` of the first at ``z``."""
    ps, s0 = [], None
    for m in models:
        p = response_at(m, z)
        s = 1.0 / (1.0 + p * c)
        ps.append(p * s)
        s0 = s if s0 is None else s0
    return np.array(ps), s0


def noise_floor_um(
    plant_model: Any, controller: Any, fs_hz: float, n_period: int, noise_um: float
) -> float:
    """Return the rms true-position error that sensor noise alone leaves in closed loop (µm).

    White sensor noise of σ moves the true position by ``−T·n`` (``T = P·C/(1 + P·C)``): over a
    period of N samples its rms is ``σ·sqrt(mean_k |T(f_k)|²)`` over the N DFT bins. No
    learning removes it; it is the floor a learner is judged against.

    Parameters
    ----------
    plant_model : control.LTI
        Discrete loop model u (V) → y (µm).
    controller : object
        The feedback law (LTI, ``PIDGains`` or an object with ``transfer_function()`` or
        ``.gains``).
    fs_hz : float
        Sample rate (Hz).
    n_period : int
        Samples of the period.
    noise_um : float
        Sensor-noise σ (µm).
    """
    n = positive_int("n_period", n_period)
    fs = finite_positive("fs_hz", fs_hz)
    f = np.fft.fftfreq(n, 1.0 / fs)
    z = np.exp(2j * np.pi * f / fs)
    p = response_at(plant_model, z)
    # an integrator is infinite at DC, where T = 1: python-control warns, T does not need it
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        c = response_at(controller_model(controller), z)
        pc = p * c
        t = np.where(np.isfinite(pc), pc / (1.0 + pc), 1.0)
    return float(noise_um) * float(np.sqrt(np.mean(np.abs(t) ** 2)))


def _refitted(ident: LoopIdentification, f_n: float, zeta: float) -> LoopIdentification:
    """Return the identification with every fit's first mode moved to the refitted one."""
    f0 = ident.nominal.modes[0][0]
    fits = tuple(
        replace(f, modes=((f.modes[0][0] * f_n / f0, zeta), *f.modes[1:])) if f.modes else f
        for f in ident.fits
    )
    return replace(ident, fits=fits)


@dataclass
class _History:
    """The previous run: its error and table at the learned harmonics, its e_rms, its table."""

    e: np.ndarray
    u: np.ndarray
    e_rms_um: float
    table_v: np.ndarray = field(repr=False)


class HarmonicLearning:
    """Noise-aware learning of one period's feedforward table, harmonic by harmonic.

    See the module docstring for the rule. Each :meth:`step` takes the table a run played,
    the run's measured error over its last period and its e_rms, and returns the next table.

    Parameters
    ----------
    loop : LoopIdentification
        The identified loop (:func:`~piezo_opt.control.identification.identify_loop`): its
        model set certifies the gains, its nominal fit is what the monitor refits.
    controller : object
        The feedback law (LTI, ``PIDGains`` or an object with ``transfer_function()`` or
        ``.gains``), discrete at ``fs_hz``.
    fs_hz : float
        Sample rate (Hz).
    n_period : int
        Samples of one period of the reference.
    noise_um : float
        σ of the white sensor noise (µm): the plant's own, or measured.
    settings : HarmonicSettings, optional
        The rule's settings.

    Attributes
    ----------
    active : numpy.ndarray
        Harmonics learning now (bool, one per learned harmonic ``1 … (N − 1)//2``).
    events : list of MonitorEvent
        What the monitor did.
    loop : LoopIdentification
        The loop as refitted by the monitor (the given one until a refit).
    """

    def __init__(
        self,
        loop: LoopIdentification,
        controller: Any,
        fs_hz: float,
        n_period: int,
        noise_um: float,
        *,
        settings: HarmonicSettings | None = None,
    ) -> None:
        self.settings = settings if settings is not None else HarmonicSettings()
        self.fs_hz = finite_positive("fs_hz", fs_hz)
        self.n_period = positive_int("n_period", n_period)
        if self.n_period < 4:
            raise ValueError(f"n_period must be at least 4 samples, got {self.n_period}")
        self.noise_um = finite_positive("noise_um", noise_um)
        self.loop = loop
        self._ctrl = controller_model(controller)
        self.learned = np.arange(1, (self.n_period - 1) // 2 + 1)
        self.freqs_hz = self.learned * self.fs_hz / self.n_period
        self._z = np.exp(2j * np.pi * self.freqs_hz / self.fs_hz)
        self._c = response_at(self._ctrl, self._z)
        self._design(loop)
        m = self.learned.size
        self.enter_snr = math.log(m / self.settings.false_alarm)
        # the mean test is repeated every run: its false alarms over a long session too
        self.enter_snr_mean = math.log(m * MEAN_TEST_RUNS / self.settings.false_alarm)
        self._g_prev = np.full(m, np.nan, dtype=complex)
        self._cand_prev = np.zeros(m, dtype=bool)
        self._sum = np.zeros(m, dtype=complex)
        self._count = np.zeros(m)
        self.active = np.zeros(m, dtype=bool)
        self._quiet_runs = np.zeros(m)
        self._hist: _History | None = None
        self.events: list[MonitorEvent] = []
        self.n_secants = 0
        self.runs = 0

    # -- the model set and the gains it certifies --------------------------------------------
    def _model_set(self, loop: LoopIdentification) -> list[Any]:
        nom = loop.nominal
        models = [nom.model()]
        lo, hi = loop.slope_range_um_per_v
        models += [nom.model(lo), nom.model(hi)]
        models += [f.model() for f in loop.fits[1:]]
        if nom.modes:
            shift = max(self.settings.mode_shift, float(loop.mode_shift))
            models += [nom.model(mode_scale=1.0 + s * shift) for s in (-1.0, 1.0)]
        return models

    def _design(self, loop: LoopIdentification) -> None:
        ps, s0 = _loop_responses(self._model_set(loop), self._c, self._z)
        self.ps = ps[0].copy()
        ratio = ps / ps[0]
        gain = np.zeros(self.learned.size)
        for g in sorted(self.settings.gammas):
            ok = np.abs(1.0 - g * ratio).max(axis=0) <= self.settings.margin
            gain = np.where(ok, g, gain)
        self.gain_max = gain
        self.variance = self.n_period * self.noise_um**2 * np.abs(s0) ** 2

    # -- one learning step ---------------------------------------------------------------------
    def step(self, table_v: np.ndarray, e_um: np.ndarray, e_rms_um: float) -> np.ndarray:
        """Return the next period's table (V) after a run.

        Parameters
        ----------
        table_v : numpy.ndarray
            The periodic table the run played over its last period, ``n_period`` samples (V).
        e_um : numpy.ndarray
            The run's measured error ``r − y`` over its last period (µm).
        e_rms_um : float
            The run's e_rms (µm), the monitor's measure.

        Returns
        -------
        numpy.ndarray
            The next table, ``n_period`` samples (V), not clipped.
        """
        n = self.n_period
        table = finite_array("table_v", table_v, ndim=1)
        err = finite_array("e_um", e_um, ndim=1)
        if table.size != n or err.size != n:
            raise ValueError(
                f"table_v and e_um must have n_period = {n} samples, got {table.size}, {err.size}"
            )
        self.runs += 1
        spec_u = np.fft.rfft(table)
        e_k = np.fft.rfft(err)[self.learned]
        prev = self._hist
        grown = self._grown(e_k, prev, e_rms_um)
        if grown is not None:
            self._monitor(e_k, spec_u[self.learned], prev, grown)
            spec_u, e_k, e_rms_um = np.fft.rfft(prev.table_v), prev.e, prev.e_rms_um
        elif prev is not None:
            self._refine(e_k, spec_u[self.learned], prev)
        self._hist = _History(e_k.copy(), spec_u[self.learned].copy(), float(e_rms_um), table)
        gain, e_used = self._gains(e_k)
        spec_u[self.learned] += gain * e_used / self.ps
        return np.fft.irfft(spec_u, n=n)

    def _gains(self, e_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return each harmonic's gain and the error it learns from.

        A harmonic not learning yet keeps the mean of its error over the runs since it was
        last changed (its table is the same, so only the noise differs): a small error that
        repeats enters once the mean is significant, and learns from that mean.
        """
        self._sum += e_k
        self._count += 1.0
        mean = self._sum / self._count
        can = self.gain_max > 0
        snr = np.abs(e_k) ** 2 / self.variance
        snr_mean = self._count * np.abs(mean) ** 2 / self.variance
        by_mean = ~self.active & can & (snr_mean > self.enter_snr_mean) & (snr <= self.enter_snr)
        self.active |= (snr > self.enter_snr) & can
        fast = snr > self.settings.fast_snr
        self._quiet_runs = np.where(fast, 0.0, self._quiet_runs + 1.0)
        g = np.where(fast, self.gain_max, np.minimum(self.gain_max, 1.0 / (self._quiet_runs + 1)))
        g = np.where(self.active, g, 0.0)
        e_used = e_k.copy()
        if by_mean.any():
            self.active |= by_mean
            g = np.where(by_mean, self.gain_max * (1.0 - 1.0 / snr_mean), g)
            e_used = np.where(by_mean, mean, e_used)
        # an active harmonic's table changes every run: its mean starts again
        self._sum = np.where(self.active, 0.0, self._sum)
        self._count = np.where(self.active, 0.0, self._count)
        return g, e_used

    def _refine(self, e_k: np.ndarray, u_k: np.ndarray, prev: _History) -> None:
        """Refine ``P·S`` by secants ``−ΔE_k/ΔU_k`` of changes far above the noise.

        Two ways in: one secant of a change above ``secant_snr`` (in noise variances) within
        ``secant_trust`` of the estimate, or two consecutive secants of changes above a tenth
        of it that agree within :data:`SECANT_PAIR_AGREEMENT` (their mean; up to
        :data:`SECANT_PAIR_RANGE` times away from the estimate: hysteresis can make the
        large-signal response at a harmonic that far from the small-signal model's). Either
        way the harmonic's own table change must drive the change of its error.
        """
        d_e, d_u = e_k - prev.e, u_k - prev.u
        snr = np.abs(d_e) ** 2 / self.variance
        with np.errstate(all="ignore"):
            g = -d_e / d_u
            drive = np.abs(self.ps * d_u)
            ok = (
                self.active
                & (snr > self.settings.secant_snr)
                & np.isfinite(g)
                & (np.abs(g / self.ps - 1.0) < self.settings.secant_trust)
                & (drive > 0.5 * np.abs(d_e))
            )
            cand = (
                self.active
                & (snr > 0.1 * self.settings.secant_snr)
                & np.isfinite(g)
                & (np.abs(np.log(np.abs(g / self.ps))) < math.log(SECANT_PAIR_RANGE))
                & (drive > 0.3 * np.abs(d_e))
            )
            agree = np.abs(g / self._g_prev - 1.0) < SECANT_PAIR_AGREEMENT
            pair = cand & self._cand_prev & agree & ~ok
            paired = np.where(pair, 0.5 * (g + self._g_prev), self.ps)
        self.ps = np.where(ok, g, paired)
        self._g_prev = np.where(cand, g, self._g_prev)
        self._cand_prev = cand
        self.n_secants += int(ok.sum() + pair.sum())

    def _grown(self, e_k: np.ndarray, prev: _History | None, e_rms_um: float) -> np.ndarray | None:
        """Return the harmonics that grew beyond the noise in a run that grew, else None.

        A run grows when its e_rms exceeds the previous run's by ``growth_tol``; it counts
        only if some learned harmonic's error grew by more than the noise can explain
        (its power by ``fast_snr`` times the bin's noise variance, and by 20 %): at the noise
        floor e_rms moves by a few percent from run to run on its own.
        """
        if prev is None or not e_rms_um > (1.0 + self.settings.growth_tol) * prev.e_rms_um:
            return None
        grown = (
            self.active
            & (np.abs(e_k) ** 2 - np.abs(prev.e) ** 2 > self.settings.fast_snr * self.variance)
            & (np.abs(e_k) > 1.2 * np.abs(prev.e))
        )
        return grown if grown.any() else None

    def _monitor(self, e_k: np.ndarray, u_k: np.ndarray, prev: _History, grown: np.ndarray) -> None:
        """Act on a run that grew, by where it grew.

        Harmonics that grew near the mode (within ``mode_window``) refit the mode from the
        secants there and redesign the gains. Without that refit, every harmonic that grew
        learns at half its gain from then on. (Taking the grown harmonics' own secants as
        their response instead was tried: hysteresis couples the harmonics, those secants
        carry the other harmonics' changes, and a second unit's slow mode ramp then diverged.)
        """
        d_e, d_u = e_k - prev.e, u_k - prev.u
        near = self._near_mode()
        actions = []
        fit = self._refit_mode(d_e, d_u) if (grown & near).any() else None
        if fit is not None:
            f_n, zeta, n_used = fit
            self.loop = _refitted(self.loop, f_n, zeta)
            self._design(self.loop)
            actions.append("mode refit")
        # a refit mode explains the run: the other harmonics that grew were driven by it
        # (hysteresis couples them), and their secants would say so, not their own response
        far = grown if fit is None else np.zeros_like(grown)
        if far.any():
            self.gain_max = np.where(far, 0.5 * self.gain_max, self.gain_max)
            actions.append("gains halved")
        grown_hz = tuple(float(f) for f in self.freqs_hz[grown])
        if fit is None:
            self.events.append(MonitorEvent(self.runs, grown_hz, " + ".join(actions)))
        else:
            f_n, zeta, n_used = fit
            self.events.append(
                MonitorEvent(self.runs, grown_hz, " + ".join(actions), f_n, zeta, n_used)
            )

    def _near_mode(self) -> np.ndarray:
        """Harmonics within ``mode_window`` of the loop model's mode (none without a mode)."""
        nom = self.loop.nominal
        if not nom.modes:
            return np.zeros(self.learned.size, dtype=bool)
        return np.abs(self.freqs_hz / nom.modes[0][0] - 1.0) < self.settings.mode_window

    def _refit_mode(self, d_e: np.ndarray, d_u: np.ndarray) -> tuple[float, float, int] | None:
        """``(f_n, ζ, harmonics used)`` of the mode fitted to the secants near it, or None."""
        nom = self.loop.nominal
        if not nom.modes:
            return None
        f_n, zeta = nom.modes[0]
        with np.errstate(all="ignore"):
            g = -d_e / d_u
        snr = np.abs(d_e) ** 2 / self.variance
        near = (
            (np.abs(self.freqs_hz / f_n - 1.0) < self.settings.mode_window)
            & np.isfinite(g)
            & (snr > self.settings.fast_snr)
            & (np.abs(self.ps * d_u) > 0.1 * np.abs(d_e))  # the table's own change drove it
            & self.active
        )
        if not near.any():
            return None
        weight = np.sqrt(snr[near])
        weight = np.concatenate([weight, weight]) / weight.sum()

        def residual(theta: np.ndarray) -> np.ndarray:
            fit = replace(nom, modes=((float(theta[0]), float(theta[1])), *nom.modes[1:]))
            ps, _ = _loop_responses([fit.model()], self._c[near], self._z[near])
            r = np.log(ps[0] / g[near])
            return np.concatenate([r.real, r.imag]) * weight

        lo = [f_n * (1.0 - self.settings.mode_window), 0.2 * zeta]
        hi = [f_n * (1.0 + self.settings.mode_window), 5.0 * zeta]
        best = None
        for scale in (0.9, 0.95, 1.0, 1.05, 1.1):
            sol = least_squares(residual, [f_n * scale, zeta], bounds=(lo, hi), loss="soft_l1")
            if best is None or sol.cost < best.cost:
                best = sol
        return float(best.x[0]), float(best.x[1]), int(near.sum())

    def report(self) -> dict[str, Any]:
        """Plain-data summary: active harmonics, secants, the monitor's events, the settings."""
        return {
            "n_harmonics": int(self.learned.size),
            "n_active": int(self.active.sum()),
            "enter_snr": self.enter_snr,
            "n_secants": self.n_secants,
            "events": [e.to_dict() for e in self.events],
            "settings": self.settings.to_dict(),
        }
