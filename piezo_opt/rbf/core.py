"""Gaussian RBF network: the model-free feedforward of the paper (eqs. 1, 3, 7).

Inputs are the trajectory features X = [r (µm), v (µm/s), a (µm/s²), jerk (µm/s³)]
(eq. 1), mapped by a :class:`FeatureScaler` to scaled features x ∈ [−1, 1]⁴. Hidden node j
is ``h_j = exp(−‖x − C_j‖² / (2 b_j²))`` (eq. 3) and the output voltage is
``U_n = Σ_j w_j h_j`` (eq. 7), in V.

The parameter vector θ used by the solvers, the symbolic functions and the generated C code
is ``θ = [C (J×4, row-major), b (J), w (J)]``.

:func:`rbf_forward` is the one definition of eqs. 3 and 7; it evaluates numpy arrays and
CasADi ``SX``/``MX`` matrices alike, so training, prediction, the symbolic ``to_casadi``
function and the online update law share it.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.validation import finite_array, positive_int

__all__ = [
    "FEATURE_NAMES",
    "is_casadi",
    "network_jacobian",
    "node_positions",
    "pack_theta",
    "per_group",
    "rbf_forward",
    "rbf_jacobian",
    "theta_slices",
    "unpack_theta",
]


#: Names and units of the four input features (eq. 1).
FEATURE_NAMES: tuple[str, ...] = ("r_um", "v_um_per_s", "a_um_per_s2", "jerk_um_per_s3")


N_FEATURES = 4


def is_casadi(x: Any) -> bool:
    """Return True if ``x`` is a CasADi matrix (SX, MX or DM): the symbolic path applies."""
    return isinstance(x, (ca.SX, ca.MX, ca.DM))


def rbf_forward(x: Any, centers: Any, widths: Any, weights: Any) -> Any:
    """Evaluate the network on scaled features (eqs. 3 and 7).

    Parameters
    ----------
    x : numpy.ndarray or casadi.SX/MX, shape (N, 4)
        Scaled features, one row per sample.
    centers : shape (J, 4)
        Centres C_j in scaled-feature space.
    widths : shape (J,) or (J, 1)
        Widths b_j (> 0).
    weights : shape (J,) or (J, 1)
        Output weights w_j (V).

    Returns
    -------
    numpy.ndarray of shape (N,) or casadi matrix of shape (N, 1)
        Network output U_n (V).
    """
    if is_casadi(x) or is_casadi(centers):
        n = x.shape[0]
        j = centers.shape[0]
        d2 = 0
        for i in range(N_FEATURES):
            d2 = d2 + (ca.repmat(x[:, i], 1, j) - ca.repmat(centers[:, i].T, n, 1)) ** 2
        b = ca.reshape(widths, 1, j)
        h = ca.exp(-d2 / (2 * ca.repmat(b, n, 1) ** 2))
        return ca.mtimes(h, ca.reshape(weights, j, 1))
    x = np.asarray(x, dtype=float)
    d2 = np.sum((x[:, None, :] - np.asarray(centers)[None, :, :]) ** 2, axis=2)
    h = np.exp(-d2 / (2.0 * np.asarray(widths).reshape(1, -1) ** 2))
    return h @ np.asarray(weights).reshape(-1)


def pack_theta(centers: np.ndarray, widths: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Pack (C, b, w) into θ = [C row-major, b, w]."""
    return np.concatenate([np.asarray(centers).ravel(), np.ravel(widths), np.ravel(weights)])


def theta_slices(n_hidden: int) -> tuple[slice, slice, slice]:
    """Slices of the groups C (4J entries, row-major), b (J) and w (J) in θ."""
    j = n_hidden
    return slice(0, 4 * j), slice(4 * j, 5 * j), slice(5 * j, 6 * j)


def node_positions(n_hidden: int) -> np.ndarray:
    """Positions in θ of node j's parameters (C_j0, C_j1, C_j2, C_j3, b_j, w_j), shape (J, 6)."""
    j = np.arange(n_hidden)[:, None]
    return np.hstack([4 * j + np.arange(N_FEATURES), 4 * n_hidden + j, 5 * n_hidden + j])


def unpack_theta(theta: Any, n_hidden: int) -> tuple[Any, Any, Any]:
    """Split θ into (C (J×4), b (J), w (J)); numpy or CasADi."""
    j = n_hidden
    sc, sb, sw = theta_slices(j)
    if is_casadi(theta):
        return ca.reshape(theta[sc], 4, j).T, theta[sb], theta[sw]
    theta = np.asarray(theta, dtype=float)
    return theta[sc].reshape(j, 4), theta[sb], theta[sw]


