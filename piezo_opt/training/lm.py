"""Levenberg–Marquardt solve of the reduced offline problem over p = (C, b) (``method='lm'``).

The residual and its exact Jacobian are those of
:class:`~piezo_opt.training.least_squares.ReducedLeastSquares`; docs/design.md §7 says why.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from piezo_opt.training.ipopt import SETTLED_STATUS, IterateMonitor, SolveResult
from piezo_opt.training.problem import FitProblem, FitSettings

__all__ = ["solve_lm"]


#: Levenberg–Marquardt of the reduced problem: the start of the damping μ (relative to the
#: squared scaling D², the largest column norms of the reduced Jacobian seen so far, as in
#: MINPACK), the gain ratio below which a step is rejected, and the μ beyond which the solve
#: stops because no step decreases the objective any more (:data:`SETTLED_STATUS`).
_LM_DAMPING = (1e-3, 1e-4, 1e12)


def solve_lm(
    problem: FitProblem,
    settings: FitSettings,
    theta0: np.ndarray,
    monitor: IterateMonitor,
    settle: tuple[int, float],
    *,
    usable: tuple[str, ...],
) -> SolveResult:
    """One Levenberg–Marquardt solve of the reduced problem over p = (C, b).

    The residual and its exact Jacobian are those of
    :class:`~piezo_opt.training.least_squares.ReducedLeastSquares` (the weights solved exactly
    for each p). Each iteration solves ``(JᵣᵀJᵣ + μ D²) δ = −∇φ`` on the free entries of p
    (those not at a bound with the gradient pushing outwards; the others stay), clips
    p + δ into :meth:`FitProblem.reduced_bounds` and accepts the step if φ fell by at least
    1e-4 of the decrease the Gauss–Newton model predicts. D holds the largest column norms
    of Jᵣ seen so far (MINPACK's scaling: the widths and centres of nodes of very
    different weight get steps of comparable effect); μ shrinks after a good step (by
    max(1/3, 1 − (2ρ − 1)³), ρ the gain ratio) and doubles, then quadruples, … after a
    rejected one (Nielsen). The solve stops once φ fell by at most rel·φ over the last
    ``window`` accepted steps (``settle`` = (window, rel); status :data:`SETTLED_STATUS`),
    when no step decreases φ any more (μ > 1e12, also settled), when the projected gradient
    is below ``settings.tol``·max(1, φ) (``Solve_Succeeded``) or after ``settings.max_iter``
    iterations, rejected steps included (``Maximum_Iterations_Exceeded``). Every iteration
    goes to ``monitor`` (θ = (p, w*), the objective φ), which may stop the solve
    (``User_Requested_Stop``). Deterministic: no randomness, single-threaded BLAS.
    """
    mu0, accept, mu_max = _LM_DAMPING
    ls = problem.reduced_least_squares()
    lbx, ubx = problem.reduced_bounds()
    p = np.clip(theta0[: ls.size], lbx, ubx)
    f = ls.evaluate(p)
    theta = ls.theta()
    grad, m = ls.jacobian()
    scale2 = np.diag(m).copy()
    mu, nu = mu0, 2.0
    window, rel = settle
    accepted = [f]
    status = "Maximum_Iterations_Exceeded"
    empty = np.zeros(0)
    k = 0
    if not (math.isfinite(f) and np.all(np.isfinite(grad))):
        status = "Invalid_Number_Detected"
    elif monitor.iteration(k, theta, f, empty):
        status = "User_Requested_Stop"
    while status == "Maximum_Iterations_Exceeded" and k < settings.max_iter:
        np.maximum(scale2, np.diag(m), out=scale2)
        free = ~(((p <= lbx) & (grad > 0)) | ((p >= ubx) & (grad < 0)))
        if np.max(np.abs(np.where(free, grad, 0.0))) <= settings.tol * max(1.0, f):
            status = "Solve_Succeeded"
            break
        k += 1
        d2 = np.maximum(scale2[free], 1e-12 * max(float(scale2.max()), 1e-300))
        sys_mat = m[np.ix_(free, free)]
        sys_mat[np.diag_indices(d2.size)] += mu * d2
        try:
            step = np.zeros_like(p)
            step[free] = -cho_solve(cho_factor(sys_mat, check_finite=False), grad[free])
        except np.linalg.LinAlgError:
            step = None
        if step is not None and np.all(np.isfinite(step)):
            trial = np.clip(p + step, lbx, ubx)
            s_ = trial - p
            predicted = -(grad @ s_ + 0.5 * s_ @ (m @ s_))
            f_trial = ls.evaluate(trial)
            good = predicted > 0 and math.isfinite(f_trial) and f - f_trial >= accept * predicted
        else:
            good = False
        if good:
            rho = (f - f_trial) / predicted
            p, f = trial, f_trial
            theta = ls.theta()
            grad, m = ls.jacobian()
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            accepted.append(f)
            if len(accepted) > window and accepted[-window - 1] - f <= rel * abs(f):
                status = SETTLED_STATUS
        else:
            mu *= nu
            nu *= 2.0
            if mu > mu_max:
                status = SETTLED_STATUS
        if monitor.iteration(k, theta, f, empty):
            status = "User_Requested_Stop"
    if monitor.error is not None:
        raise monitor.error
    return SolveResult(
        theta=theta,
        status=status,
        success=status in usable,
        iterations=k,
        lam_x=np.zeros(problem.n_theta),
        lam_g=np.zeros(0),
    )
