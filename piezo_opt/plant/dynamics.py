"""Linear parts of the stage, discretised exactly (zero-order hold) at the sample rate.

Amplifier lag, creep chain and structural mode are linear time-invariant blocks; their
discrete coefficients are computed here in numpy and passed to the symbolic stage model as
parameters, so one compiled model serves every parameter set.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = [
    "first_order_pole",
    "mode_zoh",
]


def first_order_pole(cutoff_hz: float | np.ndarray, fs_hz: float) -> float | np.ndarray:
    """Discrete pole of a unit-DC-gain first-order lag under zero-order hold.

    Parameters
    ----------
    cutoff_hz : float or numpy.ndarray
        Corner frequency (Hz); ``1/(2π τ)`` for a time constant τ (s).
    fs_hz : float
        Sample rate (Hz).

    Returns
    -------
    float or numpy.ndarray
        ``a = exp(−2π f_c / fs)``; the lag is ``y(k+1) = a·y(k) + (1 − a)·u(k)``.

    """
    return np.exp(-2.0 * np.pi * np.asarray(cutoff_hz, dtype=float) / fs_hz)


def mode_zoh(freq_hz: float, damping: float, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of a unit-DC-gain second-order mode.

    The continuous mode is ``ω² / (s² + 2ζωs + ω²)`` with states (position, velocity).

    Parameters
    ----------
    freq_hz : float
        Natural frequency f_n (Hz).
    damping : float
        Damping ratio ζ (dimensionless).
    fs_hz : float
        Sample rate (Hz).

    Returns
    -------
    A : numpy.ndarray, shape (2, 2)
        Discrete state matrix (position in µm, velocity in µm/s for a µm input).
    B : numpy.ndarray, shape (2,)
        Discrete input vector.

    """
    w = 2.0 * np.pi * freq_hz
    a_c = np.array([[0.0, 1.0], [-(w**2), -2.0 * damping * w]])
    b_c = np.array([[0.0], [w**2]])
    m = np.zeros((3, 3))
    m[:2, :2] = a_c
    m[:2, 2:] = b_c
    e = expm(m / fs_hz)
    return e[:2, :2], e[:2, 2]