def check_features(X: Any, name: str = "X") -> np.ndarray:
    """Return ``X`` as a finite (N, 4) float array or raise ``ValueError`` naming the problem."""
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != N_FEATURES:
        raise ValueError(
            f"{name} must have shape (N, 4) with columns r (µm), v (µm/s), a (µm/s²), "
            f"jerk (µm/s³); got {X.shape}"
        )
    if X.shape[0] == 0:
        raise ValueError(f"{name} has no samples")
    bad = np.argwhere(~np.isfinite(X))
    if bad.size:
        k, i = bad[0]
        raise ValueError(f"{name} has a non-finite value at row {k}, column {FEATURE_NAMES[i]}")
    return X


def check_targets(U: Any, n: int) -> np.ndarray:
    """Return control targets ``U`` (V) as a finite length-``n`` array or raise."""
    U = np.asarray(U, dtype=float)
    if U.shape != (n,):
        raise ValueError(
            f"U must have shape ({n},) (one control value in V per sample), got {U.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(U))
    if bad.size:
        raise ValueError(f"U has a non-finite value at sample {bad[0]}")
    return U


# -- symbolic helpers --------------------------------------------------------------------
def per_group(values: Any, n_hidden: int) -> Any:
    """Expand one value per group (C, b, w) to one value per entry of θ.

    Parameters
    ----------
    values : array_like or casadi.SX of length 3
        Values for the centres, widths and weights.
    n_hidden : int
        Hidden nodes J.

    Returns
    -------
    numpy.ndarray or casadi.SX of length 6J
        ``[values[0]] * 4J + [values[1]] * J + [values[2]] * J``.
    """
    j = n_hidden
    if isinstance(values, (ca.SX, ca.MX)):
        return ca.vertcat(
            ca.repmat(values[0], 4 * j, 1), ca.repmat(values[1], j, 1), ca.repmat(values[2], j, 1)
        )
    v = np.broadcast_to(np.asarray(values, dtype=float), (3,))
    return np.concatenate([np.full(4 * j, v[0]), np.full(j, v[1]), np.full(j, v[2])])


# -- the linearised learning session ------------------------------------------------------
def network_jacobian(theta: np.ndarray, x: np.ndarray, n_hidden: int | None = None) -> np.ndarray:
    """Jacobian of the network output U_n (V) in θ at scaled features x.

    Parameters
    ----------
    theta : numpy.ndarray, shape (6J,)
        Parameters [C (J×4, row-major), b, w].
    x : numpy.ndarray, shape (N, 4)
        Scaled features (the network's input space).
    n_hidden : int, optional
        Hidden nodes J; default ``len(theta) // 6``.

    Returns
    -------
    numpy.ndarray, shape (N, 6J)
        ``∂U_n/∂θ`` (V per unit of θ): ``w_j h_j (x − C_j)/b_j²`` for the centres,
        ``w_j h_j ‖x − C_j‖²/b_j³`` for the widths, ``h_j`` for the weights.
    """
    theta = finite_array("theta", theta, ndim=1).real
    j = theta.size // 6 if n_hidden is None else positive_int("n_hidden", n_hidden)
    if theta.size != 6 * j or j < 1:
        raise ValueError(f"theta must have 6·J entries (J = {j}), got {theta.size}")
    x = finite_array("x", x, ndim=2).real
    if x.shape[1] != N_FEATURES:
        raise ValueError(f"x must have {N_FEATURES} columns (scaled features), got {x.shape}")
    c, b, w = unpack_theta(theta, j)
    if np.any(b <= 0):
        raise ValueError("the widths b in theta must be > 0")
    return rbf_jacobian(x, c, b, w)


def rbf_jacobian(
    x: np.ndarray, centers: np.ndarray, widths: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """Jacobian ∂U_n/∂θ (N×6J) of the network output at scaled features x, unchecked.

    Columns in θ order [C (row-major), b, w]: ``w_j h_j (x − C_j)/b_j²``,
    ``w_j h_j ‖x − C_j‖²/b_j³`` and ``h_j`` (eqs. 9–11 with the factor h_j). Non-finite
    inputs give non-finite entries (numpy's warnings are the caller's to silence);
    :func:`network_jacobian` is the checked form.
    """
    c, b, w = centers, widths, weights
    d = x[:, None, :] - c[None, :, :]
    d2 = np.sum(d * d, axis=2)
    h = np.exp(-d2 / (2.0 * b * b))
    wh = w * h
    jc = (wh / (b * b))[:, :, None] * d
    jb = wh * d2 / (b * b * b)
    return np.concatenate([jc.reshape(x.shape[0], 4 * c.shape[0]), jb, h], axis=1)
