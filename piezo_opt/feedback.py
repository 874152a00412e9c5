"""Discrete feedback controller design for the piezoelectric positioning stage.

The feedback loop closed around the stage is, at every sample ``k`` (period ``Ts``)::

    e_k = r_k - y_k                       tracking error [µm]
    u_k = sat(u_ff,k + C(e)_k)            total control [V], held by a ZOH

The plant model (any discrete-time python-control LTI model from ``u`` [V] to ``y`` [µm])
contains everything else (ZOH, amplifier, structural mode, ...).

Controller structure
--------------------
The error is first filtered by a cascade of second/first-order sections (the *prefilter*
``F(z)``: an optional notch ``N(z)`` followed by an optional low-pass ``LP(z)``), then a PI(D)
law acts on the filtered error ``ef``::

    C(z) = F(z) · ( kp + ki·Ts·z/(z − 1) + D(z) ),        F(z) = N(z)·LP(z)

* notch: ``N(s) = (s² + 2ζ_z ω_n s + ω_n²) / (s² + 2ζ_p ω_n s + ω_n²)`` with
  ``ζ_p = notch_width`` and ``ζ_z = ζ_p · 10^(−notch_depth_db/20)`` (attenuation
  ``notch_depth_db`` at the centre, −3 dB width ≈ ``2 ζ_p f_n``), discretised with Tustin
  prewarped at the notch frequency (the centre frequency and depth are exact in discrete time);
* low-pass: ``1/(1 + s/ω_c)`` (order 1) or ``ω_c²/(s² + √2 ω_c s + ω_c²)`` (order 2,
  Butterworth), Tustin prewarped at ``ω_c``;
* integrator: backward Euler, ``I_k = I_{k−1} + ki·Ts·ef_k``, i.e. ``ki·Ts·z/(z − 1)``
  (no extra sample of delay);
* derivative: backward Euler of ``kd·s/(1 + s/ω_d)``, i.e.
  ``D(z) = b_d (1 − z⁻¹)/(1 − a_d z⁻¹)``, ``a_d = 1/(1 + ω_d Ts)``, ``b_d = kd ω_d a_d``.

Anti-windup
-----------
Conditional integration (clamping) on the *total* control. At each sample the pre-update
command ``v = u_ff + kp·ef + I_{k−1} (+ D_k)`` is formed; the integrator update is skipped
(``I_k = I_{k−1}``) when ``v > u_max`` and ``ef > 0`` or ``v < u_min`` and ``ef < 0``, i.e.
when the control is already saturated and the error would push it further into saturation.
Otherwise ``I_k = I_{k−1} + ki·Ts·ef_k``. (Testing ``v`` before the update lets the integrator
reach the limit, so the actuator range is fully used; the integrator can then exceed the level
needed for saturation by at most one increment ``ki·Ts·ef``.) The feedback command returned by
:meth:`DiscretePID.step` is *not* saturated; the caller applies ``sat(u_ff + u_fb)``.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any, NamedTuple

import casadi
import control
import matplotlib
import numpy as np
import scipy.optimize
from matplotlib.figure import Figure

from piezo_opt.io import save_figure
from piezo_opt.stage import PiezoStage

__all__ = [
    "STRUCTURES",
    "DiscretePID",
    "FeedbackDesign",
    "LoopReport",
    "PIDGains",
    "PIDStructure",
    "analyse_loop",
    "controller_tf",
    "design_for_stage",
    "design_pid",
    "plot_loop",
]

#: Controller structures understood by :func:`design_pid`.
STRUCTURES: tuple[str, ...] = ("pi", "pi_notch", "pid", "pid_notch")

_SQRT_HALF = 1.0 / math.sqrt(2.0)
# indices of the fixed part of the parameter vector
_P_TS, _P_KP, _P_KI, _P_AD, _P_BD, _P_UMIN, _P_UMAX, _P_AW = range(8)
_N_FIXED_PARAMS = 8


# --------------------------------------------------------------------------------------------
# gains
# --------------------------------------------------------------------------------------------
def _check_finite(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"PIDGains.{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(out):
        raise ValueError(f"PIDGains.{name} must be finite, got {value!r}")
    return out


class PIDStructure(NamedTuple):
    """Structure of a :class:`DiscretePID` (what its state and parameter vectors contain).

    Attributes
    ----------
    section_orders : tuple of int
        Orders (1 or 2) of the prefilter sections, in signal order (notch first).
    derivative : bool
        Whether the derivative term (two extra states) is present.

    """

    section_orders: tuple[int, ...]
    derivative: bool

    @property
    def n_states(self) -> int:
        """Number of controller states (section states, integrator, derivative states)."""
        return sum(self.section_orders) + 1 + (2 if self.derivative else 0)

    @property
    def n_params(self) -> int:
        """Length of the parameter vector (see :meth:`DiscretePID.params_vector`)."""
        return _N_FIXED_PARAMS + sum(5 if o == 2 else 3 for o in self.section_orders)


@dataclass(frozen=True)
class PIDGains:
    """Gains and filter settings of the discrete PI(D) + notch + low-pass controller.

    Parameters
    ----------
    kp : float
        Proportional gain [V/µm], ≥ 0.
    ki : float
        Integral gain [V/(µm·s)], ≥ 0.
    kd : float, optional
        Derivative gain [V·s/µm], ≥ 0 (default 0: no derivative term).
    derivative_filter_hz : float or None, optional
        Corner frequency of the derivative low-pass ``1/(1 + s/ω_d)`` [Hz]; required if
        ``kd > 0``.
    notch_hz : float or None, optional
        Notch centre frequency [Hz]; ``None`` for no notch.
    notch_depth_db : float, optional
        Notch attenuation at the centre frequency [dB], ≥ 0 (default 30 dB).
    notch_width : float, optional
        Damping ratio ζ_p of the notch poles [-], > 0 (default 0.3); the −3 dB width of the
        notch is about ``2 ζ_p notch_hz`` [Hz].
    lowpass_hz : float or None, optional
        Low-pass corner frequency [Hz]; ``None`` for no low-pass.
    lowpass_order : int, optional
        Low-pass order: 1 (first order) or 2 (Butterworth). Default 1.
    fs_hz : float, optional
        Sample rate [Hz] (default 20 kHz).
    u_min_v, u_max_v : float, optional
        Saturation limits of the total control ``u_ff + u_fb`` [V] (default 0 V and 10 V).

    Raises
    ------
    ValueError
        Naming the offending field, for non-finite values, negative gains, frequencies
        outside ``(0, fs_hz/2)`` or inconsistent limits.

    """

    kp: float
    ki: float
    kd: float = 0.0
    derivative_filter_hz: float | None = None
    notch_hz: float | None = None
    notch_depth_db: float = 30.0
    notch_width: float = 0.3
    lowpass_hz: float | None = None
    lowpass_order: int = 1
    fs_hz: float = 20_000.0
    u_min_v: float = 0.0
    u_max_v: float = 10.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in ("derivative_filter_hz", "notch_hz", "lowpass_hz"):
                continue
            if f.name == "lowpass_order":
                if isinstance(value, bool) or value not in (1, 2):
                    raise ValueError(f"PIDGains.lowpass_order must be 1 or 2, got {value!r}")
                object.__setattr__(self, f.name, int(value))
                continue
            object.__setattr__(self, f.name, _check_finite(f.name, value))
        if self.fs_hz <= 0.0:
            raise ValueError(f"PIDGains.fs_hz must be > 0 Hz, got {self.fs_hz!r}")
        for name in ("kp", "ki", "kd"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"PIDGains.{name} must be >= 0, got {getattr(self, name)!r}")
        nyquist = 0.5 * self.fs_hz
        for name in ("derivative_filter_hz", "notch_hz", "lowpass_hz"):
            value = getattr(self, name)
            if value is not None and not 0.0 < value < nyquist:
                raise ValueError(
                    f"PIDGains.{name} must lie in (0, fs_hz/2) = (0, {nyquist:g}) Hz, got {value!r}"
                )
        if self.notch_depth_db < 0.0:
            raise ValueError(
                f"PIDGains.notch_depth_db must be >= 0 dB, got {self.notch_depth_db!r}"
            )
        if self.notch_width <= 0.0:
            raise ValueError(f"PIDGains.notch_width must be > 0, got {self.notch_width!r}")
        if self.kd > 0.0 and self.derivative_filter_hz is None:
            raise ValueError("PIDGains.derivative_filter_hz is required when kd > 0")
        if not self.u_min_v < self.u_max_v:
            raise ValueError(
                f"PIDGains.u_max_v ({self.u_max_v!r}) must exceed u_min_v ({self.u_min_v!r})"
            )

    @property
    def ts_s(self) -> float:
        """Sample period [s]."""
        return 1.0 / self.fs_hz

    @property
    def notch_zero_damping(self) -> float:
        """Damping ratio ζ_z of the notch zeros [-] (``notch_width · 10^(−depth/20)``)."""
        return self.notch_width * 10.0 ** (-self.notch_depth_db / 20.0)

    def structure(self) -> PIDStructure:
        """Return the :class:`PIDStructure` (section orders, derivative flag) of these gains."""
        orders: list[int] = []
        if self.notch_hz is not None:
            orders.append(2)
        if self.lowpass_hz is not None:
            orders.append(self.lowpass_order)
        return PIDStructure(tuple(orders), self.kd > 0.0)

    def sections(self) -> list[tuple[float, ...]]:
        """Return the discrete prefilter sections (notch first, then low-pass).

        Returns
        -------
        list of tuple of float
            ``(b0, b1, b2, a1, a2)`` for a second-order section or ``(b0, b1, a1)`` for a
            first-order one, of ``(b0 + b1 z⁻¹ [+ b2 z⁻²]) / (1 + a1 z⁻¹ [+ a2 z⁻²])``
            (dimensionless).

        """
        ts = self.ts_s
        out: list[tuple[float, ...]] = []
        if self.notch_hz is not None:
            w = 2.0 * math.pi * self.notch_hz
            zz, zp = self.notch_zero_damping, self.notch_width
            out.append(_tustin2((1.0, 2.0 * zz, 1.0), (1.0, 2.0 * zp, 1.0), w, ts))
        if self.lowpass_hz is not None:
            w = 2.0 * math.pi * self.lowpass_hz
            if self.lowpass_order == 1:
                out.append(_tustin1((0.0, 1.0), (1.0, 1.0), w, ts))
            else:
                out.append(_tustin2((0.0, 0.0, 1.0), (1.0, math.sqrt(2.0), 1.0), w, ts))
        return out

    def derivative_coefficients(self) -> tuple[float, float]:
        """Return ``(a_d, b_d)`` of ``D(z) = b_d (1 − z⁻¹)/(1 − a_d z⁻¹)`` (b_d in V/µm)."""
        if self.kd <= 0.0 or self.derivative_filter_hz is None:
            return 0.0, 0.0
        wd = 2.0 * math.pi * self.derivative_filter_hz
        a_d = 1.0 / (1.0 + wd * self.ts_s)
        return a_d, self.kd * wd * a_d

    def to_dict(self) -> dict[str, float | int | None]:
        """Return the fields as a plain, JSON-ready dictionary."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _tustin2(
    num: Sequence[float], den: Sequence[float], w: float, ts: float
) -> tuple[float, float, float, float, float]:
    """Prewarped Tustin of ``(n2 x² + n1 x + n0)/(d2 x² + d1 x + d0)``, ``x = s/w``.

    ``num``/``den`` are given highest power first. Returns ``(b0, b1, b2, a1, a2)``.
    """
    c = 1.0 / math.tan(0.5 * w * ts)  # x = c (z − 1)/(z + 1)
    c2 = c * c

    def coeffs(p: Sequence[float]) -> tuple[float, float, float]:
        p2, p1, p0 = p
        return (p2 * c2 + p1 * c + p0, 2.0 * (p0 - p2 * c2), p2 * c2 - p1 * c + p0)

    n0, n1, n2 = coeffs(num)
    d0, d1, d2 = coeffs(den)
    return (n0 / d0, n1 / d0, n2 / d0, d1 / d0, d2 / d0)


