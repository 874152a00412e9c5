"""Offline training of the RBF network: the IPOPT solve of the bounded NLP (paper §II-B).

The problem (objective, width bounds, output bounds on a constraint set) is described in
:mod:`piezo_opt.training.problem`; this module solves it.

Evaluation. With the 'least-squares' (default), 'gauss-newton' and 'limited-memory'
Hessians, IPOPT sees the objective through Python callbacks backed by compiled per-sample
functions (C, cached on disk, mapped over chunks of 500 samples and written straight into
numpy arrays): a trial point costs one pass giving the node exponents (exponentiated in
numpy, whose vectorised ``exp`` is ~10× faster than the scalar one in the generated code)
and e; an accepted point one more pass giving J = ∂e/∂θ (N×6J), Jᵀe and Σ_k e_k ∇²e_k
(the block-diagonal second-order term, from hand-written derivatives of eqs. 3 and 7), which
the gradient and the Hessian callbacks share. The 'least-squares' Hessian is then the exact
Lagrangian Hessian σ (JᵀJ + Σ e ∇²e + diag λ) + Σ_c λ_g,c ∇²U_n(x_c), JᵀJ by one BLAS
``syrk``; 'gauss-newton' keeps σ (JᵀJ + diag λ) plus a small Marquardt term. The
constraints stay a small MX expression of the constraint samples, so building the solver
takes ~0.05 s and a refinement round simply builds a new one. 'exact' keeps the
whole-matrix MX objective with the data as parameters and lets CasADi differentiate it
(about a second per iteration at N = 20,000). The fit runs OpenBLAS (numpy's, scipy's and
the one under CasADi's MUMPS) single-threaded and restores the thread counts afterwards.

For large N only a subset of samples carries the output constraint (the extremes of every
feature and of the target, plus an even spread, at most ``constraint_samples``); after the
solve every sample is checked and violators are added and the problem re-solved, at most
three times. A round that follows a converged solve is warm started from θ and that solve's
multipliers (new rows at 0) with a small barrier parameter; after an iteration limit the
round restarts cold from θ (warm starts from unconverged multipliers can leave constrained
samples infeasible). A cold round after a converged one would re-centre the iterate and
need many more iterations.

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

from piezo_opt.blas import single_threaded_blas
from piezo_opt.rbf.core import N_FEATURES
from piezo_opt.training.init import initial_theta
from piezo_opt.training.problem import (
    FitProblem,
    FitSettings,
    _LeastSquaresHessian,
    _LeastSquaresState,
    _Objective,
)

__all__ = [
    "FitError",
    "FitReport",
    "fit_nlp",
]


_MAX_REFINE_ROUNDS = 3


_WARM_REFINEMENT = True


_VIOLATION_TOL_V = 1e-6


#: IPOPT options of a refinement round started from the previous solve's multipliers.
_WARM_START_OPTIONS: dict[str, Any] = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_init": 1e-4,
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_slack_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
}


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


@dataclass
class _SolveResult:
    """Outcome of one IPOPT solve: θ, status, iterations and the multipliers λ_x, λ_g."""

    theta: np.ndarray
    status: str
    success: bool
    iterations: int
    lam_x: np.ndarray
    lam_g: np.ndarray


def _ipopt_options(settings: FitSettings, warm: bool) -> dict[str, Any]:
    """IPOPT options of a solve (``warm``: started from a previous solve's multipliers)."""
    opts: dict[str, Any] = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": int(settings.max_iter),
        "ipopt.tol": float(settings.tol),
        "ipopt.acceptable_tol": max(1e-6, 100 * float(settings.tol)),
        # the output bounds must hold to 1e-6 V on every sample, not IPOPT's default 1e-4
        "ipopt.constr_viol_tol": 1e-8,
        "ipopt.bound_relax_factor": 0.0,
    }
    if warm:
        opts.update(_WARM_START_OPTIONS)
    return opts


