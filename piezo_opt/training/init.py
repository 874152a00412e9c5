"""Initialisation of the offline fit.

k-means++ centres, widths from the distances between centres (optionally scaled by the
factor of a small grid that fits best), weights by bounded linear least squares (V).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import lsq_linear

from piezo_opt.rbf.core import pack_theta

__all__ = [
    "initial_theta",
    "kmeans_plus_plus",
]


# -- initialisation -------------------------------------------------------------------------
def kmeans_plus_plus(
    x: np.ndarray, k: int, rng: np.random.Generator, n_lloyd: int = 20
) -> np.ndarray:
    """k-means++ seeding followed by Lloyd iterations.

    Parameters
    ----------
    x : numpy.ndarray, shape (N, d)
        Samples.
    k : int
        Number of centres.
    rng : numpy.random.Generator
        Random source (seeded by the caller).
    n_lloyd : int, default 20
        Lloyd iterations after seeding.

    Returns
    -------
    numpy.ndarray, shape (k, d)
        Centres.
    """
    n = x.shape[0]
    if n < k:
        raise ValueError(f"need at least n_hidden = {k} samples to place the centres, got {n}")
    centres = [x[rng.integers(n)]]
    d2 = np.sum((x - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        total = d2.sum()
        idx = rng.integers(n) if total <= 0 else rng.choice(n, p=d2 / total)
        centres.append(x[idx])
        d2 = np.minimum(d2, np.sum((x - x[idx]) ** 2, axis=1))
    c = np.array(centres)
    for _ in range(n_lloyd):
        labels = np.argmin(np.sum((x[:, None, :] - c[None]) ** 2, axis=2), axis=1)
        for j in range(k):
            members = x[labels == j]
            if members.size:
                c[j] = members.mean(axis=0)
    return c


def _hidden(x: np.ndarray, c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hidden-layer outputs h (N×J) of eq. 3, as in ``rbf_forward`` (whose output is h @ w)."""
    d2 = np.sum((x[:, None, :] - c[None, :, :]) ** 2, axis=2)
    return np.exp(-d2 / (2.0 * np.asarray(b).reshape(1, -1) ** 2))


def initial_theta(
    x: np.ndarray,
    u: np.ndarray,
    n_hidden: int,
    width_bounds: tuple[float, float],
    rng: np.random.Generator,
    w_max_v: float = 1e3,
    width_scales: tuple[float, ...] = (1.0,),
) -> np.ndarray:
    """Return initial parameters: k-means++ centres, neighbour-distance widths, LS weights.

    Parameters
    ----------
    x : numpy.ndarray, shape (N, 4)
        Scaled features.
    u : numpy.ndarray, shape (N,)
        Targets (V).
    n_hidden : int
        Hidden nodes J.
    width_bounds : tuple of float
        (b_min, b_max).
    rng : numpy.random.Generator
        Random source.
    w_max_v : float, default 1000
        Bound on |w_j| in the linear least-squares fit of the weights (V).
    width_scales : tuple of float, default (1.0,)
        Factors tried on the neighbour-distance widths; the one whose (unbounded, normal
        equations with a ridge at rounding level) linear least-squares fit of the weights
        has the lowest SSE is kept (the first on ties).

    Returns
    -------
    numpy.ndarray
        θ = [C, b, w].
    """
    c = kmeans_plus_plus(x, n_hidden, rng)
    if n_hidden > 1:
        d = np.sqrt(np.sum((c[:, None, :] - c[None]) ** 2, axis=2))
        np.fill_diagonal(d, np.inf)
        nearest = np.sort(d, axis=1)[:, : min(2, n_hidden - 1)].mean(axis=1)
    else:
        nearest = np.array([np.sqrt(np.sum(np.var(x, axis=0)))])
    scales = np.asarray(width_scales, dtype=float).ravel()
    if scales.size == 0 or not np.all(np.isfinite(scales) & (scales > 0)):
        raise ValueError(f"width_scales must be positive finite factors, got {width_scales!r}")
    if scales.size > 1:
        sse = []
        for s in scales:
            h = _hidden(x, c, np.clip(s * nearest, *width_bounds))
            gram = h.T @ h
            gram[np.diag_indices(n_hidden)] += 1e-12 * max(float(np.trace(gram)), 1.0)
            resid = u - h @ np.linalg.solve(gram, h.T @ u)
            sse.append(float(resid @ resid))
        nearest = scales[int(np.argmin(sse))] * nearest
    b = np.clip(nearest, *width_bounds)
    h = _hidden(x, c, b)
    w = lsq_linear(h, u, bounds=(-w_max_v, w_max_v)).x
    return pack_theta(c, b, w)
