"""Closed-form gain limit and shape search shared by the loop designs.

For a controller shape at unit scale, :func:`gain_limit` gives the largest scale meeting
the Ms, PM and GM limits on every model from the frequency responses; :func:`optimise_shape`
searches the shape for maximum nominal bandwidth (grid, then Nelder–Mead). Used by
:func:`~piezo_opt.control.design.design_pid` and
:func:`~piezo_opt.control.structures.design_robust` (docs/design.md §4).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

import numpy as np
import scipy.optimize

__all__ = ["MarginLimits", "ShapeEvaluator", "gain_limit", "optimise_shape"]


class ShapeEvaluator(Protocol):
    """A design problem over controller shape variables, as :func:`optimise_shape` sees it.

    ``variables`` names the shape variables (``"log…"`` ones are searched in log10);
    ``evaluate(theta)`` returns the nominal bandwidth [Hz] of the shape ``theta`` at its
    largest admissible gain scale (0 if none), then that scale.
    """

    variables: list[str]

    def evaluate(self, theta: Any) -> tuple[float, float]:
        """Return (nominal bandwidth [Hz], gain scale) of the shape ``theta``."""
        ...


class MarginLimits(NamedTuple):
    """Robustness limits of a loop design in linear units (from Ms [dB], PM [deg], GM [dB])."""

    ms: float  # max |S| (linear)
    pm_rad: float  # min phase margin
    gm: float  # max |L| at phase crossings (linear, < 1)


def gain_limit(l0: np.ndarray, lim: MarginLimits) -> float:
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


def optimise_shape(
    prob: ShapeEvaluator, grids: dict[str, np.ndarray], bounds: dict[str, tuple[float, float]]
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