def _tustin1(
    num: Sequence[float], den: Sequence[float], w: float, ts: float
) -> tuple[float, float, float]:
    """Prewarped Tustin of ``(n1 x + n0)/(d1 x + d0)``, ``x = s/w``; returns (b0, b1, a1)."""
    c = 1.0 / math.tan(0.5 * w * ts)
    n1, n0 = num
    d1, d0 = den
    e0, e1 = n1 * c + n0, n0 - n1 * c
    f0, f1 = d1 * c + d0, d0 - d1 * c
    return (e0 / f0, e1 / f0, f1 / f0)


def _section_polys(sec: tuple[float, ...]) -> tuple[list[float], list[float]]:
    """Numerator/denominator polynomials in z (highest power first) of one section."""
    if len(sec) == 5:
        b0, b1, b2, a1, a2 = sec
        return [b0, b1, b2], [1.0, a1, a2]
    b0, b1, a1 = sec
    return [b0, b1], [1.0, a1]


# --------------------------------------------------------------------------------------------
# linear controller
# --------------------------------------------------------------------------------------------
def controller_tf(gains: PIDGains) -> control.TransferFunction:
    """Return the linear discrete controller ``C(z)`` from error [µm] to feedback [V].

    ``C(z) = F(z) · (kp + ki·Ts·z/(z − 1) + b_d (z − 1)/(z − a_d))`` with the prefilter
    ``F(z)`` (notch, low-pass) described in the module docstring; ``dt = 1/fs_hz``.

    Parameters
    ----------
    gains : PIDGains
        Controller settings.

    Returns
    -------
    control.TransferFunction
        Discrete-time SISO transfer function [V/µm].

    """
    ts = gains.ts_s
    num = np.array([1.0])
    den = np.array([1.0])
    for sec in gains.sections():
        n, d = _section_polys(sec)
        num = np.polymul(num, n)
        den = np.polymul(den, d)
    # PI(D) part over the common denominator (z − 1)(z − a_d)
    pi_num = np.array([gains.kp + gains.ki * ts, -gains.kp])  # kp + ki Ts z/(z − 1)
    pi_den = np.array([1.0, -1.0])
    if gains.kd > 0.0:
        a_d, b_d = gains.derivative_coefficients()
        pi_num = np.polyadd(np.polymul(pi_num, [1.0, -a_d]), np.polymul([b_d, -b_d], pi_den))
        pi_den = np.polymul(pi_den, [1.0, -a_d])
    num = np.polymul(num, pi_num)
    den = np.polymul(den, pi_den)
    return control.tf(num, den, ts)


def _prefilter_freqresp(sections: Sequence[tuple[float, ...]], zi: np.ndarray) -> np.ndarray:
    out = np.ones_like(zi)
    for sec in sections:
        if len(sec) == 5:
            b0, b1, b2, a1, a2 = sec
            out = out * (b0 + zi * (b1 + zi * b2)) / (1.0 + zi * (a1 + zi * a2))
        else:
            b0, b1, a1 = sec
            out = out * (b0 + zi * b1) / (1.0 + zi * a1)
    return out