def _nlp(
    problem: FitProblem, hessian: str, cons_idx: np.ndarray, keep: list[Any]
) -> tuple[dict[str, Any], np.ndarray, _LeastSquaresState | None]:
    """Build the NLP as CasADi expressions, its parameter values and the shared state.

    With the 'exact' Hessian the objective is the whole-matrix MX expression (data as
    parameters, CasADi differentiates it); otherwise it is a callback on the compiled
    per-sample terms and only the constraint samples are parameters. Callbacks that must
    outlive the solve are appended to ``keep``.
    """
    x, u = problem.x, problem.u
    n, m = x.shape[0], cons_idx.size
    theta = ca.MX.sym("theta", problem.n_theta)
    state = None
    if hessian == "exact":
        n_p = N_FEATURES * n + n + N_FEATURES * m
        p = ca.MX.sym("p", n_p)
        data = (
            ca.reshape(p[: N_FEATURES * n], n, N_FEATURES),
            p[N_FEATURES * n : N_FEATURES * n + n],
        )
        pv = np.concatenate([x.ravel(order="F"), u, x[cons_idx].ravel(order="F")])
    else:
        n_p = N_FEATURES * m
        p = ca.MX.sym("p", n_p)
        data = None
        pv = x[cons_idx].ravel(order="F")
    xc = ca.reshape(p[n_p - N_FEATURES * m :], m, N_FEATURES)
    f, g = problem.symbolic(theta, xc, data)
    if f is None:
        state = problem.least_squares_state(hessian == "least-squares")
        obj = _Objective(state)
        keep.append(obj)
        f = obj(theta)
    return {"x": theta, "p": p, "f": f, "g": g}, pv, state


def _solve(
    problem: FitProblem,
    settings: FitSettings,
    cons_idx: np.ndarray,
    theta0: np.ndarray,
    progress: Callable[[int, float], None] | None,
    warm: tuple[np.ndarray, np.ndarray] | None = None,
) -> _SolveResult:
    """One IPOPT solve of ``problem`` with the output constraint on ``cons_idx``.

    ``warm`` = (λ_x, λ_g) of a previous solve (λ_g per row of ``cons_idx``, 0 for new rows)
    starts IPOPT from those multipliers with a small barrier parameter: a refinement round
    then continues from the previous optimum instead of re-centring away from it.
    """
    keep: list[Any] = []  # callbacks must outlive the solve
    nlp, pv, state = _nlp(problem, settings.hessian, cons_idx, keep)
    n_p = pv.size
    opts = _ipopt_options(settings, warm is not None)
    if settings.hessian in ("least-squares", "gauss-newton"):
        exact = settings.hessian == "least-squares"
        hess = _LeastSquaresHessian(state, problem.x[cons_idx], n_p, exact)
        keep.append(hess)
        opts["hess_lag"] = hess
        if not exact:
            # the watchdog's trial steps jump to objective values 1e4 times larger here
            opts["ipopt.watchdog_shortened_iter_trigger"] = 0
    elif settings.hessian == "limited-memory":
        opts["ipopt.hessian_approximation"] = "limited-memory"
    if progress is not None:
        cb = _Progress({"x": problem.n_theta, "g": cons_idx.size, "p": n_p}, progress)
        keep.append(cb)
        opts["iteration_callback"] = cb
    solver = ca.nlpsol("rbf_fit", "ipopt", nlp, opts)
    lbx, ubx = problem.theta_bounds()
    lo, hi = problem.output_bounds
    args: dict[str, Any] = {"x0": theta0, "p": pv, "lbx": lbx, "ubx": ubx, "lbg": lo, "ubg": hi}
    if warm is not None:
        args["lam_x0"], args["lam_g0"] = warm
    sol = solver(**args)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    del keep
    return _SolveResult(
        theta=np.asarray(sol["x"]).ravel(),
        status=status,
        success=status in _USABLE_STATUS,
        iterations=int(stats.get("iter_count", 0)),
        lam_x=np.asarray(sol["lam_x"]).ravel(),
        lam_g=np.asarray(sol["lam_g"]).ravel(),
    )


