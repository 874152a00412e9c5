"""Offline training of the RBF network: a bounded NLP solved by IPOPT (paper §II-B).

Problem (scaled features x_k, targets U_k in V, parameters θ = (C, b, w))::

    minimise    ½ Σ_k (U_k − U_n(x_k; θ))²  +  ½ Σ_g λ_g ‖θ_g‖²      (eq. 8, eq. 15's λ)
    subject to  b_min ≤ b_j ≤ b_max                                    (widths)
                u_lo ≤ U_n(x_k; θ) ≤ u_hi   for k in a constraint set   (output, V)

The objective and the constraints are whole-matrix CasADi MX expressions with the data as
parameters (no Python loop over samples). IPOPT receives by default a Gauss–Newton
Hessian ``JᵀJ + diag(λ)`` of the residuals (J the N×6J residual Jacobian, from a compiled
per-sample function, multiplied in numpy), which costs milliseconds per iteration where the
exact Hessian costs about a second at N = 20,000; the exact and limited-memory Hessians stay
available. Constraint curvature is left out of the Gauss–Newton Hessian.

For large N only a subset of samples carries the output constraint (the extremes of every
feature and of the target, plus an even spread, at most ``constraint_samples``); after the
solve every sample is checked and violators are added and the problem re-solved (warm
started), at most three times.

Initialisation: seeded k-means++ centres refined by Lloyd iterations, widths from the
distances to the nearest centres clipped to the bounds, and weights by bounded linear least
squares (given C and b the output is linear in w).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import lsq_linear

from piezo_opt.compiled import ChunkedMap
from piezo_opt.rbf import N_FEATURES, pack_theta, rbf_forward, unpack_theta

__all__ = [
    "FitError",
    "FitReport",
    "fit_nlp",
    "initial_theta",
    "kmeans_plus_plus",
    "residual_jacobian_function",
]

_MAX_REFINE_ROUNDS = 3
_VIOLATION_TOL_V = 1e-6
_MARQUARDT_DAMPING = 1e-4
_CONVERGED_STATUS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: Statuses whose iterate is a usable fit: converged, or stopped by an iteration/time budget.
_USABLE_STATUS = (*_CONVERGED_STATUS, "Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded")


@dataclass(frozen=True)
class FitReport:
    """Outcome of an offline fit.

    Attributes
    ----------
    solver : str
        ``'ipopt'`` or ``'gradient-descent'``.
    status : str
        Solver return status.
    success : bool
        True if the fit is usable: the solver converged (IPOPT ``Solve_Succeeded`` or
        ``Solved_To_Acceptable_Level``) or stopped at its iteration or time budget, and the
        output bounds hold on every training sample.
    converged : bool
        True if the solver met its convergence tolerance.
    iterations : int
        Iterations over all solves.
    sse : float
        Sum of squared errors Σ (U − U_n)² on the training samples (V²).
    rms_v : float
        RMS training error (V).
    max_violation_v : float
        Largest violation of the output bounds over all training samples (V).
    wall_time_s : float
        Wall time of the fit (s).
    n_samples : int
        Training samples.
    n_constraint_samples : int
        Samples carrying an explicit output constraint in the last solve.
    hessian : str
        Hessian used.
    """

    solver: str
    status: str
    success: bool
    converged: bool
    iterations: int
    sse: float
    rms_v: float
    max_violation_v: float
    wall_time_s: float
    n_samples: int
    n_constraint_samples: int
    hessian: str

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        return asdict(self)

    def summary(self) -> str:
        """One human-readable line."""
        return (
            f"{self.solver} ({self.hessian}): {self.status}, {self.iterations} iterations, "
            f"SSE {self.sse:.6g} V², RMS {self.rms_v:.4g} V, max bound violation "
            f"{self.max_violation_v:.2g} V, {self.wall_time_s:.2f} s, {self.n_samples} samples"
        )


class FitError(RuntimeError):
    """The solver failed; ``report`` tells how. The network keeps its previous parameters."""

    def __init__(self, message: str, report: FitReport) -> None:
        super().__init__(f"{message}: {report.summary()}")
        self.report = report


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
    """Hidden-layer outputs h (N×J); ``rbf_forward`` with unit weights per column."""
    return np.column_stack([rbf_forward(x, c, b, np.eye(c.shape[0])[j]) for j in range(len(b))])


def initial_theta(
    x: np.ndarray,
    u: np.ndarray,
    n_hidden: int,
    width_bounds: tuple[float, float],
    rng: np.random.Generator,
    w_max_v: float = 1e3,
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
    b = np.clip(nearest, *width_bounds)
    h = _hidden(x, c, b)
    w = lsq_linear(h, u, bounds=(-w_max_v, w_max_v)).x
    return pack_theta(c, b, w)


# -- the residual Jacobian (Gauss-Newton and gradient descent) -------------------------------
def residual_jacobian_function(n_hidden: int) -> ca.Function:
    """Per-sample residual and its gradient, ``(theta, [x; U]) -> [e, ∂e/∂θ]``.

    ``e = U − U_n(x; θ)`` (V), ``x`` the scaled features; the output has 1 + 6J entries.
    """
    theta = ca.SX.sym("theta", 6 * n_hidden)
    xu = ca.SX.sym("xu", N_FEATURES + 1)
    c, b, w = unpack_theta(theta, n_hidden)
    e = xu[N_FEATURES] - rbf_forward(xu[:N_FEATURES].T, c, b, w)
    return ca.Function(
        f"rbf_residual_jac_{n_hidden}",
        [theta, xu],
        [ca.vertcat(e, ca.jacobian(e, theta).T)],
        ["theta", "xu"],
        ["e_jac"],
    )


class _Residuals:
    """Residuals e (N) and Jacobian (N×6J) of a data set, compiled."""

    def __init__(self, n_hidden: int, x: np.ndarray, u: np.ndarray) -> None:
        self._map = ChunkedMap(residual_jacobian_function(n_hidden))
        self._xu = np.column_stack([x, u])
        self._out = np.empty((x.shape[0], 1 + 6 * n_hidden))

    def __call__(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = self._map(theta, self._xu, self._out)
        return out[:, 0], out[:, 1:]


def output_hessian_function(n_hidden: int) -> tuple[ca.Function, np.ndarray, np.ndarray]:
    """Weighted per-sample Hessian of the network output, ``(theta, [x; ω]) -> ω·∇²U_n``.

    ∇²U_n(x; θ) is block diagonal (node j's C_j, b_j, w_j do not meet other nodes'), so its
    upper triangle has only 21 J structural nonzeros; the function returns them.

    Returns
    -------
    fun : casadi.Function
        The weighted Hessian nonzeros.
    rows, cols : numpy.ndarray of int
        Positions of those nonzeros in the (6J × 6J) upper triangle.
    """
    theta = ca.SX.sym("theta", 6 * n_hidden)
    xw = ca.SX.sym("xw", N_FEATURES + 1)
    c, b, w = unpack_theta(theta, n_hidden)
    un = rbf_forward(xw[:N_FEATURES].T, c, b, w)
    hess = ca.triu(ca.hessian(un, theta)[0])
    rows, cols = hess.sparsity().get_triplet()
    fun = ca.Function(
        f"rbf_output_hessian_{n_hidden}",
        [theta, xw],
        [xw[N_FEATURES] * ca.vertcat(*hess.nonzeros())],
        ["theta", "xw"],
        ["w_hess_nz"],
    )
    return fun, np.asarray(rows), np.asarray(cols)


class _LeastSquaresHessian(ca.Callback):
    """IPOPT Lagrangian Hessian assembled from the least-squares structure (upper triangle).

    ``σ (JᵀJ + diag(λ)) − σ Σ_k e_k ∇²U_n(x_k) + Σ_c λ_g,c ∇²U_n(x_c)`` with J the residual
    Jacobian (N×6J, multiplied in numpy) and the block-diagonal output Hessians summed in a
    compiled map. With ``exact=False`` only the Gauss–Newton part is kept, plus a small
    Marquardt term c·diag(JᵀJ): without it IPOPT's line search takes steps of 1/256 along
    the nearly flat directions of redundant nodes and stalls.
    """

    def __init__(
        self,
        residuals: _Residuals,
        lam_diag: np.ndarray,
        x_train: np.ndarray,
        x_cons: np.ndarray,
        n_p: int,
        exact: bool,
    ):
        ca.Callback.__init__(self)
        self._res = residuals
        self._lam = lam_diag
        self._n = lam_diag.size
        self._exact = exact
        self._x = np.vstack([x_train, x_cons])
        self._n_train = x_train.shape[0]
        self._xw = np.zeros((self._x.shape[0], N_FEATURES + 1))
        self._xw[:, :N_FEATURES] = self._x
        if exact:
            fun, self._rows, self._cols = output_hessian_function(self._n // 6)
            self._second = ChunkedMap(fun, reduce=True)
        self._sizes = (self._n, n_p, 1, x_cons.shape[0])
        self.construct("rbf_least_squares_hessian", {})

    def get_n_in(self) -> int:
        return 4

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ("x", "p", "lam_f", "lam_g")[i]

    def get_name_out(self, i: int) -> str:
        return "hess_gamma_x_x"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes[i], 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.upper(self._n)

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        theta = np.asarray(arg[0]).ravel()
        sigma = float(arg[2])
        e, jac = self._res(theta)
        jtj = jac.T @ jac
        if self._exact:
            h = sigma * (jtj + np.diag(self._lam))
            self._xw[: self._n_train, N_FEATURES] = -sigma * e
            self._xw[self._n_train :, N_FEATURES] = np.asarray(arg[3]).ravel()
            h[self._rows, self._cols] += self._second(theta, self._xw)
        else:
            h = sigma * (jtj + np.diag(self._lam + _MARQUARDT_DAMPING * np.diag(jtj)))
        return [ca.DM(ca.triu(ca.DM(h)))]


class _Progress(ca.Callback):
    """IPOPT iteration callback forwarding (iteration, objective) to a Python function."""

    def __init__(self, solver_sizes: dict[str, int], fn: Callable[[int, float], None]):
        ca.Callback.__init__(self)
        self._fn = fn
        self._k = 0
        self._names = ca.nlpsol_out()
        self._sizes = solver_sizes
        self.construct("rbf_fit_progress", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = ca.nlpsol_out(i)
        size = {"f": 1, "x": "x", "lam_x": "x", "g": "g", "lam_g": "g", "p": "p", "lam_p": "p"}[n]
        size = size if isinstance(size, int) else self._sizes[size]
        return ca.Sparsity.dense(size, 1)

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        self._fn(self._k, float(arg[1]))
        self._k += 1
        return [ca.DM(0)]


def _constraint_subset(x: np.ndarray, u: np.ndarray, m: int) -> np.ndarray:
    """Return at most ``m`` sample indices: feature/target extremes plus an even spread."""
    n = x.shape[0]
    if n <= m:
        return np.arange(n)
    cols = np.column_stack([x, u])
    extremes = np.concatenate([np.argmin(cols, axis=0), np.argmax(cols, axis=0)])
    spread = np.linspace(0, n - 1, max(m - extremes.size, 1)).round().astype(int)
    return np.unique(np.concatenate([extremes, spread]))


def _solve(
    net: Any,
    x: np.ndarray,
    u: np.ndarray,
    cons_idx: np.ndarray,
    theta0: np.ndarray,
    residuals: _Residuals,
    progress: Callable[[int, float], None] | None,
) -> tuple[np.ndarray, str, bool, int]:
    """One IPOPT solve; returns (θ, status, success, iterations)."""
    j = net.n_hidden
    n, m = x.shape[0], cons_idx.size
    n_th = 6 * j
    theta = ca.MX.sym("theta", n_th)
    n_p = N_FEATURES * n + n + N_FEATURES * m
    p = ca.MX.sym("p", n_p)
    xs = ca.reshape(p[: N_FEATURES * n], n, N_FEATURES)
    us = p[N_FEATURES * n : N_FEATURES * n + n]
    xc = ca.reshape(p[N_FEATURES * n + n :], m, N_FEATURES)
    c, b, w = unpack_theta(theta, j)
    lam = net.lambdas
    lam_diag = np.concatenate([np.full(4 * j, lam[0]), np.full(j, lam[1]), np.full(j, lam[2])])
    e = us - rbf_forward(xs, c, b, w)
    f = 0.5 * ca.sumsqr(e) + 0.5 * ca.sum1(ca.DM(lam_diag) * theta**2)
    g = rbf_forward(xc, c, b, w)
    opts: dict[str, Any] = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": int(net.max_iter),
        "ipopt.tol": float(net.tol),
        "ipopt.acceptable_tol": max(1e-6, 100 * float(net.tol)),
        # the output bounds must hold to 1e-6 V on every sample, not IPOPT's default 1e-4
        "ipopt.constr_viol_tol": 1e-8,
        "ipopt.bound_relax_factor": 0.0,
    }
    hess = None
    if net.hessian in ("least-squares", "gauss-newton"):
        exact = net.hessian == "least-squares"
        hess = _LeastSquaresHessian(residuals, lam_diag, x, x[cons_idx], n_p, exact)
        opts["hess_lag"] = hess
        if not exact:
            # the watchdog's trial steps jump to objective values 1e4 times larger here
            opts["ipopt.watchdog_shortened_iter_trigger"] = 0
    elif net.hessian == "limited-memory":
        opts["ipopt.hessian_approximation"] = "limited-memory"
    cb = None
    if progress is not None:
        cb = _Progress({"x": n_th, "g": m, "p": n_p}, progress)
        opts["iteration_callback"] = cb
    solver = ca.nlpsol("rbf_fit", "ipopt", {"x": theta, "p": p, "f": f, "g": g}, opts)
    b_min, b_max = net.width_bounds
    lbx = np.full(n_th, -np.inf)
    ubx = np.full(n_th, np.inf)
    lbx[4 * j : 5 * j], ubx[4 * j : 5 * j] = b_min, b_max
    pv = np.concatenate([x.ravel(order="F"), u, x[cons_idx].ravel(order="F")])
    lo, hi = net.output_bounds
    sol = solver(x0=theta0, p=pv, lbx=lbx, ubx=ubx, lbg=lo, ubg=hi)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    success = status in _USABLE_STATUS
    del hess, cb  # keep the callbacks alive until the solve is over
    return np.asarray(sol["x"]).ravel(), status, success, int(stats.get("iter_count", 0))


def fit_nlp(
    net: Any,
    x: np.ndarray,
    u: np.ndarray,
    *,
    theta0: np.ndarray | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[np.ndarray, FitReport]:
    """Fit θ by IPOPT on scaled features ``x`` and targets ``u`` (V).

    Parameters
    ----------
    net : RBFNetwork
        Supplies the hyper-parameters (nodes, bounds, λ, Hessian, tolerances, seed, starts).
    x : numpy.ndarray, shape (N, 4)
        Scaled features.
    u : numpy.ndarray, shape (N,)
        Targets (V).
    theta0 : numpy.ndarray, optional
        Starting θ (warm start, one start); default the seeded initialisation of
        :func:`initial_theta`, ``net.n_starts`` times.
    progress : callable, optional
        ``progress(iteration, objective)`` called every IPOPT iteration.

    Returns
    -------
    theta : numpy.ndarray
        Fitted θ.
    report : FitReport
        Solver outcome.

    Raises
    ------
    FitError
        If IPOPT fails or the output bounds are still violated after refinement.
    """
    t0 = time.perf_counter()
    residuals = _Residuals(net.n_hidden, x, u)
    lo, hi = net.output_bounds
    best: tuple[float, np.ndarray, str, bool, int, int] | None = None
    total_iter = 0
    n_starts = 1 if theta0 is not None else max(1, int(net.n_starts))
    for start in range(n_starts):
        if theta0 is not None:
            theta = np.array(theta0, dtype=float)
            if theta.shape != (6 * net.n_hidden,) or not np.all(np.isfinite(theta)):
                raise ValueError(f"theta0 must be {6 * net.n_hidden} finite values")
        else:
            rng = np.random.default_rng([int(net.seed), start])
            theta = initial_theta(x, u, net.n_hidden, tuple(net.width_bounds), rng)
        cons_idx = _constraint_subset(x, u, int(net.constraint_samples))
        for _round in range(_MAX_REFINE_ROUNDS + 1):
            theta, status, success, iters = _solve(net, x, u, cons_idx, theta, residuals, progress)
            total_iter += iters
            if not success:
                break
            un = u - residuals(theta)[0]
            viol = np.maximum(lo - un, un - hi)
            bad = np.flatnonzero(viol > _VIOLATION_TOL_V)
            if bad.size == 0:
                break
            worst = bad[np.argsort(viol[bad])[::-1][: max(50, cons_idx.size // 10)]]
            cons_idx = np.union1d(cons_idx, worst)
        e = residuals(theta)[0]
        sse = float(e @ e)
        if best is None or (success and (not best[3] or sse < best[0])):
            best = (sse, theta, status, success, total_iter, cons_idx.size)
    sse, theta, status, success, _, n_cons = best
    un = u - residuals(theta)[0]
    max_viol = float(max(0.0, np.max(lo - un), np.max(un - hi)))
    report = FitReport(
        solver="ipopt",
        status=status,
        success=success and max_viol <= _VIOLATION_TOL_V,
        converged=status in _CONVERGED_STATUS,
        iterations=total_iter,
        sse=sse,
        rms_v=math.sqrt(sse / x.shape[0]),
        max_violation_v=max_viol,
        wall_time_s=time.perf_counter() - t0,
        n_samples=int(x.shape[0]),
        n_constraint_samples=int(n_cons),
        hessian=str(net.hessian),
    )
    if not success:
        raise FitError("IPOPT failed", report)
    if max_viol > _VIOLATION_TOL_V:
        raise FitError("output bounds still violated after refinement", report)
    return theta, report
