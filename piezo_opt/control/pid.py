"""The discrete PI(D) + notch feedback law of the piezo stage (gains, controller, C(z)).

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any, NamedTuple

import casadi
import control
import numpy as np

from piezo_opt.control.discretise import tustin1, tustin2
from piezo_opt.validation import check_fields, check_number

__all__ = [
    "CASADI_OPS",
    "FLOAT_OPS",
    "STRUCTURES",
    "DiscretePID",
    "LawOps",
    "PIDGains",
    "PIDStructure",
    "controller_tf",
    "law_step_function",
    "pid_law",
]


#: Controller structures understood by :func:`design_pid`.
STRUCTURES: tuple[str, ...] = ("pi", "pi_notch", "pid", "pid_notch")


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
            out.append(tustin2((1.0, 2.0 * zz, 1.0), (1.0, 2.0 * zp, 1.0), w, ts))
        if self.lowpass_hz is not None:
            w = 2.0 * math.pi * self.lowpass_hz
            if self.lowpass_order == 1:
                out.append(tustin1((0.0, 1.0), (1.0, 1.0), w, ts))
            else:
                out.append(tustin2((0.0, 0.0, 1.0), (1.0, math.sqrt(2.0), 1.0), w, ts))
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

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PIDGains:
        """Rebuild gains from :meth:`to_dict` output (e.g. read from a ``feedback.json``).

        Every field must be present (and no other); numbers must be finite JSON numbers,
        ``derivative_filter_hz``, ``notch_hz`` and ``lowpass_hz`` may be ``None``, and
        ``lowpass_order`` must be the integer 1 or 2; then the usual checks apply.

        Raises
        ------
        ValueError
            Naming the missing, unknown or invalid field.

        """
        names = [f.name for f in fields(cls)]
        check_fields("PIDGains", data, names)
        values: dict[str, Any] = {}
        for name in names:
            value = data[name]
            if name == "lowpass_order":
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"PIDGains.lowpass_order must be 1 or 2, got {value!r}")
                values[name] = value
            else:
                optional = name in ("derivative_filter_hz", "notch_hz", "lowpass_hz")
                values[name] = check_number("PIDGains", name, value, optional=optional)
        return cls(**values)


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


# --------------------------------------------------------------------------------------------
# implementable controller
# --------------------------------------------------------------------------------------------
class LawOps(NamedTuple):
    """The branch and logic operations of a control law: Python's on floats, CasADi's on SX."""

    if_else: Callable[[Any, Any, Any], Any]
    logic_and: Callable[[Any, Any], Any]
    logic_or: Callable[[Any, Any], Any]


#: :class:`LawOps` of the float implementation (one sample at a time in Python).
FLOAT_OPS = LawOps(
    if_else=lambda c, a, b: a if c else b,
    logic_and=lambda a, b: a and b,
    logic_or=lambda a, b: a or b,
)


#: :class:`LawOps` of the CasADi implementation (symbolic, code-generated).
CASADI_OPS = LawOps(if_else=casadi.if_else, logic_and=casadi.logic_and, logic_or=casadi.logic_or)


def pid_law(
    x: Sequence[Any],
    e: Any,
    u_ff: Any,
    p: Sequence[Any],
    structure: PIDStructure,
    ops: LawOps,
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


def law_step_function(name: str, law: Callable, n_states: int, n_params: int) -> casadi.Function:
    """Wrap a controller law as the named SX step ``(xc, e, u_ff, p) -> (xc_next, u_fb)``.

    ``law(xs, e, u_ff, ps, ops)`` takes the state and parameter lists and returns
    ``(x_next, u_fb)``: e in µm, u_ff and u_fb in V. The closed-loop simulator's compiled
    path calls this signature for every feedback block.
    """
    xc = casadi.SX.sym("xc", n_states)
    e = casadi.SX.sym("e")
    u_ff = casadi.SX.sym("u_ff")
    p = casadi.SX.sym("p", n_params)
    xs = [xc[i] for i in range(n_states)]
    ps = [p[i] for i in range(n_params)]
    x_next, u_fb = law(xs, e, u_ff, ps, CASADI_OPS)
    return casadi.Function(
        name,
        [xc, e, u_ff, p],
        [casadi.vertcat(*x_next), u_fb],
        ["xc", "e", "u_ff", "p"],
        ["xc_next", "u_fb"],
    )


@lru_cache(maxsize=32)
def _build_casadi_function(structure: PIDStructure) -> casadi.Function:
    def law(xs, e, u_ff, ps, ops):
        return pid_law(xs, e, u_ff, ps, structure, ops)

    return law_step_function("pid_step", law, structure.n_states, structure.n_params)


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
        self._x, u_fb = pid_law(
            self._x, float(e_um), float(u_ff_v), self._p, self._structure, FLOAT_OPS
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
