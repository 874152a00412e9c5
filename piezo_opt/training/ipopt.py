"""The IPOPT solves of the offline fit: the full-space NLP and the reduced (varpro) problem.

:func:`solve_full_space` is one IPOPT solve of the bounded NLP over all of θ with the output
constraint on a set of samples; :func:`solve_and_refine` adds the samples that violate the
output bounds and re-solves (warm started from a converged solve's multipliers);
:func:`solve_projected` is one IPOPT solve of the reduced problem over p = (C, b), the weights
solved exactly. Each returns a :class:`SolveResult`; ``usable`` names the statuses whose
iterate counts as a usable fit. The methods that use them are in
:mod:`piezo_opt.training.methods`; docs/design.md §7 says why each exists.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np

from piezo_opt.rbf.core import N_FEATURES
from piezo_opt.training.least_squares import (
    LeastSquaresHessian,
    LeastSquaresState,
    Objective,
    ProjectedHessian,
)
from piezo_opt.training.problem import FitProblem, FitSettings

__all__ = [
    "CONVERGED_STATUS",
    "SETTLED_STATUS",
    "VIOLATION_TOL_V",
    "IterateMonitor",
    "SolveResult",
    "solve_and_refine",
    "solve_full_space",
    "solve_projected",
]


#: Largest violation of the output bounds a fit may keep (V).
VIOLATION_TOL_V = 1e-6


#: Status of a reduced solve stopped because its objective settled: it fell by at most
#: ``rel`` relative over the last ``window`` iterations (the method's ``settle`` rule), i.e.
#: the SSE still creeps down, by very little per iteration, along a flat valley.
SETTLED_STATUS = "Objective_Settled"


#: Statuses of a converged solve.
CONVERGED_STATUS = ("Solve_Succeeded", "Solved_To_Acceptable_Level", SETTLED_STATUS)


#: Refinement rounds after the first full-space solve.
_MAX_REFINE_ROUNDS = 3


_WARM_REFINEMENT = True


#: IPOPT options of a refinement round started from the previous solve's multipliers.
_WARM_START_OPTIONS: dict[str, Any] = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_init": 1e-4,
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_slack_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
}


#: IPOPT's acceptable-level stop of the reduced problem: 15 iterations in a row whose
#: objective changes by less than 1e-8 · max(1, |f|) with the scaled optimality error below
#: 1e-2 (``Solved_To_Acceptable_Level``). The flat valleys of the centres and widths
#: otherwise keep it creeping on for hundreds of iterations below the SSE's resolution.
_PROJECTED_ACCEPTABLE: dict[str, Any] = {
    "ipopt.acceptable_tol": 1e-2,
    "ipopt.acceptable_obj_change_tol": 1e-8,
    "ipopt.acceptable_iter": 15,
}


class IterateMonitor(Protocol):
    """What a solve reports its iterates to (the monitor of one fit, made by ``fit_nlp``).

    ``iteration(k, θ, objective, g)`` returns True to stop the solve; ``interrupted`` is set
    on Ctrl-C; ``error`` holds an exception the progress function raised; ``best_theta`` is
    the lowest-objective iterate seen (None before the first).
    """

    interrupted: bool
    error: Exception | None
    best_theta: np.ndarray | None

    def iteration(self, k: int, theta: np.ndarray, objective: float, g: np.ndarray) -> bool:
        """Record iterate ``k``; return True to stop the solve."""
        ...

    def log(self, message: str) -> None:
        """Pass one line to the fit's log."""
        ...

    def forget_iterates(self) -> None:
        """Drop the iterates recorded so far (a continuation moves on to the full set)."""
        ...


@dataclass
class SolveResult:
    """Outcome of one IPOPT solve: θ, status, iterations and the multipliers λ_x, λ_g."""

    theta: np.ndarray
    status: str
    success: bool
    iterations: int
    lam_x: np.ndarray
    lam_g: np.ndarray


class _Progress(ca.Callback):
    """IPOPT iteration callback passing (iteration, θ, objective) to a :class:`IterateMonitor`.

    ``to_theta`` maps the solver's variable to θ (the reduced problem's p = (C, b));
    ``settle`` = (window, rel) also stops the solve once the objective fell by at most
    rel·|f| over the last ``window`` iterations (``settled`` is then True).

    Returns 1 (IPOPT stops with ``User_Requested_Stop``) once the monitor asks to stop.
    """

    def __init__(
        self,
        solver_sizes: dict[str, int],
        monitor: IterateMonitor,
        to_theta: Callable[[np.ndarray], np.ndarray] | None = None,
        settle: tuple[int, float] | None = None,
    ):
        ca.Callback.__init__(self)
        self._monitor = monitor
        self._to_theta = to_theta
        self.k = 0
        #: (window, rel): stop once f fell by at most rel·|f| over ``window`` iterations.
        self.settle = settle
        #: True if the solve was stopped by that rule.
        self.settled = False
        self._f: list[float] = []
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
        theta = np.array(arg[0], dtype=float).ravel()
        if self._to_theta is not None:
            theta = self._to_theta(theta)
        g = np.asarray(arg[2], dtype=float).ravel()
        f = float(arg[1])
        stop = self._monitor.iteration(self.k, theta, f, g)
        self.k += 1
        if self.settle is not None and not stop:
            window, rel = self.settle
            self._f.append(f)
            if len(self._f) > window:
                drop = self._f[-window - 1] - f
                if math.isfinite(drop) and 0 <= drop <= rel * abs(f):
                    self.settled = stop = True
        return [ca.DM(1 if stop else 0)]


