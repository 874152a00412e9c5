"""Model-based learning filter for run-to-run (iterative learning) control of ``u_ff``.

The maths is that of docs/design.md §8. With feedback ``C`` and a linearised plant ``P``, a
feedforward change moves the error by ``Δe = −P·S·Δu_ff`` with ``S = 1/(1 + P·C)``. The
rule applied once per period of a periodic reference,

    u_ff ← Q·(u_ff + L·e),

iterates ``e_{i+1} ≈ Q·(1 − L·P·S)·e_i`` (plus ``(1 − Q)·S·r``, the part of the reference
the filter does not learn) and contracts monotonically where ``|Q·(1 − L·P·S)| < 1`` at
every harmonic the reference excites.

Here ``L = γ·(P̂·Ŝ)⁻¹`` comes from a loop model (``P̂`` the nominal plant model, ``Ŝ`` its
sensitivity with the same ``C``) and ``Q`` is the zero-phase low-pass
``|H_B2(f)|² = 1/(1 + (f/f_c)⁴)`` (the magnitude a second-order Butterworth filter applied
forwards and backwards would have). Both are applied non-causally per period in the DFT
domain (``numpy.fft.rfft`` / ``irfft`` of one period of ``N`` samples at ``fs``): the loop's
delay and its non-minimum-phase zeros need no causal inverse, each harmonic ``k·fs/N`` is
multiplied by its complex ``L_k`` and real ``Q_k``.

The integrator of ``C`` makes ``P·S(0) = 0``: the DC bin is left to the feedback (``L_0 = 0``,
``Q_0 = 1``, the mean of ``u_ff`` is kept). The Nyquist bin of an even period is not
learned either (``L = 0``; the real bin cannot carry a phase).

Convergence over a model set: with the true loop ``P·S`` in place of the model the factor at
harmonic ``k`` is ``|Q_k|·|1 − γ·P·S/(P̂·Ŝ)|``. :func:`design_learning_filter` picks the
largest cut-off (and the first of the candidate γ) for which the maximum of that factor over
the models and the learned harmonics is at most ``margin < 1``.

Noise: with measured error ``e = S·r − P·S·u_ff − S·n`` (sensor noise ``n`` through the
loop), on an exact model each learned harmonic of ``d = S·r − P·S·u_ff`` follows
``d_{i+1} = a·d_i + b·S·n_i`` with ``a = Q·(1 − γ)``, ``b = Q·γ`` (and a mean set by ``Q``),
so its stationary variance is ``|b|²/(1 − |a|²)·|S|²·σ_n²``; for ``Q = 1`` that is
``γ/(2 − γ)·|S|²·σ_n²``. The report's ``noise_gain`` is that ratio per harmonic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np

from piezo_opt.control.pid import PIDGains, controller_tf
from piezo_opt.validation import finite_array, finite_positive, positive_int

__all__ = [
    "LearningFilter",
    "controller_model",
    "design_learning_filter",
    "loop_ps",
    "response_at",
    "zero_phase_lowpass",
]

#: Number of log-spaced candidate cut-offs (Hz) between the fundamental and fs/2 by default.
N_DEFAULT_CUTOFFS = 24


def zero_phase_lowpass(freqs_hz: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """Return the zero-phase low-pass ``Q(f) = 1/(1 + (f/f_c)⁴)`` (real, dimensionless).

    This is ``|H(f)|²`` of a second-order Butterworth low-pass with corner ``f_c``: the
    magnitude of the filter run forwards and backwards, with zero phase.

    Parameters
    ----------
    freqs_hz : numpy.ndarray
        Frequencies (Hz), ≥ 0.
    cutoff_hz : float
        Corner frequency ``f_c`` (Hz), > 0; ``Q(f_c) = 1/2``.

    Returns
    -------
    numpy.ndarray
        ``Q`` at ``freqs_hz`` (-), in ``(0, 1]``.
    """
    fc = finite_positive("cutoff_hz", cutoff_hz)
    x = np.asarray(freqs_hz, dtype=float) / fc
    return 1.0 / (1.0 + x**4)


@dataclass(frozen=True, eq=False)
class LearningFilter:
    """Per-period learning filter ``u_ff ← Q·(u_ff + L·e)`` applied in the DFT domain.

    Parameters
    ----------
    gamma : float
        Learning gain γ (-) of ``L = γ·(P̂·Ŝ)⁻¹``.
    q_cutoff_hz : float
        Corner frequency of the zero-phase low-pass ``Q`` (Hz).
    fs_hz : float
        Sample rate (Hz).
    n_period : int
        Samples in one period ``N``; the harmonics are ``k·fs_hz/N``, ``k = 0 … N//2``.
    freqs_hz : numpy.ndarray
        Frequencies of the ``N//2 + 1`` rfft bins (Hz).
    l_gain : numpy.ndarray
        Complex ``L`` per bin (V/µm); 0 at DC and at the Nyquist bin.
    q_gain : numpy.ndarray
        Real ``Q`` per bin (-); 1 at DC.

    Notes
    -----
    docs/design.md §8. Build one with :func:`design_learning_filter`.
    """

    gamma: float
    q_cutoff_hz: float
    fs_hz: float
    n_period: int
    freqs_hz: np.ndarray = field(repr=False)
    l_gain: np.ndarray = field(repr=False)
    q_gain: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        n = positive_int("n_period", self.n_period)
        nb = n // 2 + 1
        for name, dtype in (("freqs_hz", float), ("l_gain", complex), ("q_gain", float)):
            arr = finite_array(name, getattr(self, name), ndim=1).astype(dtype)
            if arr.shape != (nb,):
                raise ValueError(f"{name} must have n_period//2 + 1 = {nb} entries, got {arr.size}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def update(
        self,
        u_ff: np.ndarray,
        e: np.ndarray,
        *,
        u_range_v: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """Return the next period's feedforward ``Q·(u_ff + L·e)`` (V).

        Parameters
        ----------
        u_ff : numpy.ndarray
            Feedforward applied over one period, ``n_period`` samples (V).
        e : numpy.ndarray
            Measured tracking error ``r − y`` over the same period, ``n_period`` samples (µm),
            in periodic steady state (its first sample follows its last).
        u_range_v : tuple of float, optional
            ``(u_min, u_max)`` (V): clip the result to the input range.

        Returns
        -------
        numpy.ndarray
            The feedforward for the next period, ``n_period`` samples (V).

        Raises
        ------
        ValueError
            For non-finite input, a wrong length or an empty input range.
        """
        n = self.n_period
        u = finite_array("u_ff", u_ff, ndim=1)
        err = finite_array("e", e, ndim=1)
        for name, arr in (("u_ff", u), ("e", err)):
            if arr.size != n:
                raise ValueError(f"{name} must have n_period = {n} samples, got {arr.size}")
        spec = self.q_gain * (np.fft.rfft(u) + self.l_gain * np.fft.rfft(err))
        out = np.fft.irfft(spec, n=n)
        if u_range_v is not None:
            lo, hi = (float(v) for v in u_range_v)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"u_range_v must be finite with u_min < u_max, got {u_range_v!r}")
            out = np.clip(out, lo, hi)
        return out

    @property
    def loop_model(self) -> np.ndarray:
        """``P̂·Ŝ = γ/L`` per rfft bin (µm/V): the loop model ``L`` inverts; 0 where L = 0."""
        ps = np.zeros(self.l_gain.size, dtype=complex)
        learned = self.l_gain != 0
        ps[learned] = self.gamma / self.l_gain[learned]
        return ps

    def with_gamma(self, gamma: float) -> LearningFilter:
        """Return the same filter (same ``Q``, same ``P̂·Ŝ``) with learning gain ``gamma`` (-).

        ``L = γ·(P̂·Ŝ)⁻¹`` scales with γ; ``Q`` is kept (e.g. to show a filter the check
        rejects).
        """
        g = finite_positive("gamma", gamma)
        return LearningFilter(
            gamma=g,
            q_cutoff_hz=self.q_cutoff_hz,
            fs_hz=self.fs_hz,
            n_period=self.n_period,
            freqs_hz=self.freqs_hz,
            l_gain=self.l_gain * (g / self.gamma),
            q_gain=self.q_gain,
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LearningFilter:
        """Rebuild a filter from its :meth:`to_dict` form.

        Raises
        ------
        ValueError
            For a missing key or gains of the wrong length or non-finite values.
        """
        keys = ("gamma", "q_cutoff_hz", "fs_hz", "n_period", "freqs_hz", "l_gain_real")
        missing = [k for k in (*keys, "l_gain_imag", "q_gain") if k not in data]
        if missing:
            raise ValueError(f"learning filter data lacks {', '.join(missing)}")
        l_gain = np.asarray(data["l_gain_real"], dtype=float) + 1j * np.asarray(
            data["l_gain_imag"], dtype=float
        )
        return cls(
            gamma=float(data["gamma"]),
            q_cutoff_hz=float(data["q_cutoff_hz"]),
            fs_hz=float(data["fs_hz"]),
            n_period=int(data["n_period"]),
            freqs_hz=np.asarray(data["freqs_hz"], dtype=float),
            l_gain=l_gain,
            q_gain=np.asarray(data["q_gain"], dtype=float),
        )

    def to_dict(self) -> dict[str, Any]:
        """Return the settings and per-bin gains as plain JSON-ready values."""
        return {
            "gamma": float(self.gamma),
            "q_cutoff_hz": float(self.q_cutoff_hz),
            "fs_hz": float(self.fs_hz),
            "n_period": int(self.n_period),
            "freqs_hz": self.freqs_hz.tolist(),
            "l_gain_real": self.l_gain.real.tolist(),
            "l_gain_imag": self.l_gain.imag.tolist(),
            "q_gain": self.q_gain.tolist(),
        }


def controller_model(controller: Any) -> Any:
    """Return the feedback law as a discrete python-control LTI (e µm → u V).

    Takes an LTI, ``PIDGains``, or an object with ``transfer_function()`` or ``.gains``.
    """
    if callable(getattr(controller, "transfer_function", None)):
        return controller.transfer_function()
    if isinstance(controller, PIDGains):
        return controller_tf(controller)
    gains = getattr(controller, "gains", None)
    if isinstance(gains, PIDGains):
        return controller_tf(gains)
    if isinstance(controller, control.LTI):
        return controller
    raise ValueError(
        "controller must be a discrete python-control LTI (e µm → u V), PIDGains, or have "
        f"transfer_function() or .gains (PIDGains), got {type(controller).__name__}"
    )


def _check_discrete(name: str, sys: Any, ts: float) -> None:
    if not isinstance(sys, control.LTI):
        raise ValueError(f"{name} must be a python-control LTI model, got {type(sys).__name__}")
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise ValueError(f"{name} must be SISO, got {sys.noutputs}×{sys.ninputs}")
    dt = sys.dt
    if dt is None or dt is False or (dt is not True and dt == 0):
        raise ValueError(f"{name} must be discrete-time (dt = 1/fs_hz), got dt={dt!r}")
    if dt is not True and not math.isclose(float(dt), ts, rel_tol=1e-9):
        raise ValueError(f"{name} has dt={dt!r} s, expected 1/fs_hz = {ts!r} s")


def response_at(sys: Any, z: np.ndarray) -> np.ndarray:
    """Return a SISO model's response at the points ``z`` (1-D complex array).

    A state-space model is evaluated as python-control's own fallback does it, point by
    point ``C·(zI − A)⁻¹B + D``, with one batched solve over all points instead of a Python
    loop (the same LAPACK solve per point: the same bits, ~15× faster for the thousands of
    harmonics of a slow period). Other models, and a singular ``zI − A``, go through
    ``sys(z)``.
    """
    if isinstance(sys, control.StateSpace) and sys.nstates >= 2:
        m = z[:, None, None] * np.eye(sys.nstates) - sys.A
        try:
            xr = np.linalg.solve(m, np.broadcast_to(sys.B, (z.size, *sys.B.shape)))
        except np.linalg.LinAlgError:
            pass
        else:
            return (sys.C @ xr + sys.D)[:, 0, 0]
    return np.atleast_1d(np.asarray(sys(z), dtype=complex))


def _loop_ps(name: str, plant: Any, ctrl: Any, z: np.ndarray) -> np.ndarray:
    """``P·S = P/(1 + P·C)`` at the points ``z`` (µm/V), checked finite and stable."""
    p = response_at(plant, z)
    c = response_at(ctrl, z)
    with np.errstate(all="ignore"):
        ps = p / (1.0 + p * c)
    if not np.all(np.isfinite(ps)):
        raise ValueError(f"{name}: P·S is not finite at the harmonics (non-finite model?)")
    if np.any(ps == 0):
        raise ValueError(f"{name}: P·S is zero at a harmonic; L = (P̂·Ŝ)⁻¹ does not exist")
    poles = control.poles(control.feedback(plant, ctrl))
    if not np.all(np.isfinite(poles)):
        raise ValueError(f"{name}: the closed loop has non-finite poles (non-finite model?)")
    if np.any(np.abs(poles) >= 1.0):
        raise ValueError(f"{name}: the closed loop with the controller is unstable")
    return ps


def loop_ps(plant_model: Any, controller: Any, freqs_hz: np.ndarray, fs_hz: float) -> np.ndarray:
    """Return ``P·S = P/(1 + P·C)`` of a discrete loop at frequencies (µm/V).

    Parameters
    ----------
    plant_model : control.LTI
        Discrete SISO model u (V) → y (µm), ``dt = 1/fs_hz``.
    controller : control.LTI or PIDGains or object with ``.gains``
        The feedback, as :func:`design_learning_filter` takes it.
    freqs_hz : numpy.ndarray
        Frequencies (Hz), 1-D.
    fs_hz : float
        Sample rate (Hz).

    Raises
    ------
    ValueError
        For a bad model or controller, a non-finite or zero ``P·S`` or an unstable loop.
    """
    ts = 1.0 / finite_positive("fs_hz", fs_hz)
    ctrl = controller_model(controller)
    _check_discrete("controller", ctrl, ts)
    _check_discrete("plant_model", plant_model, ts)
    z = np.exp(2j * np.pi * finite_array("freqs_hz", freqs_hz, ndim=1) * ts)
    return _loop_ps("plant_model", plant_model, ctrl, z)


def design_learning_filter(
    plant_models: Sequence[Any],
    controller: Any,
    fs_hz: float,
    n_period: int,
    *,
    gammas: Sequence[float] = (1.0, 0.5),
    cutoffs_hz: Sequence[float] | None = None,
    margin: float = 0.9,
) -> tuple[LearningFilter, dict[str, Any]]:
    """Design ``L = γ·(P̂·Ŝ)⁻¹`` and a zero-phase ``Q`` that contract on every plant model.

    ``P·S`` is evaluated on the DFT harmonics ``k·fs_hz/n_period`` below Nyquist for every
    model. The cut-offs are tried from the largest down; at each, the γ in the order given;
    the first pair with ``max over models and harmonics of |Q|·|1 − γ·P·S/(P̂·Ŝ)| ≤ margin``
    is chosen (docs/design.md §8).

    Parameters
    ----------
    plant_models : sequence of control.LTI
        Discrete SISO models from input ``u`` (V) to output ``y`` (µm), ``dt = 1/fs_hz``; the
        first is the nominal ``P̂`` the learning gain inverts.
    controller : control.LTI or PIDGains or object with ``.gains``
        Discrete feedback ``C`` from error (µm) to input (V), or its PID settings (turned into
        ``C`` by :func:`~piezo_opt.control.pid.controller_tf`).
    fs_hz : float
        Sample rate (Hz).
    n_period : int
        Samples in one period of the reference, ≥ 4.
    gammas : sequence of float, default (1.0, 0.5)
        Candidate learning gains γ (-), > 0, in order of preference.
    cutoffs_hz : sequence of float, optional
        Candidate cut-offs of ``Q`` (Hz), > 0. Default: 24 log-spaced from the fundamental
        ``fs_hz/n_period`` to ``fs_hz/2``.
    margin : float, default 0.9
        Largest allowed contraction factor (-), in ``(0, 1)``.

    Returns
    -------
    LearningFilter
        The filter for one period.
    dict
        Report: ``gamma``, ``q_cutoff_hz``, ``margin``, ``harmonics_hz`` (the learned
        harmonics, Hz), ``contraction`` (per harmonic, the maximum over the models of
        ``|Q|·|1 − γ·P·S/(P̂·Ŝ)|``), ``max_contraction``, ``worst_model`` (index),
        ``noise_gain`` (per harmonic on the nominal model, see the module docstring) and
        ``tried`` (every ``(cut-off, γ, max contraction)`` evaluated, in order).

    Raises
    ------
    ValueError
        For an empty model list, a non-finite, non-discrete or non-SISO model, a closed loop
        that is unstable, a wrong period, bad candidates or margin, or when no candidate pair
        meets the margin.
    """
    fs = finite_positive("fs_hz", fs_hz)
    n = positive_int("n_period", n_period)
    if n < 4:
        raise ValueError(f"n_period must be at least 4 samples, got {n}")
    mg = finite_positive("margin", margin)
    if mg >= 1.0:
        raise ValueError(f"margin must be < 1 (a contraction), got {margin!r}")
    gam = [finite_positive("gammas", g) for g in gammas]
    if not gam:
        raise ValueError("gammas must not be empty")
    cuts = _cutoff_candidates(cutoffs_hz, fs, n)
    freqs = np.arange(n // 2 + 1) * fs / n
    learned = np.arange(1, (n - 1) // 2 + 1)  # 1 … below Nyquist
    ps_hat, ratio = _loop_ratios(plant_models, controller, freqs[learned], fs)
    fc, g, per_model, tried = _choose_cutoff_and_gamma(freqs[learned], ratio, cuts, gam, mg)
    q_all = zero_phase_lowpass(freqs, fc)
    q_all[0] = 1.0
    l_all = np.zeros(freqs.size, dtype=complex)
    l_all[learned] = g / ps_hat
    filt = LearningFilter(
        gamma=g,
        q_cutoff_hz=fc,
        fs_hz=fs,
        n_period=n,
        freqs_hz=freqs,
        l_gain=l_all,
        q_gain=q_all,
    )
    q_l = q_all[learned]
    a = q_l * (1.0 - g)
    report = {
        "gamma": g,
        "q_cutoff_hz": fc,
        "margin": mg,
        "harmonics_hz": freqs[learned].tolist(),
        "contraction": per_model.max(axis=0).tolist(),
        "max_contraction": float(per_model.max()),
        "worst_model": int(np.unravel_index(per_model.argmax(), per_model.shape)[0]),
        "noise_gain": ((q_l * g) ** 2 / (1.0 - a**2)).tolist(),
        "tried": tried,
    }
    return filt, report


def _cutoff_candidates(cutoffs_hz: Sequence[float] | None, fs: float, n: int) -> np.ndarray:
    """Q cut-offs to try (Hz), highest first: given, or a geometric grid fs/N … fs/2."""
    if cutoffs_hz is None:
        cuts = np.geomspace(fs / n, fs / 2.0, N_DEFAULT_CUTOFFS)
    else:
        cuts = np.array([finite_positive("cutoffs_hz", c) for c in cutoffs_hz], dtype=float)
        if cuts.size == 0:
            raise ValueError("cutoffs_hz must not be empty")
    return np.sort(cuts)[::-1]


def _loop_ratios(
    plant_models: Sequence[Any], controller: Any, f_hz: np.ndarray, fs: float
) -> tuple[np.ndarray, np.ndarray]:
    """P̂·Ŝ of the nominal model at ``f_hz`` and P·S/(P̂·Ŝ) of every model (models × f)."""
    models = list(plant_models)
    if not models:
        raise ValueError("plant_models must hold at least one model (the nominal first)")
    ts = 1.0 / fs
    ctrl = controller_model(controller)
    _check_discrete("controller", ctrl, ts)
    z = np.exp(2j * np.pi * f_hz / fs)
    ps = []
    for i, m in enumerate(models):
        name = f"plant_models[{i}]"
        _check_discrete(name, m, ts)
        ps.append(_loop_ps(name, m, ctrl, z))
    ps_hat = ps[0]
    return ps_hat, np.array([p / ps_hat for p in ps])


def _choose_cutoff_and_gamma(
    f_hz: np.ndarray, ratio: np.ndarray, cuts: np.ndarray, gammas: list[float], margin: float
) -> tuple[float, float, np.ndarray, list[tuple[float, float, float]]]:
    """Pick the first (cut-off, γ), highest cut-off first, with worst contraction ≤ margin.

    Returns the cut-off (Hz), γ, the contraction per model and harmonic, and every pair tried
    with its worst contraction; raises if none meets the margin.
    """
    tried = []
    for fc in cuts:
        q = zero_phase_lowpass(f_hz, fc)
        for g in gammas:
            per_model = q * np.abs(1.0 - g * ratio)
            worst = float(per_model.max())
            tried.append((float(fc), g, worst))
            if worst <= margin:
                return float(fc), g, per_model, tried
    best = min(tried, key=lambda t: t[2])
    raise ValueError(
        f"no candidate (cut-off, γ) meets the margin {margin}: the smallest maximum "
        f"contraction over the models was {best[2]:.3g} at {best[0]:.4g} Hz, γ = {best[1]}"
    )