def fit_nlp(
    settings: FitSettings,
    x: np.ndarray,
    u: np.ndarray,
    *,
    theta0: np.ndarray | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[np.ndarray, FitReport]:
    """Fit θ by IPOPT on scaled features ``x`` and targets ``u`` (V).

    Parameters
    ----------
    settings : FitSettings
        Nodes, bounds, λ, Hessian, tolerances, seed and starts.
    x : numpy.ndarray, shape (N, 4)
        Scaled features.
    u : numpy.ndarray, shape (N,)
        Targets (V).
    theta0 : numpy.ndarray, optional
        Starting θ (warm start, one start); default the seeded initialisation of
        :func:`initial_theta`, ``settings.n_starts`` times.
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
    with single_threaded_blas():
        return _fit_nlp(settings, FitProblem(x, u, settings), theta0, progress, t0)


def _start(
    problem: FitProblem, settings: FitSettings, theta0: np.ndarray | None, start: int
) -> np.ndarray:
    """θ of one start: the given warm start, or the seeded initialisation number ``start``."""
    if theta0 is not None:
        return problem.check_theta(theta0)
    rng = np.random.default_rng([int(settings.seed), start])
    return initial_theta(problem.x, problem.u, problem.n_hidden, settings.width_bounds, rng)


def _solve_and_refine(
    problem: FitProblem,
    settings: FitSettings,
    theta: np.ndarray,
    progress: Callable[[int, float], None] | None,
) -> tuple[_SolveResult, int, int]:
    """Solve, add the samples that violate the output bounds, re-solve (a few rounds).

    Returns the last solve, the iterations over all rounds and the constraint samples used.
    """
    cons_idx = _constraint_subset(problem.x, problem.u, int(settings.constraint_samples))
    warm = None
    iterations = 0
    for _round in range(_MAX_REFINE_ROUNDS + 1):
        res = _solve(problem, settings, cons_idx, theta, progress, warm)
        theta = res.theta
        iterations += res.iterations
        if not res.success:
            break
        viol = problem.output_violation(theta)
        bad = np.flatnonzero(viol > _VIOLATION_TOL_V)
        if bad.size == 0:
            break
        worst = bad[np.argsort(viol[bad])[::-1][: max(50, cons_idx.size // 10)]]
        new_idx = np.union1d(cons_idx, worst)
        warm = None
        if _WARM_REFINEMENT and res.status in _CONVERGED_STATUS:
            # only from a converged solve: after an iteration limit the multipliers
            # and a small barrier parameter left constrained samples infeasible
            lam_g_new = np.zeros(new_idx.size)
            lam_g_new[np.searchsorted(new_idx, cons_idx)] = res.lam_g
            warm = (res.lam_x, lam_g_new)
        cons_idx = new_idx
    return res, iterations, cons_idx.size


def _fit_nlp(
    settings: FitSettings,
    problem: FitProblem,
    theta0: np.ndarray | None,
    progress: Callable[[int, float], None] | None,
    t0: float,
) -> tuple[np.ndarray, FitReport]:
    """Body of :func:`fit_nlp`: the best of the starts (``t0``: its start, s)."""
    best: tuple[float, _SolveResult, int, int] | None = None
    total_iter = 0
    n_starts = 1 if theta0 is not None else max(1, int(settings.n_starts))
    for start in range(n_starts):
        theta = _start(problem, settings, theta0, start)
        res, iterations, n_cons = _solve_and_refine(problem, settings, theta, progress)
        total_iter += iterations
        sse = problem.sse(res.theta)
        if best is None or (res.success and (not best[1].success or sse < best[0])):
            best = (sse, res, total_iter, n_cons)
    sse, res, _, n_cons = best
    max_viol = problem.max_violation(res.theta)
    report = FitReport(
        solver="ipopt",
        status=res.status,
        success=res.success and max_viol <= _VIOLATION_TOL_V,
        converged=res.status in _CONVERGED_STATUS,
        iterations=total_iter,
        sse=sse,
        rms_v=math.sqrt(sse / problem.x.shape[0]),
        max_violation_v=max_viol,
        wall_time_s=time.perf_counter() - t0,
        n_samples=int(problem.x.shape[0]),
        n_constraint_samples=int(n_cons),
        hessian=str(settings.hessian),
    )
    if not res.success:
        raise FitError("IPOPT failed", report)
    if max_viol > _VIOLATION_TOL_V:
        raise FitError("output bounds still violated after refinement", report)
    return res.theta, report