def _constraint_subset(x: np.ndarray, u: np.ndarray, m: int) -> np.ndarray:
    """Return at most ``m`` sample indices: feature/target extremes plus an even spread."""
    n = x.shape[0]
    if n <= m:
        return np.arange(n)
    cols = np.column_stack([x, u])
    extremes = np.concatenate([np.argmin(cols, axis=0), np.argmax(cols, axis=0)])
    spread = np.linspace(0, n - 1, max(m - extremes.size, 1)).round().astype(int)
    return np.unique(np.concatenate([extremes, spread]))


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
) -> tuple[dict[str, Any], np.ndarray, LeastSquaresState | None]:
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
        obj = Objective(state)
        keep.append(obj)
        f = obj(theta)
    return {"x": theta, "p": p, "f": f, "g": g}, pv, state


def solve_full_space(
    problem: FitProblem,
    settings: FitSettings,
    cons_idx: np.ndarray,
    theta0: np.ndarray,
    monitor: IterateMonitor,
    warm: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    usable: tuple[str, ...],
) -> SolveResult:
    """One IPOPT solve of ``problem`` with the output constraint on ``cons_idx``.

    ``warm`` = (λ_x, λ_g) of a previous solve (λ_g per row of ``cons_idx``, 0 for new rows)
    starts IPOPT from those multipliers with a small barrier parameter: a refinement round
    then continues from the previous optimum instead of re-centring away from it. Every
    iterate goes to ``monitor``, which may stop the solve (status ``User_Requested_Stop``);
    an exception its progress function raised is raised again here.
    """
    keep: list[Any] = []  # callbacks must outlive the solve
    nlp, pv, state = _nlp(problem, settings.hessian, cons_idx, keep)
    n_p = pv.size
    opts = _ipopt_options(settings, warm is not None)
    if settings.hessian in ("least-squares", "gauss-newton"):
        exact = settings.hessian == "least-squares"
        hess = LeastSquaresHessian(state, problem.x[cons_idx], n_p, exact)
        keep.append(hess)
        opts["hess_lag"] = hess
        if not exact:
            # the watchdog's trial steps jump to objective values 1e4 times larger here
            opts["ipopt.watchdog_shortened_iter_trigger"] = 0
    elif settings.hessian == "limited-memory":
        opts["ipopt.hessian_approximation"] = "limited-memory"
    cb = _Progress({"x": problem.n_theta, "g": cons_idx.size, "p": n_p}, monitor)
    keep.append(cb)
    opts["iteration_callback"] = cb
    solver = ca.nlpsol("rbf_fit", "ipopt", nlp, opts)
    lbx, ubx = problem.theta_bounds()
    lo, hi = problem.output_bounds
    args: dict[str, Any] = {"x0": theta0, "p": pv, "lbx": lbx, "ubx": ubx, "lbg": lo, "ubg": hi}
    if warm is not None:
        args["lam_x0"], args["lam_g0"] = warm
    try:
        sol = solver(**args)
    except KeyboardInterrupt:  # should CasADi pass it on instead of stopping IPOPT
        monitor.interrupted = True
        theta = theta0 if monitor.best_theta is None else monitor.best_theta
        zeros = np.zeros(problem.n_theta), np.zeros(cons_idx.size)
        return SolveResult(theta.copy(), "interrupted", False, cb.k, *zeros)
    if monitor.error is not None:
        raise monitor.error
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    del keep
    return SolveResult(
        theta=np.asarray(sol["x"]).ravel(),
        status=status,
        success=status in usable,
        iterations=int(stats.get("iter_count", 0)),
        lam_x=np.asarray(sol["lam_x"]).ravel(),
        lam_g=np.asarray(sol["lam_g"]).ravel(),
    )


