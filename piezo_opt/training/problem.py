"""The offline NLP, described apart from its solve (:mod:`piezo_opt.training.solve`).

Problem (scaled features x_k, targets U_k in V, parameters θ = (C, b, w))::

    minimise    ½ Σ_k (U_k − U_n(x_k; θ))²  +  ½ Σ_g λ_g ‖θ_g‖²      (eq. 8, eq. 15's λ)
    subject to  b_min ≤ b_j ≤ b_max                                    (widths)
                u_lo ≤ U_n(x_k; θ) ≤ u_hi   for k in a constraint set   (output, V)

:class:`FitSettings` holds the plain settings of a fit and :class:`FitProblem` the problem:
data, θ layout, bounds, and the objective, gradient and Hessian terms as compiled
per-sample residuals (V), their Jacobian and second-order terms wrapped in CasADi callbacks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.paper import U_RANGE_V
from piezo_opt.rbf.core import N_FEATURES, per_group, rbf_forward, unpack_theta
from piezo_opt.training.least_squares import LeastSquaresState, ProjectedState, ReducedLeastSquares
from piezo_opt.training.residuals import Residuals, residual_jacobian_function

__all__ = [
    "HESSIANS",
    "METHODS",
    "FitProblem",
    "FitSettings",
    "residual_jacobian_function",
]


#: Hessian options of the offline fit.
HESSIANS = ("least-squares", "gauss-newton", "exact", "limited-memory")


#: Solve methods of the offline fit: all of θ at once, or the weights projected out and the
#: centres and widths solved by IPOPT ('varpro') or by Levenberg–Marquardt ('lm').
METHODS = ("full", "varpro", "lm")


@dataclass(frozen=True)
class FitSettings:
    """Plain settings of an offline fit, validated on creation.

    Attributes
    ----------
    n_hidden : int
        Hidden nodes J.
    width_bounds : (float, float)
        Bounds [b_min, b_max] on every width (scaled-feature units), 0 < b_min < b_max.
    output_bounds : (float, float)
        Bounds on the output U_n on the training samples (V).
    lambdas : float or (float, float, float)
        λ of eq. 15 per group (C, b, w); one value is used for every group.
    hessian : {'least-squares', 'gauss-newton', 'exact', 'limited-memory'}
        Hessian given to IPOPT in the full-space solve (see
        :class:`~piezo_opt.models.network.RBFNetwork`).
    method : {'full', 'varpro', 'lm'}
        'full' (default): IPOPT over all of θ. 'varpro': IPOPT over the centres and widths
        with the weights solved exactly for each (variable projection, see
        :class:`ProjectedState`), then the full-space NLP only if the output bounds are
        violated — faster to a low SSE, but at λ = 1e-6 its weights grow large and partly
        cancel, and the network extrapolates worse (docs/design.md §7). 'lm': the same
        reduced problem solved by Levenberg–Marquardt with its exact Jacobian
        (:class:`ReducedLeastSquares`), the same fallback.
    continuation_samples : int
        With 'varpro' or 'lm' and more than twice this many samples, the reduced problem is
        first solved on a seeded random subset of this many samples (with 'lm' at least
        100 per hidden node) and the full set is solved from its result (0: no
        continuation).
    max_iter : int
        IPOPT iteration limit of each solve.
    tol : float
        IPOPT convergence tolerance.
    constraint_samples : int
        Largest number of samples carrying an explicit output-bound constraint.
    n_starts : int
        Initialisations tried (different k-means++ seeds); the lowest SSE wins.
    seed : int
        Seed of the initialisation.
    """

    n_hidden: int = 15
    width_bounds: tuple[float, float] = (0.05, 2.0)
    output_bounds: tuple[float, float] = U_RANGE_V
    lambdas: tuple[float, float, float] = (1e-6, 1e-6, 1e-6)
    hessian: str = "least-squares"
    method: str = "full"
    continuation_samples: int = 3000
    max_iter: int = 500
    tol: float = 1e-8
    constraint_samples: int = 200
    n_starts: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.n_hidden, (int, np.integer)) and self.n_hidden >= 1):
            raise ValueError(f"n_hidden must be a positive integer, got {self.n_hidden!r}")
        b_min, b_max = (float(v) for v in self.width_bounds)
        if not (0 < b_min < b_max and math.isfinite(b_max)):
            raise ValueError(
                f"width_bounds must satisfy 0 < b_min < b_max (b = 0 is a singularity of "
                f"eq. 3), got {self.width_bounds}"
            )
        lo, hi = (float(v) for v in self.output_bounds)
        if not lo < hi:
            raise ValueError(f"output_bounds must satisfy lo < hi (V), got {self.output_bounds}")
        lam = np.broadcast_to(np.asarray(self.lambdas, dtype=float), (3,))
        if np.any(lam < 0) or not np.all(np.isfinite(lam)):
            raise ValueError(f"regularization must be >= 0, got {self.lambdas}")
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {self.hessian!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        cs = self.continuation_samples
        if not (isinstance(cs, (int, np.integer)) and not isinstance(cs, bool) and cs >= 0):
            raise ValueError(f"continuation_samples must be an integer >= 0, got {cs!r}")
        object.__setattr__(self, "continuation_samples", int(cs))
        object.__setattr__(self, "n_hidden", int(self.n_hidden))
        object.__setattr__(self, "width_bounds", (b_min, b_max))
        object.__setattr__(self, "output_bounds", (lo, hi))
        object.__setattr__(self, "lambdas", tuple(float(v) for v in lam))


class FitProblem:
    """The offline NLP on one data set: data, θ layout, bounds and objective terms.

    Parameters
    ----------
    x : numpy.ndarray, shape (N, 4)
        Scaled features.
    u : numpy.ndarray, shape (N,)
        Targets (V).
    settings : FitSettings
        Nodes, bounds and λ (the solver settings are not used here).
    """

    def __init__(self, x: np.ndarray, u: np.ndarray, settings: FitSettings) -> None:
        self.x = x
        self.u = u
        self.n_hidden = settings.n_hidden
        self.width_bounds = settings.width_bounds
        self.output_bounds = settings.output_bounds
        #: λ per entry of θ (``per_group`` of the three group values).
        self.lam_diag = per_group(settings.lambdas, self.n_hidden)
        #: Compiled residuals, Jacobian and Hessian terms of the data.
        self.residuals = Residuals(self.n_hidden, x, u)

    @property
    def n_theta(self) -> int:
        """Entries of θ = [C (J×4, row-major), b, w]: 6J."""
        return 6 * self.n_hidden

    def theta_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (lbx, ubx) on θ: the widths in ``width_bounds``, the rest free."""
        b_min, b_max = self.width_bounds
        return (
            per_group((-np.inf, b_min, -np.inf), self.n_hidden),
            per_group((np.inf, b_max, np.inf), self.n_hidden),
        )

    def check_theta(self, theta: Any) -> np.ndarray:
        """Return a start θ as a float array of 6J finite values or raise ``ValueError``."""
        theta = np.array(theta, dtype=float)
        if theta.shape != (self.n_theta,) or not np.all(np.isfinite(theta)):
            raise ValueError(f"theta0 must be {self.n_theta} finite values")
        return theta

    def output_violation(self, theta: np.ndarray) -> np.ndarray:
        """Violation of the output bounds per sample at θ (V; ≤ 0 where they hold)."""
        lo, hi = self.output_bounds
        un = self.u - self.residuals.residuals(theta)
        return np.maximum(lo - un, un - hi)

    def max_violation(self, theta: np.ndarray) -> float:
        """Largest violation of the output bounds over all samples at θ (V, ≥ 0)."""
        lo, hi = self.output_bounds
        un = self.u - self.residuals.residuals(theta)
        return float(max(0.0, np.max(lo - un), np.max(un - hi)))

    def node_outputs(self, theta: np.ndarray) -> np.ndarray:
        """Node outputs h_j(x_k) at θ, an (N, J) array; U_n = h @ w (V) is linear in w."""
        return self.residuals.node_outputs(theta)

    def sse(self, theta: np.ndarray) -> float:
        """Sum of squared residuals Σ e² at θ (V²)."""
        e = self.residuals.residuals(theta)
        return float(e @ e)

    def symbolic(
        self, theta: ca.MX, x_cons: ca.MX, data: tuple[ca.MX, ca.MX] | None = None
    ) -> tuple[ca.MX | None, ca.MX]:
        """Return the NLP as MX expressions of θ: (objective or None, constraints).

        The constraints are U_n (V) at the constraint samples ``x_cons`` (m×4). With
        ``data`` = (x (N×4), U (N)) symbolic, the objective is the whole-matrix
        ½ Σ e² + ½ Σ λ θ² (for CasADi to differentiate); without it, None.
        """
        c, b, w = unpack_theta(theta, self.n_hidden)
        f = None
        if data is not None:
            e = data[1] - rbf_forward(data[0], c, b, w)
            f = 0.5 * ca.sumsqr(e) + 0.5 * ca.sum1(ca.DM(self.lam_diag) * theta**2)
        return f, rbf_forward(x_cons, c, b, w)

    def least_squares_state(self, with_hessian: bool) -> LeastSquaresState:
        """Shared objective, gradient and Hessian pieces for the IPOPT callbacks."""
        return LeastSquaresState(self.residuals, self.lam_diag, with_hessian)

    def reduced_least_squares(self) -> ReducedLeastSquares:
        """Return the reduced problem over p = (C, b) as least squares (Levenberg–Marquardt)."""
        return ReducedLeastSquares(self.x, self.u, self.lam_diag)

    def reduced_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (lbx, ubx) on p = (C, b) of the Levenberg–Marquardt solve.

        The widths keep ``width_bounds``; each centre coordinate is kept within the data's
        range widened by 5 b_max on either side, where a node's output on the data is at
        most exp(−12.5) ≈ 4e-6 of its weight: the bound only stops a node whose outputs
        vanish on the data (the objective is flat along its centre) from drifting away,
        and never binds a node that still shapes the fit.
        """
        lbx, ubx = self.theta_bounds()
        j = self.n_hidden
        reach = 5.0 * self.width_bounds[1]
        lbx, ubx = lbx[: 5 * j].copy(), ubx[: 5 * j].copy()
        lbx[: N_FEATURES * j] = np.tile(self.x.min(axis=0) - reach, j)
        ubx[: N_FEATURES * j] = np.tile(self.x.max(axis=0) + reach, j)
        return lbx, ubx

    def projected_state(self) -> ProjectedState:
        """Shared pieces of the reduced (variable projection) problem over p = (C, b)."""
        return ProjectedState(self.residuals, self.lam_diag)

    def projected_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (lbx, ubx) on p = (C, b), the first 5J entries of θ.

        The widths keep ``width_bounds``; each centre coordinate is kept within the data's
        range widened by that range on either side. In the reduced problem a node whose
        outputs vanish on the data leaves the objective flat along its centre, and without
        a bound a Gauss–Newton step can throw it arbitrarily far (the solve then ends as
        ``Diverging_Iterates``); such a node is useless for the fit anyway.
        """
        lbx, ubx = self.theta_bounds()
        lo, hi = self.x.min(axis=0), self.x.max(axis=0)
        span = np.maximum(hi - lo, self.width_bounds[1])
        j = self.n_hidden
        lbx, ubx = lbx[: 5 * j].copy(), ubx[: 5 * j].copy()
        lbx[: N_FEATURES * j] = np.tile(lo - span, j)
        ubx[: N_FEATURES * j] = np.tile(hi + span, j)
        return lbx, ubx