# --------------------------------------------------------------------------------------------
# implementable controller
# --------------------------------------------------------------------------------------------
class _Ops(NamedTuple):
    if_else: Callable[[Any, Any, Any], Any]
    logic_and: Callable[[Any, Any], Any]
    logic_or: Callable[[Any, Any], Any]


_FLOAT_OPS = _Ops(
    if_else=lambda c, a, b: a if c else b,
    logic_and=lambda a, b: a and b,
    logic_or=lambda a, b: a or b,
)
_CASADI_OPS = _Ops(if_else=casadi.if_else, logic_and=casadi.logic_and, logic_or=casadi.logic_or)


def _pid_law(
    x: Sequence[Any],
    e: Any,
    u_ff: Any,
    p: Sequence[Any],
    structure: PIDStructure,
    ops: _Ops,
) -> tuple[list[Any], Any]:
    """One sample of the control law; shared by the float and the CasADi implementations.

    ``x`` state, ``e`` error [µm], ``u_ff`` feedforward [V], ``p`` parameter vector.
    Returns ``(x_next, u_fb)``.
    """
    x_next: list[Any] = []
    sig = e
    ix = 0
    ip = _N_FIXED_PARAMS
    for order in structure.section_orders:
        if order == 2:
            b0, b1, b2, a1, a2 = p[ip], p[ip + 1], p[ip + 2], p[ip + 3], p[ip + 4]
            s1, s2 = x[ix], x[ix + 1]
            y = b0 * sig + s1
            x_next.append(b1 * sig - a1 * y + s2)
            x_next.append(b2 * sig - a2 * y)
            ip += 5
            ix += 2
        else:
            b0, b1, a1 = p[ip], p[ip + 1], p[ip + 2]
            y = b0 * sig + x[ix]
            x_next.append(b1 * sig - a1 * y)
            ip += 3
            ix += 1
        sig = y
    ef = sig
    integ = x[ix]
    kp = p[_P_KP]
    i_cand = integ + (p[_P_KI] * p[_P_TS]) * ef
    if structure.derivative:
        d = p[_P_AD] * x[ix + 1] + p[_P_BD] * (ef - x[ix + 2])
        v = u_ff + ((kp * ef + integ) + d)
    else:
        d = None
        v = u_ff + (kp * ef + integ)
    push_hi = ops.logic_and(v > p[_P_UMAX], ef > 0.0)
    push_lo = ops.logic_and(v < p[_P_UMIN], ef < 0.0)
    clamp = ops.logic_and(p[_P_AW] > 0.5, ops.logic_or(push_hi, push_lo))
    i_new = ops.if_else(clamp, integ, i_cand)
    x_next.append(i_new)
    if d is None:
        u_fb = kp * ef + i_new
    else:
        u_fb = (kp * ef + i_new) + d
        x_next.append(d)
        x_next.append(ef)
    return x_next, u_fb


@lru_cache(maxsize=32)
def _build_casadi_function(structure: PIDStructure) -> casadi.Function:
    xc = casadi.SX.sym("xc", structure.n_states)
    e = casadi.SX.sym("e")
    u_ff = casadi.SX.sym("u_ff")
    p = casadi.SX.sym("p", structure.n_params)
    xs = [xc[i] for i in range(structure.n_states)]
    ps = [p[i] for i in range(structure.n_params)]
    x_next, u_fb = _pid_law(xs, e, u_ff, ps, structure, _CASADI_OPS)
    return casadi.Function(
        "pid_step",
        [xc, e, u_ff, p],
        [casadi.vertcat(*x_next), u_fb],
        ["xc", "e", "u_ff", "p"],
        ["xc_next", "u_fb"],
    )


class DiscretePID:
    """Implementable discrete PI(D) + notch + low-pass controller with anti-windup.

    The arithmetic is described in the module docstring. Without saturation its input/output
    behaviour equals :func:`controller_tf`. Anti-windup is conditional integration on the total
    control ``u_ff + u_fb`` against ``[u_min_v, u_max_v]``.

    Parameters
    ----------
    gains : PIDGains
        Controller settings.
    anti_windup : bool, optional
        Enable conditional integration (default True). ``False`` gives a plain integrator
        (winds up under saturation; for comparison only).

    Notes
    -----
    State layout: the prefilter section states (2 per second-order, 1 per first-order section,
    direct-form II transposed), the integrator output ``I`` [V], and, with a derivative term,
    the previous derivative output [V] and previous filtered error [µm].

    """

    def __init__(self, gains: PIDGains, *, anti_windup: bool = True) -> None:
        if not isinstance(gains, PIDGains):
            raise TypeError(f"gains must be a PIDGains instance, got {type(gains).__name__}")
        self._gains = gains
        self._anti_windup = bool(anti_windup)
        self._structure = gains.structure()
        self._p = self._build_params()
        self._x: list[float] = [0.0] * self._structure.n_states

    def _build_params(self) -> tuple[float, ...]:
        g = self._gains
        a_d, b_d = g.derivative_coefficients()
        fixed = [g.ts_s, g.kp, g.ki, a_d, b_d, g.u_min_v, g.u_max_v, float(self._anti_windup)]
        for sec in g.sections():
            fixed.extend(sec)
        return tuple(float(v) for v in fixed)

    @property
    def gains(self) -> PIDGains:
        """Controller settings."""
        return self._gains

    @property
    def anti_windup(self) -> bool:
        """Whether conditional integration is enabled."""
        return self._anti_windup

    @property
    def structure(self) -> PIDStructure:
        """Structure (section orders, derivative flag) of this controller."""
        return self._structure

    @property
    def n_states(self) -> int:
        """Number of controller states."""
        return self._structure.n_states

    @property
    def state(self) -> np.ndarray:
        """Copy of the controller state (layout in the class notes; zeros after reset)."""
        return np.array(self._x, dtype=float)

    @property
    def integrator_v(self) -> float:
        """Current integrator output ``I`` [V]."""
        return self._x[sum(self._structure.section_orders)]

    def set_state(self, x: Sequence[float] | np.ndarray) -> None:
        """Set the controller state (length :attr:`n_states`)."""
        arr = np.asarray(x, dtype=float).ravel()
        if arr.shape != (self.n_states,):
            raise ValueError(f"state must have {self.n_states} entries, got {arr.shape}")
        self._x = [float(v) for v in arr]

    def reset(self) -> None:
        """Reset the controller state to zeros."""
        self._x = [0.0] * self._structure.n_states

    def step(self, e_um: float, u_ff_v: float = 0.0) -> float:
        """Advance one sample and return the feedback command.

        Parameters
        ----------
        e_um : float
            Tracking error ``r − y`` at this sample [µm].
        u_ff_v : float, optional
            Feedforward command at this sample [V] (used by the anti-windup only).

        Returns
        -------
        float
            Unsaturated feedback command ``u_fb`` [V]; the applied control is
            ``clip(u_ff_v + u_fb, u_min_v, u_max_v)``.

        """
        self._x, u_fb = _pid_law(
            self._x, float(e_um), float(u_ff_v), self._p, self._structure, _FLOAT_OPS
        )
        return u_fb

    def run(
        self, e_um: Sequence[float] | np.ndarray, u_ff_v: Sequence[float] | np.ndarray | None = None
    ) -> np.ndarray:
        """Apply :meth:`step` to a sequence of errors [µm]; returns ``u_fb`` [V] per sample."""
        e_arr = np.asarray(e_um, dtype=float).ravel()
        ff = np.zeros_like(e_arr) if u_ff_v is None else np.asarray(u_ff_v, dtype=float).ravel()
        if ff.shape != e_arr.shape:
            raise ValueError("u_ff_v must have the same length as e_um")
        return np.array([self.step(e, f) for e, f in zip(e_arr.tolist(), ff.tolist(), strict=True)])

    def params_vector(self) -> np.ndarray:
        """Return the parameter vector used by the law (and by :meth:`casadi_function`).

        Returns
        -------
        numpy.ndarray
            ``[Ts (s), kp (V/µm), ki (V/(µm·s)), a_d (-), b_d (V/µm), u_min (V), u_max (V),
            anti_windup (0/1)]`` followed by the prefilter section coefficients
            ``(b0, b1, b2, a1, a2)`` or ``(b0, b1, a1)`` (dimensionless), notch first.

        """
        return np.array(self._p, dtype=float)

    def casadi_function(self) -> casadi.Function:
        """Return the CasADi function ``'pid_step'`` of this controller's structure.

        Returns
        -------
        casadi.Function
            SX function ``(xc, e [µm], u_ff [V], p) -> (xc_next, u_fb [V])`` performing
            exactly the arithmetic of :meth:`step`; pass :meth:`params_vector` as ``p``.

        """
        return _build_casadi_function(self._structure)

    @staticmethod
    def casadi_function_for(structure: PIDStructure | PIDGains) -> casadi.Function:
        """Return the (cached) CasADi ``'pid_step'`` function for a structure, no instance needed.

        Parameters
        ----------
        structure : PIDStructure or PIDGains
            The structure, or gains whose :meth:`PIDGains.structure` is used.

        Returns
        -------
        casadi.Function
            See :meth:`casadi_function`.

        """
        if isinstance(structure, PIDGains):
            structure = structure.structure()
        structure = PIDStructure(tuple(int(o) for o in structure[0]), bool(structure[1]))
        if any(o not in (1, 2) for o in structure.section_orders):
            raise ValueError("section orders must be 1 or 2")
        return _build_casadi_function(structure)


