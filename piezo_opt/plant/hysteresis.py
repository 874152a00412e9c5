"""Play operators and the modified Prandtl–Ishlinskii (MPI) hysteresis model.

The MPI model (Kuhnen) maps an input voltage u (V) to an output through

* play operators ``z_i(k) = max(u(k) − r_i, min(u(k) + r_i, z_i(k−1)))`` with thresholds
  ``r_i ≥ 0`` (V); ``r_0 = 0`` gives the linear term;
* their weighted sum ``p = Σ w_i z_i`` (V);
* a superposition of one-sided dead zones ``Γ = Σ_j ws_j · max(p − d_j, 0)`` with dead-zone
  thresholds ``d_j`` (V), which makes the loop asymmetric.

Every function here works on numpy arrays and on CasADi ``SX``/``MX`` symbols alike, so the
same expressions build the symbolic stage model and the numeric reference.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "deadzone_superposition",
    "mpi_response",
    "play_update",
]


def _is_symbolic(*values: Any) -> bool:
    """Return True if any value is a CasADi symbolic or numeric matrix."""
    return any(isinstance(v, (ca.SX, ca.MX, ca.DM)) for v in values)


def play_update(z: Any, u: Any, r: Any) -> Any:
    """Advance play operators by one sample.

    Parameters
    ----------
    z : array_like or casadi.SX
        Previous operator outputs (V), one per threshold.
    u : float or casadi.SX
        Current input (V).
    r : array_like or casadi.SX
        Thresholds (V), ``r ≥ 0``.

    Returns
    -------
    array_like or casadi.SX
        New operator outputs ``max(u − r, min(u + r, z))`` (V).

    """
    if _is_symbolic(z, u, r):
        return ca.fmax(u - r, ca.fmin(u + r, z))
    return np.maximum(u - r, np.minimum(u + r, z))


def deadzone_superposition(p: Any, d: Any, ws: Any) -> Any:
    """Superpose one-sided dead zones, ``Γ = Σ_j ws_j · max(p − d_j, 0)``.

    Parameters
    ----------
    p : float or casadi.SX
        Play-operator sum (V).
    d : array_like
        Dead-zone thresholds (V).
    ws : array_like
        Dead-zone weights (dimensionless).

    Returns
    -------
    float or casadi.SX
        The dead-zone output Γ (V).

    """
    if _is_symbolic(p, d, ws):
        return ca.dot(ws, ca.fmax(p - d, 0))
    return float(np.dot(ws, np.maximum(p - np.asarray(d), 0.0)))


def mpi_response(
    u: np.ndarray,
    thresholds: np.ndarray,
    weights: np.ndarray,
    dz_thresholds: np.ndarray,
    dz_weights: np.ndarray,
    z0: np.ndarray | None = None,
) -> np.ndarray:
    """Rate-independent MPI output Γ for an input sequence (numpy reference).

    Parameters
    ----------
    u : numpy.ndarray, shape (N,)
        Input voltage sequence (V).
    thresholds, weights : numpy.ndarray, shape (n,)
        Play thresholds (V) and weights.
    dz_thresholds, dz_weights : numpy.ndarray, shape (m,)
        Dead-zone thresholds (V) and weights.
    z0 : numpy.ndarray, optional
        Initial operator states (V); default ``thresholds`` (the state after a descent to
        0 V).

    Returns
    -------
    numpy.ndarray, shape (N,)
        Γ(k) for each sample (V).

    """
    r = np.asarray(thresholds, dtype=float)
    w = np.asarray(weights, dtype=float)
    z = r.copy() if z0 is None else np.asarray(z0, dtype=float).copy()
    out = np.empty(len(u))
    for k, uk in enumerate(np.asarray(u, dtype=float)):
        z = play_update(z, uk, r)
        out[k] = deadzone_superposition(float(w @ z), dz_thresholds, dz_weights)
    return out
