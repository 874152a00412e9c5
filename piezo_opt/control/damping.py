"""A PI(D) law with a parallel damping section: the feedback block of a damping loop.

The law is, on the tracking error ``e = r − y`` [µm] at every sample::

    d_k   = K_d(z) e_k                    damping section (one biquad) [V]
    u_fb  = C_pid(e)_k + d_k              C_pid: the DiscretePID law (prefilter, PI(D))

``K_d`` is a second-order section ``(b0 + b1 z⁻¹ + b2 z⁻²)/(1 + a1 z⁻¹ + a2 z⁻²)`` [V/µm]
(a first-order one has ``b2 = a2 = 0``), e.g. the positive-position-feedback filter
``−g ω_f²/(s² + 2ζ_f ω_f s + ω_f²)`` discretised with Tustin. Seen from the loop this is the
inner damping loop on ``y`` plus the outer tracking loop (``u = C_pid·e − K·y`` with
``K = −K_d``) in one-degree-of-freedom form: the loop gain, the margins and the stability
are those of the cascade; the reference additionally passes through ``K_d``, which is
small below the mode.

Anti-windup: the integrator of the PI(D) law is clamped (conditional integration, as in
:mod:`piezo_opt.control.pid`) on the *total* command ``u_ff + d + kp·ef + I``; the damping
section is a stable filter and runs freely.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import casadi
import control
import numpy as np

from piezo_opt.control.pid import (
    FLOAT_OPS,
    DiscretePID,
    PIDGains,
    PIDStructure,
    controller_tf,
    law_step_function,
    pid_law,
)

__all__ = ["DampedPID", "damping_section_tf"]


def _section(sec: Sequence[float]) -> tuple[float, float, float, float, float]:
    vals = tuple(float(v) for v in sec)
    if len(vals) == 3:
        b0, b1, a1 = vals
        return (b0, b1, 0.0, a1, 0.0)
    if len(vals) != 5:
        raise ValueError(f"damping section must have 3 or 5 coefficients, got {len(vals)}")
    if not np.all(np.isfinite(vals)):
        raise ValueError("damping section coefficients must be finite")
    return vals  # type: ignore[return-value]


def damping_section_tf(section: Sequence[float], fs_hz: float) -> control.TransferFunction:
    """Return the damping section ``K_d(z)`` [V/µm] as a discrete transfer function."""
    b0, b1, b2, a1, a2 = _section(section)
    return control.tf([b0, b1, b2], [1.0, a1, a2], 1.0 / fs_hz)


def _law(x, e, u_ff, p, structure: PIDStructure, ops):
    """One sample: damping section then the PID law; ``p`` = pid params + 5 coefficients."""
    n_pid = structure.n_params
    b0, b1, b2, a1, a2 = (p[n_pid + i] for i in range(5))
    s1, s2 = x[-2], x[-1]
    d = b0 * e + s1
    s1n = b1 * e - a1 * d + s2
    s2n = b2 * e - a2 * d
    x_pid, u_pid = pid_law(list(x[:-2]), e, u_ff + d, list(p[:n_pid]), structure, ops)
    return [*x_pid, s1n, s2n], u_pid + d


@lru_cache(maxsize=16)
def _casadi_function(structure: PIDStructure) -> casadi.Function:
    def law(xs, e, u_ff, ps, ops):
        return _law(xs, e, u_ff, ps, structure, ops)

    n_states, n_params = structure.n_states + 2, structure.n_params + 5
    return law_step_function("damped_pid_step", law, n_states, n_params)


class DampedPID:
    """Discrete PI(D) law with a parallel damping section and anti-windup (a Feedback block).

    Parameters
    ----------
    gains : PIDGains
        The tracking law (PI(D), notch, low-pass, saturation limits).
    section : sequence of float
        Damping section ``(b0, b1, b2, a1, a2)`` or ``(b0, b1, a1)`` [V/µm].
    anti_windup : bool, default True
        Conditional integration of the PI(D) integrator on the total command.

    Notes
    -----
    State: the :class:`~piezo_opt.control.pid.DiscretePID` state, then the two states of the
    damping section (direct form II transposed).

    """

    def __init__(
        self, gains: PIDGains, section: Sequence[float], *, anti_windup: bool = True
    ) -> None:
        if not isinstance(gains, PIDGains):
            raise TypeError(f"gains must be a PIDGains instance, got {type(gains).__name__}")
        self._pid = DiscretePID(gains, anti_windup=anti_windup)
        self._section = _section(section)
        self._structure = gains.structure()
        self._p = tuple(self._pid.params_vector().tolist()) + self._section
        self._x: list[float] = [0.0] * self.n_states

    @property
    def gains(self) -> PIDGains:
        """Settings of the tracking law."""
        return self._pid.gains

    @property
    def section(self) -> tuple[float, float, float, float, float]:
        """Damping section coefficients ``(b0, b1, b2, a1, a2)``."""
        return self._section

    @property
    def n_states(self) -> int:
        """Number of controller states."""
        return self._structure.n_states + 2

    @property
    def state(self) -> np.ndarray:
        """Copy of the controller state."""
        return np.array(self._x, dtype=float)

    @property
    def integrator_v(self) -> float:
        """Current integrator output of the PI(D) law [V]."""
        return self._x[sum(self._structure.section_orders)]

    def reset(self) -> None:
        """Reset the controller state to zeros."""
        self._x = [0.0] * self.n_states

    def step(self, e_um: float, u_ff_v: float = 0.0) -> float:
        """Advance one sample; return the unsaturated feedback command ``u_fb`` [V]."""
        self._x, u_fb = _law(self._x, float(e_um), float(u_ff_v), self._p, self._structure,
                             FLOAT_OPS)  # fmt: skip
        return float(u_fb)

    def params_vector(self) -> np.ndarray:
        """Parameter vector: the DiscretePID vector followed by the 5 section coefficients."""
        return np.array(self._p, dtype=float)

    def casadi_function(self) -> casadi.Function:
        """SX function ``(xc, e [µm], u_ff [V], p) -> (xc_next, u_fb [V])`` of :meth:`step`."""
        return _casadi_function(self._structure)

    def transfer_function(self) -> control.TransferFunction:
        """Linear controller ``C_pid(z) + K_d(z)`` from error [µm] to feedback [V]."""
        return controller_tf(self.gains) + damping_section_tf(self._section, self.gains.fs_hz)