# --------------------------------------------------------------------------------------------
# analysis
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopReport:
    """Closed-loop figures of merit of one model with one controller (python-control).

    Attributes
    ----------
    bandwidth_hz : float
        First frequency where |T| drops below −3 dB [Hz] (Nyquist frequency if never).
    gain_margin_db : float
        Gain margin [dB] (``inf`` if the phase never crosses −180°), from
        ``control.stability_margins`` of an FRD of L on the dense analysis grid.
    phase_margin_deg : float
        Phase margin [deg] (``inf`` if |L| never crosses 0 dB), dense grid as above.
    gain_margin_default_grid_db : float
        Gain margin [dB] from ``control.stability_margins(L, method='frd')`` (python-control's
        default 1000-point grid; can miss the top of a lightly damped peak by ~0.1 dB).
    phase_margin_default_grid_deg : float
        Phase margin [deg] from ``control.stability_margins(L, method='frd')``.
    sensitivity_peak_db : float
        Peak of |S| = 1/|1 + L| [dB].
    sensitivity_peak_hz : float
        Frequency of the |S| peak [Hz].
    crossover_hz : float
        Gain crossover frequency [Hz] (NaN if none).
    phase_crossover_hz : float
        Phase crossover frequency of the gain margin [Hz] (NaN if none).
    stable : bool
        All closed-loop poles strictly inside the unit circle.
    spectral_radius : float
        Largest closed-loop pole modulus [-].

    """

    bandwidth_hz: float
    gain_margin_db: float
    phase_margin_deg: float
    gain_margin_default_grid_db: float
    phase_margin_default_grid_deg: float
    sensitivity_peak_db: float
    sensitivity_peak_hz: float
    crossover_hz: float
    phase_crossover_hz: float
    stable: bool
    spectral_radius: float

    def to_dict(self) -> dict[str, float | bool | None]:
        """Return a JSON-ready dictionary (non-finite numbers become ``None``)."""
        return {f.name: _json_value(getattr(self, f.name)) for f in fields(self)}


def _to_db(gain: float) -> float:
    gain = float(gain)
    if math.isnan(gain):
        return math.nan
    return 20.0 * math.log10(gain) if gain > 0.0 else -math.inf


