"""The frequency-domain toolkit shared by control/ and plotting/.

Log frequency grids up to just below Nyquist, frequency responses of python-control models on
a grid (:func:`freqresp`) or at one frequency (:func:`eval_at`), the response of a
:class:`~piezo_opt.control.pid.PIDGains` controller at points ``z⁻¹ = e^{−jωT}``
(:func:`controller_freqresp_zi`) and the −3 dB bandwidth read off a grid
(:func:`bandwidth_from_grid`). Frequencies in rad/s unless the name says Hz.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import control
import numpy as np

from piezo_opt.control.pid import PIDGains

__all__ = [
    "SQRT_HALF",
    "bandwidth_from_grid",
    "check_model",
    "controller_freqresp_zi",
    "eval_at",
    "freqresp",
    "frequency_grid",
    "prefilter_freqresp",
]


#: |T| at the −3 dB bandwidth, 1/√2 [-].
SQRT_HALF = 1.0 / math.sqrt(2.0)


def check_model(model: Any, ts: float | None = None) -> float:
    """Check a discrete SISO python-control model (u [V] → y [µm]); return its dt [s].

    Parameters
    ----------
    model : control.TransferFunction or control.StateSpace
        The model.
    ts : float, optional
        Sample period the model must have [s] (relative tolerance 1e-9).

    Raises
    ------
    TypeError
        If the model is not a python-control LTI model.
    ValueError
        If it is not SISO, not discrete-time, or its dt differs from ``ts``.

    """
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


def frequency_grid(fs_hz: float, n: int, f_min_hz: float) -> np.ndarray:
    """Log grid of ``n`` angular frequencies [rad/s] from ``f_min_hz`` to just below Nyquist."""
    f_max = 0.5 * fs_hz * (1.0 - 1e-4)
    return 2.0 * np.pi * np.logspace(math.log10(f_min_hz), math.log10(f_max), n)


def freqresp(sys: Any, omega: np.ndarray) -> np.ndarray:
    """Complex response of a SISO python-control model on the grid ``omega`` [rad/s].

    Division warnings (a pole on the grid) are silenced; such points come out non-finite.
    """
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.asarray(control.frequency_response(sys, omega).complex).reshape(-1)


def eval_at(sys: Any, w: float, ts: float) -> complex:
    """Response of a discrete SISO model at one frequency ``w`` [rad/s]: z = e^{jwT}, T = ts [s]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return complex(np.asarray(sys(np.exp(1j * w * ts))).reshape(-1)[0])


def prefilter_freqresp(sections: Sequence[tuple[float, ...]], zi: np.ndarray) -> np.ndarray:
    """Response of a cascade of first/second-order sections at the points ``zi`` = z⁻¹.

    A section is ``(b0, b1, b2, a1, a2)`` or ``(b0, b1, a1)`` (coefficients of z⁻¹, as
    :meth:`~piezo_opt.control.pid.PIDGains.sections` returns them).
    """
    out = np.ones_like(zi)
    for sec in sections:
        if len(sec) == 5:
            b0, b1, b2, a1, a2 = sec
            out = out * (b0 + zi * (b1 + zi * b2)) / (1.0 + zi * (a1 + zi * a2))
        else:
            b0, b1, a1 = sec
            out = out * (b0 + zi * b1) / (1.0 + zi * a1)
    return out


def controller_freqresp_zi(gains: PIDGains, zi: np.ndarray) -> np.ndarray:
    """Response C(z) [V/µm] of the controller ``gains`` at the points ``zi`` = z⁻¹.

    The same C(z) as :func:`~piezo_opt.control.pid.controller_tf`, evaluated directly: the
    prefilter sections times kp + ki·Ts/(1 − z⁻¹) (+ the filtered derivative).
    """
    out = prefilter_freqresp(gains.sections(), zi)
    pid = np.full_like(zi, gains.kp)
    one_minus = 1.0 - zi
    with np.errstate(divide="ignore", invalid="ignore"):
        pid = pid + gains.ki * gains.ts_s / one_minus
    if gains.kd > 0.0:
        a_d, b_d = gains.derivative_coefficients()
        pid = pid + b_d * one_minus / (1.0 - a_d * zi)
    return out * pid


def bandwidth_from_grid(t_mag: np.ndarray, f_hz: np.ndarray) -> float:
    """−3 dB bandwidth [Hz]: the first crossing of |T| = 1/√2 on the grid ``f_hz``.

    Interpolated in log f and dB between the two grid points around the crossing; the last
    grid frequency if |T| never drops below 1/√2, the first if it starts below.
    """
    below = np.nonzero(t_mag < SQRT_HALF)[0]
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
    target = 20.0 * math.log10(SQRT_HALF)
    t = (ya - target) / (ya - yb) if ya != yb else 0.0
    return float(10.0 ** (math.log10(f_hz[j - 1]) + t * math.log10(f_hz[j] / f_hz[j - 1])))