def solve_and_refine(
    problem: FitProblem,
    settings: FitSettings,
    theta: np.ndarray,
    monitor: IterateMonitor,
    *,
    usable: tuple[str, ...],
) -> tuple[SolveResult, int, int]:
    """Solve, add the samples that violate the output bounds, re-solve (a few rounds).

    Returns the last solve, the iterations over all rounds and the constraint samples used.
    """
    cons_idx = _constraint_subset(problem.x, problem.u, int(settings.constraint_samples))
    warm = None
    iterations = 0
    for round_ in range(_MAX_REFINE_ROUNDS + 1):
        res = solve_full_space(problem, settings, cons_idx, theta, monitor, warm, usable=usable)
        theta = res.theta
        iterations += res.iterations
        if not res.success or monitor.interrupted:
            break
        viol = problem.output_violation(theta)
        bad = np.flatnonzero(viol > VIOLATION_TOL_V)
        if bad.size == 0:
            break
        worst = bad[np.argsort(viol[bad])[::-1][: max(50, cons_idx.size // 10)]]
        new_idx = np.union1d(cons_idx, worst)
        warm = None
        if _WARM_REFINEMENT and res.status in CONVERGED_STATUS:
            # only from a converged solve: after an iteration limit the multipliers
            # and a small barrier parameter left constrained samples infeasible
            lam_g_new = np.zeros(new_idx.size)
            lam_g_new[np.searchsorted(new_idx, cons_idx)] = res.lam_g
            warm = (res.lam_x, lam_g_new)
        what = f"{bad.size} of {viol.size} samples violate the output bounds by up to "
        what += f"{viol[bad].max():.2g} V"
        if round_ == _MAX_REFINE_ROUNDS:
            monitor.log(f"after {round_} refinement rounds {what}")
        else:
            monitor.log(
                f"refinement round {round_ + 1}/{_MAX_REFINE_ROUNDS}: {what}; re-solving with "
                f"{new_idx.size} constrained samples ({'warm' if warm else 'cold'} start)"
            )
        cons_idx = new_idx
    return res, iterations, cons_idx.size


def solve_projected(
    problem: FitProblem,
    settings: FitSettings,
    theta0: np.ndarray,
    monitor: IterateMonitor,
    settle: tuple[int, float] = (25, 1e-5),
    *,
    usable: tuple[str, ...],
) -> SolveResult:
    """One IPOPT solve of the reduced problem over p = (C, b), the weights solved exactly.

    Variable projection (see :class:`~piezo_opt.training.least_squares.ProjectedState`): the
    width bounds are the only bounds; the output bounds are checked by the caller. The
    result carries θ = (p, w*(p)); its multipliers are zero (no constraint was imposed).
    ``settle`` = (window, rel): the solve also stops once the objective fell by at most
    rel·|f| over the last ``window`` iterations (status :data:`SETTLED_STATUS`).
    """
    state = problem.projected_state()
    obj = Objective(state)
    hess = ProjectedHessian(state)
    cb = _Progress({"x": state.size, "g": 0, "p": 0}, monitor, to_theta=state.theta, settle=settle)
    opts = _ipopt_options(settings, warm=False)
    opts["hess_lag"] = hess
    opts["iteration_callback"] = cb
    # as for the full-space Gauss–Newton Hessian: the watchdog's trial steps overshoot
    opts["ipopt.watchdog_shortened_iter_trigger"] = 0
    # the width bounds are seldom active: the monotone barrier's first subproblems
    # (μ = 0.1) pull the widths to mid-range for ~100 iterations before μ drops
    opts["ipopt.mu_strategy"] = "adaptive"
    opts.update(_PROJECTED_ACCEPTABLE)
    p = ca.MX.sym("p", state.size)
    solver = ca.nlpsol("rbf_fit_projected", "ipopt", {"x": p, "f": obj(p)}, opts)
    lbx, ubx = problem.projected_bounds()
    p0 = np.clip(theta0[: state.size], lbx, ubx)
    try:
        sol = solver(x0=p0, lbx=lbx, ubx=ubx)
    except KeyboardInterrupt:  # should CasADi pass it on instead of stopping IPOPT
        monitor.interrupted = True
        theta = state.theta(p0) if monitor.best_theta is None else monitor.best_theta
        return SolveResult(theta.copy(), "interrupted", False, cb.k, *_no_multipliers(problem))
    if monitor.error is not None:
        raise monitor.error
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    if cb.settled and not monitor.interrupted:
        status = SETTLED_STATUS
    p_opt = np.asarray(sol["x"]).ravel()
    theta = state.theta(p_opt) if np.all(np.isfinite(p_opt)) else problem.check_theta(theta0)
    del obj, hess, cb
    return SolveResult(
        theta=theta,
        status=status,
        success=status in usable,
        iterations=int(stats.get("iter_count", 0)),
        lam_x=np.zeros(problem.n_theta),
        lam_g=np.zeros(0),
    )


def _no_multipliers(problem: FitProblem) -> tuple[np.ndarray, np.ndarray]:
    """Zero multipliers (λ_x, λ_g) of a solve without constraints."""
    return np.zeros(problem.n_theta), np.zeros(0)