def _json_value(value: Any) -> Any:
    if isinstance(value, bool):
        return value
    if isinstance(value, (int, float, np.floating, np.integer)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _check_model(model: Any, ts: float | None = None) -> float:
    if not isinstance(model, (control.TransferFunction, control.StateSpace)):
        raise TypeError(
            "models must be python-control TransferFunction or StateSpace objects, "
            f"got {type(model).__name__}"
        )
    if model.ninputs != 1 or model.noutputs != 1:
        raise ValueError("models must be SISO (u [V] -> y [µm])")
    dt = model.dt
    if dt is None or dt is True or isinstance(dt, bool) or not float(dt) > 0.0:
        raise ValueError(f"models must be discrete-time with dt > 0, got dt={dt!r}")
    if ts is not None and not math.isclose(float(dt), ts, rel_tol=1e-9):
        raise ValueError(f"model dt={dt!r} s does not match Ts={ts!r} s (1/fs_hz)")
    return float(dt)


def _frequency_grid(fs_hz: float, n: int, f_min_hz: float) -> np.ndarray:
    """Log grid of angular frequencies [rad/s] from f_min to just below Nyquist."""
    f_max = 0.5 * fs_hz * (1.0 - 1e-4)
    return 2.0 * np.pi * np.logspace(math.log10(f_min_hz), math.log10(f_max), n)


def _freqresp(sys: Any, omega: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.asarray(control.frequency_response(sys, omega).complex).reshape(-1)


def _eval_at(sys: Any, w: float, ts: float) -> complex:
    with np.errstate(divide="ignore", invalid="ignore"):
        return complex(np.asarray(sys(np.exp(1j * w * ts))).reshape(-1)[0])


def analyse_loop(
    model: control.TransferFunction | control.StateSpace,
    gains: PIDGains,
    *,
    n_freq: int = 4000,
    f_min_hz: float = 0.1,
) -> LoopReport:
    """Analyse the loop ``L = C·G`` of a controller on one model with python-control.

    Margins come from ``control.stability_margins`` applied to an FRD of ``L`` on a dense log
    grid up to just below Nyquist (and, for reference, from
    ``control.stability_margins(L, method='frd')`` on python-control's default grid; the
    ``'poly'``/``'best'`` methods are avoided: with a deep notch they report spurious gain
    crossovers). |S| and |T| are evaluated with ``control.frequency_response`` of
    ``control.feedback`` systems on the dense grid; the |S| peak and the −3 dB crossing of |T|
    are then refined (bounded scalar search, ``brentq``).

    Parameters
    ----------
    model : control.TransferFunction or control.StateSpace
        Discrete plant model from u [V] to y [µm] with ``dt = 1/gains.fs_hz``.
    gains : PIDGains
        Controller settings.
    n_freq : int, optional
        Number of grid frequencies (default 4000).
    f_min_hz : float, optional
        Lowest grid frequency [Hz] (default 0.1 Hz).

    Returns
    -------
    LoopReport
        Bandwidth, margins, sensitivity peak, stability.

    """
    ts = gains.ts_s
    _check_model(model, ts)
    C = controller_tf(gains)
    L = control.series(C, model)
    T = control.feedback(L, 1)
    S = control.feedback(1, L)
    omega = _frequency_grid(gains.fs_hz, n_freq, f_min_hz)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm_def, pm_def, *_ = control.stability_margins(L, method="frd")
        gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(
            control.frd(_freqresp(L, omega), omega)
        )
    s_mag = np.abs(_freqresp(S, omega))
    t_mag = np.abs(_freqresp(T, omega))

    # refined |S| peak
    k = int(np.argmax(s_mag))
    lo, hi = omega[max(k - 1, 0)], omega[min(k + 1, omega.size - 1)]
    res = scipy.optimize.minimize_scalar(
        lambda w: -abs(_eval_at(S, w, ts)),
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-6 * omega[k]},
    )
    ms, w_ms = (float(-res.fun), float(res.x)) if -res.fun > s_mag[k] else (s_mag[k], omega[k])

    # -3 dB bandwidth of |T|
    below = np.nonzero(t_mag < _SQRT_HALF)[0]
    if below.size == 0:
        bw = 0.5 * gains.fs_hz
    elif below[0] == 0:
        bw = omega[0] / (2.0 * np.pi)
    else:
        j = int(below[0])
        w_bw = scipy.optimize.brentq(
            lambda w: abs(_eval_at(T, w, ts)) - _SQRT_HALF, omega[j - 1], omega[j], xtol=1e-9
        )
        bw = w_bw / (2.0 * np.pi)

    poles = np.asarray(T.poles())
    rho = float(np.max(np.abs(poles))) if poles.size else 0.0
    return LoopReport(
        bandwidth_hz=float(bw),
        gain_margin_db=_to_db(gm),
        phase_margin_deg=float(pm),
        gain_margin_default_grid_db=_to_db(gm_def),
        phase_margin_default_grid_deg=float(pm_def),
        sensitivity_peak_db=float(20.0 * math.log10(ms)),
        sensitivity_peak_hz=float(w_ms / (2.0 * np.pi)),
        crossover_hz=float(wgc / (2.0 * np.pi)),
        phase_crossover_hz=float(wpc / (2.0 * np.pi)),
        stable=bool(rho < 1.0),
        spectral_radius=rho,
    )


# --------------------------------------------------------------------------------------------
# design
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FeedbackDesign:
    """Result of :func:`design_pid`: gains and python-control-verified loop figures.

    Attributes
    ----------
    gains : PIDGains
        Designed controller.
    structure : str
        Structure name (one of :data:`STRUCTURES`).
    bandwidth_hz, gain_margin_db, phase_margin_deg, sensitivity_peak_db, crossover_hz : float
        Figures on the nominal model (first model) [Hz, dB, deg, dB, Hz].
    worst_bandwidth_hz, worst_gain_margin_db, worst_phase_margin_deg : float
        Worst case (minimum) over all models [Hz, dB, deg].
    worst_sensitivity_peak_db : float
        Worst case (maximum) |S| peak over all models [dB].
    stable : bool
        Closed loop stable on every model.
    reports : tuple of LoopReport
        Per-model reports, in the order of the models passed.

    """

    gains: PIDGains
    structure: str
    bandwidth_hz: float
    gain_margin_db: float
    phase_margin_deg: float
    sensitivity_peak_db: float
    crossover_hz: float
    worst_bandwidth_hz: float
    worst_gain_margin_db: float
    worst_phase_margin_deg: float
    worst_sensitivity_peak_db: float
    stable: bool
    reports: tuple[LoopReport, ...]

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dictionary (plain floats; non-finite numbers become ``None``)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "gains":
                out[f.name] = value.to_dict()
            elif f.name == "reports":
                out[f.name] = [r.to_dict() for r in value]
            else:
                out[f.name] = _json_value(value)
        return out

    def controller(self, *, anti_windup: bool = True) -> DiscretePID:
        """Return a new :class:`DiscretePID` with the designed gains."""
        return DiscretePID(self.gains, anti_windup=anti_windup)


class _Limits(NamedTuple):
    ms: float  # max |S| (linear)
    pm_rad: float  # min phase margin
    gm: float  # max |L| at phase crossings (linear, < 1)


def _gain_limit(l0: np.ndarray, lim: _Limits) -> float:
    """Largest scale g such that g·l0 meets the Ms, PM and GM limits on the grid.

    ``l0`` is the loop frequency response at unit scale (rows: models, columns: grid points;
    the last column is the Nyquist point z = −1).
    """
    re, im = l0.real, l0.imag
    mag2 = re * re + im * im
    # Ms: |1 + g L| >= 1/ms  <=>  g² |L|² + 2 g Re L + 1 − 1/ms² >= 0; first root g1
    c0 = 1.0 - 1.0 / (lim.ms * lim.ms)
    disc = re * re - mag2 * c0
    bad = (disc > 0.0) & (re < 0.0) & (mag2 > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        g1 = np.where(
            bad, (-re - np.sqrt(np.where(bad, disc, 0.0))) / np.where(bad, mag2, 1.0), np.inf
        )
    g_ms = float(np.min(g1))
    # PM: no gain crossover allowed where the phase is outside [−π + pm, 0]
    ang = np.angle(l0)
    bad_pm = (ang > 0.0) | (ang < -np.pi + lim.pm_rad)
    mag = np.sqrt(mag2)
    m_bad = np.max(np.where(bad_pm, mag, 0.0))
    g_pm = 1.0 / m_bad if m_bad > 0.0 else math.inf
    # GM: |g L| <= lim.gm where L crosses the negative real axis
    s = np.sign(im)
    cross = (s[:, :-1] * s[:, 1:] <= 0.0) & (re[:, :-1] < 0.0) & (re[:, 1:] < 0.0)
    g_gm = math.inf
    if np.any(cross):
        i0, i1 = np.nonzero(cross)
        ma, mb = mag[i0, i1], mag[i0, i1 + 1]
        ya, yb = np.abs(im[i0, i1]), np.abs(im[i0, i1 + 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ya + yb > 0.0, ya / (ya + yb), 0.0)
        m_cross = float(np.max(ma + t * (mb - ma)))
        g_gm = lim.gm / m_cross
    nyq = l0[:, -1]
    neg = nyq.real < 0.0
    if np.any(neg):
        g_gm = min(g_gm, lim.gm / float(np.max(np.abs(nyq[neg]))))
    return min(g_ms, g_pm, g_gm)


def _bandwidth_from_grid(t_mag: np.ndarray, f_hz: np.ndarray) -> float:
    below = np.nonzero(t_mag < _SQRT_HALF)[0]
    if below.size == 0:
        return float(f_hz[-1])
    j = int(below[0])
    if j == 0:
        return float(f_hz[0])
    # interpolate in log f and dB
    with np.errstate(divide="ignore"):
        ya, yb = 20.0 * np.log10(t_mag[j - 1 : j + 1])
    if not (math.isfinite(ya) and math.isfinite(yb)):
        return float(f_hz[j])
    target = 20.0 * math.log10(_SQRT_HALF)
    t = (ya - target) / (ya - yb) if ya != yb else 0.0
    return float(10.0 ** (math.log10(f_hz[j - 1]) + t * math.log10(f_hz[j] / f_hz[j - 1])))


def _find_resonance_hz(model: Any, omega: np.ndarray) -> float:
    ts = float(model.dt)
    mag = np.abs(_freqresp(model, omega))
    k = int(np.argmax(mag))
    if k == 0 or k == omega.size - 1 or mag[k] < 1.05 * mag[0]:
        raise ValueError(
            "could not locate a resonance peak of |G| in the nominal model; pass notch_hz"
        )
    res = scipy.optimize.minimize_scalar(
        lambda w: -abs(_eval_at(model, w, ts)),
        bounds=(omega[k - 1], omega[k + 1]),
        method="bounded",
        options={"xatol": 1e-8 * omega[k]},
    )
    return float(res.x / (2.0 * np.pi))


class _Problem:
    """Vectorised evaluation of candidate controllers on all models."""

    def __init__(
        self,
        g_resp: np.ndarray,
        omega: np.ndarray,
        fs_hz: float,
        limits: _Limits,
        base: dict[str, Any],
        variables: list[str],
        pi_zero_min_ratio: float,
    ) -> None:
        self.g_resp = g_resp  # (n_models, n_freq + 1), last column at z = −1
        self.omega = omega
        self.f_hz = omega / (2.0 * np.pi)
        self.fs_hz = fs_hz
        self.zi = np.exp(-1j * np.append(omega, np.pi * fs_hz) / fs_hz)
        self.limits = limits
        self.base = base
        self.variables = variables
        self.pi_zero_min_ratio = pi_zero_min_ratio
        self._cache: dict[tuple[float, ...], tuple[float, float]] = {}

    def gains_for(self, theta: Sequence[float], scale: float) -> PIDGains:
        """Gains from the shape vector theta and the integral-gain scale (ki)."""
        kw = dict(self.base)
        for name, val in zip(self.variables, theta, strict=True):
            kw[name] = val
        f_i = 10.0 ** kw.pop("log_fi")
        ki = scale
        kp = ki / (2.0 * math.pi * f_i)
        kd = 0.0
        if "log_fd" in kw:
            f_d = 10.0 ** kw.pop("log_fd")
            kd = kp / (2.0 * math.pi * f_d)
            kw["derivative_filter_hz"] = min(8.0 * f_d, 0.4 * self.fs_hz)
        if "log_zp" in kw:
            kw["notch_width"] = 10.0 ** kw.pop("log_zp")
        if "log_flp" in kw:
            kw["lowpass_hz"] = 10.0 ** kw.pop("log_flp")
        return PIDGains(kp=kp, ki=ki, kd=kd, fs_hz=self.fs_hz, **kw)

    def evaluate(self, theta: Sequence[float]) -> tuple[float, float]:
        """Return (nominal bandwidth [Hz], max scale) for shape theta."""
        key = tuple(round(float(t), 12) for t in theta)
        if key in self._cache:
            return self._cache[key]
        g_unit = self.gains_for(theta, 1.0)
        c = _controller_freqresp_zi(g_unit, self.zi)
        l0 = self.g_resp * c[None, :]
        scale = _gain_limit(l0, self.limits)
        if not math.isfinite(scale) or scale <= 0.0:
            out = (0.0, 0.0)
        else:
            l_nom = l0[0, :-1]
            bw = self._bandwidth(l_nom, scale)
            f_i = 10.0 ** theta[self.variables.index("log_fi")]
            if self.pi_zero_min_ratio > 0.0 and bw * self.pi_zero_min_ratio > f_i:
                # proportional-dominated loop: lower the gain until f_i >= ratio · bandwidth
                lo, hi = 0.0, scale
                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    if self._bandwidth(l_nom, mid) * self.pi_zero_min_ratio > f_i:
                        hi = mid
                    else:
                        lo = mid
                scale = lo
                bw = self._bandwidth(l_nom, scale) if scale > 0.0 else 0.0
            out = (bw, scale)
        self._cache[key] = out
        return out

    def _bandwidth(self, l_nom: np.ndarray, scale: float) -> float:
        ln = scale * l_nom
        with np.errstate(divide="ignore", invalid="ignore"):
            t_mag = np.abs(ln / (1.0 + ln))
        return _bandwidth_from_grid(t_mag, self.f_hz)


def _controller_freqresp_zi(gains: PIDGains, zi: np.ndarray) -> np.ndarray:
    out = _prefilter_freqresp(gains.sections(), zi)
    pid = np.full_like(zi, gains.kp)
    one_minus = 1.0 - zi
    with np.errstate(divide="ignore", invalid="ignore"):
        pid = pid + gains.ki * gains.ts_s / one_minus
    if gains.kd > 0.0:
        a_d, b_d = gains.derivative_coefficients()
        pid = pid + b_d * one_minus / (1.0 - a_d * zi)
    return out * pid


def _optimise_shape(
    prob: _Problem, grids: dict[str, np.ndarray], bounds: dict[str, tuple[float, float]]
) -> tuple[np.ndarray, float]:
    """Grid search over the shape variables, then Nelder–Mead from the 3 best grid points."""
    variables = prob.variables
    mesh = np.meshgrid(*[grids[v] for v in variables], indexing="ij")
    candidates = np.stack([m.ravel() for m in mesh], axis=1)
    scores = np.array([prob.evaluate(th)[0] for th in candidates])
    order = np.argsort(-scores, kind="stable")
    lo = np.array([bounds[v][0] for v in variables])
    hi = np.array([bounds[v][1] for v in variables])

    def objective(th: np.ndarray) -> float:
        th_c = np.clip(th, lo, hi)
        penalty = float(np.sum((th - th_c) ** 2))
        return -prob.evaluate(th_c)[0] + 1e3 * penalty

    best_theta, best_bw = candidates[order[0]], float(scores[order[0]])
    steps = np.array([0.15 if v.startswith("log") else 5.0 for v in variables])
    for idx in order[: min(3, order.size)]:
        if scores[idx] <= 0.0:
            continue
        x0 = candidates[idx]
        simplex = np.vstack([x0] + [x0 + np.eye(len(x0))[i] * steps[i] for i in range(len(x0))])
        res = scipy.optimize.minimize(
            objective,
            x0,
            method="Nelder-Mead",
            options={
                "initial_simplex": simplex,
                "xatol": 1e-3,
                "fatol": 1e-3,
                "maxfev": 120 * len(x0),
            },
        )
        th = np.clip(res.x, lo, hi)
        bw = prob.evaluate(th)[0]
        if bw > best_bw:
            best_theta, best_bw = th, bw
    return best_theta, best_bw


def design_pid(
    models: Sequence[control.TransferFunction | control.StateSpace]
    | control.TransferFunction
    | control.StateSpace,
    fs_hz: float,
    *,
    structure: str = "pi_notch",
    gm_min_db: float = 6.0,
    pm_min_deg: float = 45.0,
    ms_max_db: float = 6.0,
    notch_hz: float | None = None,
    notch_width: float | None = None,
    notch_depth_db: float | None = None,
    lowpass_hz: float | str | None = None,
    lowpass_order: int = 1,
    pi_zero_min_ratio: float = 0.1,
    min_bandwidth_hz: float = 0.0,
    u_min_v: float = 0.0,
    u_max_v: float = 10.0,
    n_freq: int = 2500,
    f_min_hz: float = 0.5,
) -> FeedbackDesign:
    """Tune a robust PI / PI+notch / PID controller for maximum nominal bandwidth.

    Maximises the −3 dB bandwidth of |T| on the nominal (first) model subject to, on every
    model: gain margin ≥ ``gm_min_db``, phase margin ≥ ``pm_min_deg``, peak sensitivity
    ≤ ``ms_max_db`` and closed-loop stability.

    The controller is parametrised by a shape (PI zero ``f_i = ki/(2π kp)``, notch width and
    depth, derivative zero ``f_d = kp/(2π kd)``) and a scale ``ki``. For a given shape the
    largest admissible scale follows in closed form from the frequency responses (Ms circle,
    no gain crossover outside the allowed phase band, |L| at phase crossings). The shape is
    chosen by a log-grid search followed by a Nelder–Mead refinement (deterministic); the
    optimiser works with small safety margins (0.02 dB on Ms, 0.2° on PM, 0.05 dB on GM). The
    tuned notch is bounded to a pole damping ``notch_width`` ∈ [0.01, 2] and a depth ∈ [0, 60]
    dB; on a robust model set it tends to a wide, deep notch (near inversion of the mode). The
    final design is verified with python-control (:func:`analyse_loop` on each model; margins
    on both the dense and python-control's default FRD grid); the scale is backed off by 1 %
    steps if needed.

    Parameters
    ----------
    models : sequence of control.TransferFunction or control.StateSpace
        Discrete plant models u [V] → y [µm], ``dt = 1/fs_hz``; the first is nominal.
    fs_hz : float
        Sample rate [Hz].
    structure : {'pi_notch', 'pi', 'pid', 'pid_notch'}, optional
        Controller structure (default ``'pi_notch'``).
    gm_min_db : float, optional
        Minimum gain margin [dB] (default 6 dB).
    pm_min_deg : float, optional
        Minimum phase margin [deg], in [0, 90) (default 45°).
    ms_max_db : float, optional
        Maximum peak sensitivity [dB], > 0 (default 6 dB).
    notch_hz : float or None, optional
        Notch frequency [Hz]; default: the peak of |G| of the nominal model.
    notch_width, notch_depth_db : float or None, optional
        Fix the notch pole damping [-] / depth [dB]; ``None`` (default) tunes them.
    lowpass_hz : float or 'auto' or None, optional
        Low-pass corner [Hz] (fixed), ``'auto'`` to tune it (the design without low-pass is
        tried as well and the better one kept), or ``None`` (default) for no low-pass.
    lowpass_order : int, optional
        Order of that low-pass, 1 or 2.
    pi_zero_min_ratio : float, optional
        Require the PI zero ``f_i = ki/(2π kp)`` to be at least this fraction of the nominal
        bandwidth (default 0.1; 0 disables). Without it the −3 dB criterion is fooled by
        proportional-dominated loops whose |T| sits on a plateau just above −3 dB (e.g.
        −2 dB) with a very slow integrator.
    min_bandwidth_hz : float, optional
        Fail if the best nominal bandwidth is below this [Hz] (default 0).
    u_min_v, u_max_v : float, optional
        Saturation limits stored in the gains [V].
    n_freq : int, optional
        Grid size used by the optimiser (default 2500).
    f_min_hz : float, optional
        Lowest optimiser grid frequency [Hz] (default 0.5 Hz).

    Returns
    -------
    FeedbackDesign
        Gains and python-control-verified figures.

    Raises
    ------
    ValueError
        Invalid arguments or models.
    RuntimeError
        If no gains satisfy the constraints on all models.

    """
    if isinstance(models, (control.TransferFunction, control.StateSpace)):
        models = [models]
    models = list(models)
    if not models:
        raise ValueError("models must contain at least one model")
    fs_hz = float(fs_hz)
    if not (math.isfinite(fs_hz) and fs_hz > 0.0):
        raise ValueError(f"fs_hz must be a finite positive sample rate, got {fs_hz!r}")
    ts = 1.0 / fs_hz
    for m in models:
        _check_model(m, ts)
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    for name, val in (
        ("gm_min_db", gm_min_db),
        ("pm_min_deg", pm_min_deg),
        ("ms_max_db", ms_max_db),
        ("min_bandwidth_hz", min_bandwidth_hz),
    ):
        if not math.isfinite(float(val)):
            raise ValueError(f"{name} must be finite, got {val!r}")
    if gm_min_db < 0.0:
        raise ValueError(f"gm_min_db must be >= 0 dB, got {gm_min_db!r}")
    if not 0.0 <= pm_min_deg < 90.0:
        raise ValueError(
            f"pm_min_deg must lie in [0, 90) deg (an integrating loop cannot exceed 90°), "
            f"got {pm_min_deg!r}"
        )
    if ms_max_db <= 0.0:
        raise ValueError(
            f"ms_max_db must be > 0 dB (|S| <= 1 everywhere is impossible), got {ms_max_db!r}"
        )

    omega = _frequency_grid(fs_hz, int(n_freq), float(f_min_hz))
    with_notch = structure.endswith("notch")
    with_d = structure.startswith("pid")

    if not (math.isfinite(float(pi_zero_min_ratio)) and pi_zero_min_ratio >= 0.0):
        raise ValueError(f"pi_zero_min_ratio must be finite and >= 0, got {pi_zero_min_ratio!r}")
    tune_lowpass = isinstance(lowpass_hz, str)
    if tune_lowpass and lowpass_hz != "auto":
        raise ValueError(
            f"lowpass_hz must be a frequency in Hz, 'auto' or None, got {lowpass_hz!r}"
        )
    base: dict[str, Any] = {"u_min_v": float(u_min_v), "u_max_v": float(u_max_v)}
    if lowpass_hz is not None:
        base["lowpass_order"] = lowpass_order
        if not tune_lowpass:
            base["lowpass_hz"] = lowpass_hz
    # shape variables and their grids / bounds
    nyq = 0.5 * fs_hz
    n_fi = 13 if with_d else 25
    grids: dict[str, np.ndarray] = {"log_fi": np.linspace(0.0, math.log10(0.45 * nyq), n_fi)}
    bounds: dict[str, tuple[float, float]] = {"log_fi": (-1.0, math.log10(0.45 * nyq))}
    if with_notch:
        if notch_hz is None:
            notch_hz = _find_resonance_hz(models[0], omega)
        base["notch_hz"] = float(notch_hz)
        if notch_width is None:
            grids["log_zp"] = np.linspace(-1.5, 0.3, 7)
            bounds["log_zp"] = (-2.0, 0.3)
        else:
            base["notch_width"] = float(notch_width)
        if notch_depth_db is None:
            grids["notch_depth_db"] = np.array([10.0, 20.0, 35.0, 60.0])
            bounds["notch_depth_db"] = (0.0, 60.0)
        else:
            base["notch_depth_db"] = float(notch_depth_db)
    if with_d:
        grids["log_fd"] = np.linspace(1.0, math.log10(0.45 * nyq), 8)
        bounds["log_fd"] = (0.5, math.log10(0.45 * nyq))
    # validate the fixed settings early (clear field names)
    PIDGains(kp=0.0, ki=1.0, fs_hz=fs_hz, **base)
    if tune_lowpass:
        grids["log_flp"] = np.linspace(math.log10(50.0), math.log10(0.45 * nyq), 8)
        bounds["log_flp"] = (1.0, math.log10(0.45 * nyq))

    g_resp = np.stack(
        [np.append(_freqresp(m, omega), _eval_at(m, math.pi * fs_hz, ts)) for m in models]
    )
    if not np.all(np.isfinite(g_resp)):
        raise ValueError("model frequency response is not finite on the grid (pole on |z| = 1?)")
    margin_lim = _Limits(
        ms=10.0 ** ((ms_max_db - 0.02) / 20.0),
        pm_rad=math.radians(pm_min_deg + 0.2),
        gm=10.0 ** (-(gm_min_db + 0.05) / 20.0),
    )
    variable_sets = [list(grids)]
    if tune_lowpass:  # also try the design without low-pass
        variable_sets.append([v for v in grids if v != "log_flp"])
    best: tuple[float, _Problem | None, np.ndarray | None] = (0.0, None, None)
    for variables in variable_sets:
        prob = _Problem(
            g_resp, omega, fs_hz, margin_lim, dict(base), variables, float(pi_zero_min_ratio)
        )
        theta, bw = _optimise_shape(prob, grids, bounds)
        if bw > best[0]:
            best = (bw, prob, theta)
    best_bw, prob_opt, best_theta = best
    if prob_opt is None or best_theta is None or best_bw <= 0.0:
        raise RuntimeError(
            "design_pid: no gains satisfy the constraints on all models "
            f"(GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg, Ms <= {ms_max_db} dB)"
        )
    prob = prob_opt
    _, scale = prob.evaluate(best_theta)

    # verification with python-control; back off the scale if needed
    for _ in range(40):
        gains = prob.gains_for(best_theta, scale)
        reports = tuple(analyse_loop(m, gains) for m in models)
        ok = all(
            r.stable
            and r.gain_margin_db >= gm_min_db
            and r.phase_margin_deg >= pm_min_deg
            and r.sensitivity_peak_db <= ms_max_db
            for r in reports
        )
        if ok:
            break
        scale *= 0.99
    else:
        raise RuntimeError(
            "design_pid: could not verify a design meeting the constraints on all models "
            f"(GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg, Ms <= {ms_max_db} dB, stable)"
        )
    nominal = reports[0]
    if nominal.bandwidth_hz < min_bandwidth_hz:
        raise RuntimeError(
            f"design_pid: constraints infeasible for min_bandwidth_hz={min_bandwidth_hz} Hz: "
            f"the best design meeting GM >= {gm_min_db} dB, PM >= {pm_min_deg} deg and "
            f"Ms <= {ms_max_db} dB on all models reaches only {nominal.bandwidth_hz:.3g} Hz"
        )
    return FeedbackDesign(
        gains=gains,
        structure=structure,
        bandwidth_hz=nominal.bandwidth_hz,
        gain_margin_db=nominal.gain_margin_db,
        phase_margin_deg=nominal.phase_margin_deg,
        sensitivity_peak_db=nominal.sensitivity_peak_db,
        crossover_hz=nominal.crossover_hz,
        worst_bandwidth_hz=min(r.bandwidth_hz for r in reports),
        worst_gain_margin_db=min(r.gain_margin_db for r in reports),
        worst_phase_margin_deg=min(r.phase_margin_deg for r in reports),
        worst_sensitivity_peak_db=max(r.sensitivity_peak_db for r in reports),
        stable=all(r.stable for r in reports),
        reports=reports,
    )


# --------------------------------------------------------------------------------------------
# plotting
# --------------------------------------------------------------------------------------------
def plot_loop(
    design_or_gains: FeedbackDesign | PIDGains,
    models: Sequence[control.TransferFunction | control.StateSpace]
    | control.TransferFunction
    | control.StateSpace,
    path: str | os.PathLike[str] | None = None,
    *,
    labels: Sequence[str] | None = None,
    ms_max_db: float = 6.0,
    n_freq: int = 2000,
) -> Figure:
    """Plot the Bode diagram of ``L = C·G`` and |S|, |T| for each model.

    The |T| axes mark the −3 dB level and each model's −3 dB bandwidth (dotted line and dot,
    interpolated on the plot grid); the |S| axes mark the ``ms_max_db`` limit. No pyplot state
    is used (a bare :class:`matplotlib.figure.Figure`), so it is safe with the Agg backend.

    Parameters
    ----------
    design_or_gains : FeedbackDesign or PIDGains
        Controller to plot.
    models : sequence of LTI
        Discrete plant models u [V] → y [µm] (``dt = 1/fs_hz``).
    path : str or os.PathLike or None, optional
        If given, save the figure there atomically (temporary file + ``os.replace``); the
        format follows the suffix (default PNG).
    labels : sequence of str or None, optional
        Legend labels per model (default ``model 0``, ``model 1``, ...).
    ms_max_db : float, optional
        Sensitivity limit drawn on the |S| axes [dB] (default 6 dB).
    n_freq : int, optional
        Number of plotted frequencies.

    Returns
    -------
    matplotlib.figure.Figure
        Figure with four axes: |L| [dB], ∠L [deg], |S| [dB], |T| [dB] versus frequency [Hz].

    """
    if isinstance(design_or_gains, FeedbackDesign):
        gains = design_or_gains.gains
    else:
        gains = design_or_gains
    if not isinstance(gains, PIDGains):
        raise TypeError("design_or_gains must be a FeedbackDesign or PIDGains")
    if isinstance(models, (control.TransferFunction, control.StateSpace)):
        models = [models]
    models = list(models)
    if labels is None:
        labels = [f"model {i}" for i in range(len(models))]
    if len(labels) != len(models):
        raise ValueError("labels must have one entry per model")
    ts = gains.ts_s
    omega = _frequency_grid(gains.fs_hz, n_freq, 1.0)
    f_hz = omega / (2.0 * np.pi)
    C = controller_tf(gains)

    fig = Figure(figsize=(11.0, 7.5), layout="constrained")
    ax = fig.subplots(2, 2, sharex=True)
    (ax_lm, ax_s), (ax_lp, ax_t) = ax
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key().get("color", ["C0"])
    for i, (model, label) in enumerate(zip(models, labels, strict=True)):
        _check_model(model, ts)
        color = colors[i % len(colors)]
        L = control.series(C, model)
        lr = _freqresp(L, omega)
        with np.errstate(divide="ignore", invalid="ignore"):
            s_r = 1.0 / (1.0 + lr)
            t_r = lr / (1.0 + lr)
            ax_lm.semilogx(f_hz, 20.0 * np.log10(np.abs(lr)), color=color, label=label)
            ax_lp.semilogx(f_hz, np.degrees(np.unwrap(np.angle(lr))), color=color, label=label)
            ax_s.semilogx(f_hz, 20.0 * np.log10(np.abs(s_r)), color=color, label=label)
            ax_t.semilogx(f_hz, 20.0 * np.log10(np.abs(t_r)), color=color, label=label)
        bw_hz = _bandwidth_from_grid(np.abs(t_r), f_hz)
        ax_t.axvline(bw_hz, color=color, ls=":", lw=1.0)
        ax_t.plot([bw_hz], [-3.0], "o", color=color, ms=4)
    ax_lm.axhline(0.0, color="k", lw=0.8)
    ax_lp.axhline(-180.0, color="k", lw=0.8)
    ax_s.axhline(ms_max_db, color="r", ls="--", lw=1.0, label=f"Ms limit {ms_max_db:g} dB")
    ax_t.axhline(-3.0, color="k", ls="--", lw=1.0, label="−3 dB (bandwidth)")
    ax_lm.set(ylabel="|L| [dB]", title="Loop gain L = C·G")
    ax_lp.set(ylabel="∠L [deg]", xlabel="Frequency [Hz]")
    ax_s.set(ylabel="|S| [dB]", title="Sensitivity S = 1/(1 + L)")
    ax_t.set(ylabel="|T| [dB]", xlabel="Frequency [Hz]", title="Complementary sensitivity T")
    ax_s.set_ylim(-60.0, max(ms_max_db + 6.0, 12.0))
    ax_t.set_ylim(-60.0, 12.0)
    for a in ax.ravel():
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize="small")
        a.set_xlim(f_hz[0], f_hz[-1])
    if path is not None:
        save_figure(fig, path)
    return fig


def design_for_stage(stage: PiezoStage, **kwargs: Any) -> FeedbackDesign:
    """Design the robust feedback loop of a piezo stage from its linear models.

    Parameters
    ----------
    stage : PiezoStage
        The stage; its ``design_models()`` (hysteresis-slope range and ±10 % resonance
        shift) must all meet the margins.
    **kwargs
        Passed to :func:`design_pid` (``structure``, margins, notch settings, …).

    Returns
    -------
    FeedbackDesign
        Gains and the python-control bandwidth (Hz) and margins (dB, deg).
    """
    key = (stage.params, tuple(sorted(kwargs.items())))
    try:
        hash(key)
    except TypeError:  # unhashable options: design without the cache
        return design_pid(list(stage.design_models().values()), stage.fs, **kwargs)
    if key not in _STAGE_DESIGNS:
        _STAGE_DESIGNS[key] = design_pid(list(stage.design_models().values()), stage.fs, **kwargs)
    return _STAGE_DESIGNS[key]


#: Designs already computed in this process, by stage parameters and options (the design is
#: deterministic and FeedbackDesign is immutable).
_STAGE_DESIGNS: dict[tuple, FeedbackDesign] = {}
