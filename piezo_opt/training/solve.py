"""Offline training of the RBF network: the solve of the bounded NLP (paper §II-B).

The problem (objective, width bounds, output bounds on a constraint set) is described in
:mod:`piezo_opt.training.problem`; this module solves it by the strategy of
``FitSettings.method`` (:mod:`piezo_opt.training.methods`: the IPOPT solves in
:mod:`~piezo_opt.training.ipopt`, Levenberg–Marquardt in :mod:`~piezo_opt.training.lm`).

Methods. 'full' (default): the full-space NLP over all of θ, as described below.
'varpro' (variable projection, opt-in): the output is linear in the weights, so
for given centres and widths p = (C, b) the weights are solved exactly (ridge least squares,
w*(p)) and IPOPT solves the reduced NLP min_p f(p, w*(p)) with the width bounds, using the
Hessian of the reduced problem (the Schur complement of the full-space Hessian where that is
positive definite, else of its Gauss–Newton part JᵀJ + diag λ) with a
Levenberg–Marquardt-adapted damping, IPOPT's adaptive barrier update, and a stop once the
objective has settled (status ``Objective_Settled``, see :data:`SETTLED_STATUS`). The
centres are bounded to the data's range widened by it on either side. With more than
2 × ``continuation_samples`` samples the reduced problem is first solved on a seeded random
subset of that size and the full set is solved from its result; the initialisation then
runs on that subset too. The initial widths are the neighbour distances times the factor of
a small grid whose linear least-squares fit is best. If the result violates the output
bounds on some sample (the reduced problem has no output constraint), or IPOPT failed, the
full-space NLP below follows from its θ (``FitReport.method == 'varpro+full'``); a fit
whose bounds hold is a KKT point of the full NLP with inactive output constraints (unless
a centre sits on its bound).
'lm' (opt-in): the same reduced problem as a least-squares problem in p, solved by
Levenberg–Marquardt (:func:`~piezo_opt.training.lm.solve_lm`) with the exact Jacobian of the
reduced residual (Golub–Pereyra,
:class:`~piezo_opt.training.least_squares.ReducedLeastSquares`), MINPACK's column
scaling, the width bounds kept by fixing the entries at a bound and clipping the step, and
the centres bounded far out (5 b_max beyond the data). It uses the same initialisation,
continuation (with a subset of at least 100 samples per node) and full-space fallback
(``'lm+full'``) as 'varpro'. On the default training set it reaches a lower SSE than the
full-space solve in seconds (docs/design.md §7).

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

Feasibility step. If the bounds are still violated after the last round (or IPOPT failed,
or the fit was interrupted: then from each of the iterates with the lowest objective, the
lowest objective feasible on the constraint samples, and the last, keeping the lowest final
objective), the centres and widths are kept and the weights re-solved: with C and b fixed
the output is linear in w, U_n = H w with H the N×J node outputs, so
``min ½‖H w − U‖² + ½ λ_w ‖w‖²  s.t.  lo ≤ H w ≤ hi`` (V) on every sample is a convex QP
of J variables. It is solved exactly (dual
active set, DAQP) on a growing set of rows: the samples violating the bounds are added, worst
first, until none is left. It is feasible whenever some w is (always when lo ≤ 0 ≤ hi, by
w = 0); otherwise the fit raises :class:`FitError` naming the bounds. Fits whose bounds hold
after refinement do not take this step.

Ctrl-C. While a fit runs (main thread, default SIGINT handler), SIGINT only sets a flag; the
IPOPT iteration callback then stops the solve (a KeyboardInterrupt raised inside a CasADi
callback is swallowed and the solve ends as ``User_Requested_Stop``, so it cannot be relied
on to propagate). The fit then makes the best iterate feasible and raises
:class:`FitInterrupted` carrying it; a second Ctrl-C interrupts at once.

Initialisation: seeded k-means++ centres refined by Lloyd iterations, widths from the
distances to the nearest centres clipped to the bounds, and weights by bounded linear least
squares (given C and b the output is linear in w).
"""

from __future__ import annotations

import contextlib
import functools
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.blas import single_threaded_blas
from piezo_opt.rbf.core import theta_slices
from piezo_opt.training.init import initial_theta
from piezo_opt.training.ipopt import (
    CONVERGED_STATUS,
    SETTLED_STATUS,
    VIOLATION_TOL_V,
    SolveResult,
)
from piezo_opt.training.methods import solve_method
from piezo_opt.training.problem import FitProblem, FitSettings

__all__ = [
    "SETTLED_STATUS",
    "FitError",
    "FitInterrupted",
    "FitReport",
    "fit_nlp",
]


#: ``FitReport.hessian`` of a variable projection fit.
REDUCED_HESSIAN = "reduced"


#: ``FitReport.solver`` and ``FitReport.hessian`` of a Levenberg–Marquardt fit
#: (``method='lm'``): the Gauss–Newton matrix of the reduced problem, damped.
LM_SOLVER = "levenberg-marquardt"
LM_HESSIAN = "reduced-gauss-newton"


#: Largest number of violating samples added to the weights QP per round (at least 4 J).
_QP_ROWS_PER_ROUND = 200


_QP_MAX_ROUNDS = 100


#: Exact dense QP solvers of the feasibility step, tried in this order.
_QP_SOLVERS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("daqp", {"daqp": {"primal_tol": 1e-12, "dual_tol": 1e-12}, "error_on_fail": False}),
    ("highs", {"highs": {"output_flag": False}, "error_on_fail": False}),
)


#: Statuses whose iterate is a usable fit: converged, or stopped by an iteration/time budget
#: (passed to the solve method; a test narrows it to make every solve fail).
_USABLE_STATUS = (*CONVERGED_STATUS, "Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded")


@dataclass(frozen=True)
class FitReport:
    """Outcome of an offline fit.

    Attributes
    ----------
    solver : str
        ``'ipopt'``, ``'levenberg-marquardt'`` (``method='lm'`` without the full-space
        fallback) or ``'gradient-descent'``.
    status : str
        Solver return status of the solve the model comes from (IPOPT's, or the same names
        for Levenberg–Marquardt), ``'Objective_Settled'`` (variable projection stopped
        because its objective fell by at most 1e-5 relative over the last 25 iterations,
        1e-4 over 25 steps with ``method='lm'``; counted as converged), or
        ``'interrupted'`` (Ctrl-C; see :class:`FitInterrupted`).
    success : bool
        True if the model is usable: the output bounds hold on every training sample (to
        1e-6 V, after the feasibility step if one was taken) and the fit was not
        interrupted. The solver may have converged (IPOPT ``Solve_Succeeded`` or
        ``Solved_To_Acceptable_Level``), stopped at its iteration or time budget, or failed
        with a usable iterate (``status`` tells which).
    converged : bool
        True if the solver met its convergence tolerance (or acceptable level), or the
        variable projection's objective settled.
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
        Hessian used: the ``hessian`` setting, ``'reduced'`` for ``method='varpro'``
        (the reduced problem's exact Hessian where positive definite, else Gauss–Newton),
        or ``'reduced-gauss-newton'`` for ``method='lm'`` (JᵣᵀJᵣ of its exact Jacobian).
    feasibility_step : str or None
        ``'weights-qp'`` if the weights were re-solved as a QP with the output bounds on
        every sample (centres and widths fixed), because the bounds were still violated
        after refinement, IPOPT failed or the fit was interrupted; None if not needed.
    violation_before_step_v : float or None
        Largest violation of the output bounds before the feasibility step (V); None
        without one.
    method : str
        How θ was solved: ``'varpro'`` (IPOPT over the centres and widths, the weights
        solved exactly; the output bounds held without a constraint), ``'lm'`` (the same
        by Levenberg–Marquardt), ``'varpro+full'`` or ``'lm+full'`` (then the full-space
        NLP with the output constraints, from that iterate) or ``'full'`` (the full-space
        NLP only).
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
    feasibility_step: str | None = None
    violation_before_step_v: float | None = None
    method: str = "full"

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        return asdict(self)

    def summary(self) -> str:
        """One human-readable line."""
        step = ""
        if self.feasibility_step is not None:
            step = (
                f", feasibility step {self.feasibility_step} (bound violation "
                f"{self.violation_before_step_v:.2g} V before)"
            )
        how = {"full": self.hessian, "varpro": "varpro", "lm": "reduced problem"}.get(
            self.method, f"{self.method}, {self.hessian}"
        )
        return (
            f"{self.solver} ({how}): {self.status}, {self.iterations} iterations, "
            f"SSE {self.sse:.6g} V², RMS {self.rms_v:.4g} V, max bound violation "
            f"{self.max_violation_v:.2g} V{step}, {self.wall_time_s:.2f} s, "
            f"{self.n_samples} samples"
        )


class FitError(RuntimeError):
    """The fit gave no usable model; ``report`` tells why. The network keeps its parameters.

    Raised when IPOPT failed before any iterate, or no weights satisfy the output bounds on
    every sample with the fitted centres and widths (possible only if 0 V is outside them).
    """

    def __init__(self, message: str, report: FitReport) -> None:
        super().__init__(f"{message}: {report.summary()}")
        self.report = report


class FitInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped the fit; the best iterate so far, made feasible, is kept.

    A :class:`KeyboardInterrupt`, so loops over fits stop as on any Ctrl-C.

    Attributes
    ----------
    theta : numpy.ndarray
        θ of the kept model; its outputs satisfy the output bounds on every training sample
        (to 1e-6 V).
    report : FitReport
        Its report (``status='interrupted'``, ``success=False``).
    network : RBFNetwork or None
        The network holding that model (set by :meth:`RBFNetwork.fit`; None from
        :func:`fit_nlp`).
    """

    def __init__(self, theta: np.ndarray, report: FitReport) -> None:
        super().__init__(f"fit interrupted; kept the best iterate: {report.summary()}")
        self.theta = theta
        self.report = report
        self.network: Any = None


class _FitMonitor:
    """What the solves of one fit share: progress, log, best iterate and the interrupt flag.

    ``progress(iteration, objective)`` (objective in V²) is called every IPOPT iteration and
    ``log(message)`` on every refinement round and feasibility step. A KeyboardInterrupt
    raised by ``progress``, or SIGINT while :func:`_sigint_sets_flag` is active, sets
    ``interrupted``; another exception from ``progress`` is kept in ``error``. Either stops
    the running solve at its next iteration.
    """

    def __init__(
        self,
        progress: Callable[[int, float], None] | None,
        log: Callable[[str], None] | None,
        output_bounds: tuple[float, float],
    ) -> None:
        self._progress = progress
        self._log = log
        self._bounds = output_bounds
        self.best_f = self._best_feasible_f = math.inf
        self.best_theta: np.ndarray | None = None
        self._best_feasible: np.ndarray | None = None
        self._last: np.ndarray | None = None
        self.interrupted = False
        self.error: Exception | None = None

    def candidates(self) -> list[np.ndarray]:
        """Return the iterates worth keeping: lowest objective, lowest feasible one, last.

        "Feasible": the output bounds hold (to 1e-6 V) on that solve's constraint samples.
        """
        out: list[np.ndarray] = []
        for theta in (self.best_theta, self._best_feasible, self._last):
            if theta is not None and not any(theta is t for t in out):
                out.append(theta)
        return out

    def forget_iterates(self) -> None:
        """Drop the iterates recorded so far (those of a solve on other data)."""
        self.best_f = self._best_feasible_f = math.inf
        self.best_theta = self._best_feasible = self._last = None

    def log(self, message: str) -> None:
        """Pass one message to ``log``."""
        if self._log is not None:
            self._log(message)

    def iteration(self, k: int, theta: np.ndarray, objective: float, g: np.ndarray) -> bool:
        """Record IPOPT iterate ``k``; return True to stop the solve.

        ``objective`` in V², ``g`` the outputs on the constraint samples (V).
        """
        if math.isfinite(objective) and np.all(np.isfinite(theta)):
            self._last = theta
            if objective < self.best_f:
                self.best_f, self.best_theta = objective, theta
            lo, hi = self._bounds
            tol = VIOLATION_TOL_V
            feasible = g.size == 0 or (g.min() >= lo - tol and g.max() <= hi + tol)
            if feasible and objective < self._best_feasible_f:
                self._best_feasible_f, self._best_feasible = objective, theta
        if self._progress is not None and not self.interrupted and self.error is None:
            try:
                self._progress(k, objective)
            except KeyboardInterrupt:
                self.interrupted = True
            except Exception as exc:  # re-raised after the solve
                self.error = exc
        return self.interrupted or self.error is not None


@contextlib.contextmanager
def _sigint_sets_flag(monitor: _FitMonitor) -> Iterator[None]:
    """Turn the first SIGINT (Ctrl-C) into ``monitor.interrupted``; a second one raises.

    Only in the main thread and over Python's default handler; elsewhere a no-op.
    """
    default = signal.default_int_handler
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not default
    ):
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        monitor.interrupted = True
        monitor.log("interrupted (Ctrl-C): stopping IPOPT; Ctrl-C again to abort at once")
        signal.signal(signal.SIGINT, default)

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, default)


def fit_nlp(
    settings: FitSettings,
    x: np.ndarray,
    u: np.ndarray,
    *,
    theta0: np.ndarray | None = None,
    progress: Callable[[int, float], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[np.ndarray, FitReport]:
    """Fit θ by IPOPT on scaled features ``x`` and targets ``u`` (V), within the output bounds.

    The returned model satisfies the output bounds on every training sample (to 1e-6 V):
    samples that violate them after a solve join the constraint set and the problem is
    re-solved (at most three rounds); if they are still violated, or IPOPT failed after at
    least one iterate, the weights are re-solved as a QP with the bounds on every sample
    (the feasibility step, recorded in the report; after a failure from the best of the
    iterates seen, see the module notes). On Ctrl-C, or a KeyboardInterrupt raised by
    ``progress``, IPOPT stops at its next iteration and :class:`FitInterrupted` is raised
    carrying the best iterate made feasible the same way.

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
        ``progress(iteration, objective)`` called every IPOPT iteration (objective
        ½ SSE + ½ λ‖θ‖² in V²; the iteration count restarts with each solve).
    log : callable, optional
        ``log(message)`` called with one line per refinement round, feasibility step and
        interrupt.

    Returns
    -------
    theta : numpy.ndarray
        Fitted θ.
    report : FitReport
        Solver outcome.

    Raises
    ------
    FitError
        If IPOPT failed before any iterate, or no weights satisfy the output bounds on every
        sample with the fitted centres and widths (only possible if 0 V is outside them).
    FitInterrupted
        On Ctrl-C (a KeyboardInterrupt), with the kept θ and its report.
    """
    t0 = time.perf_counter()
    monitor = _FitMonitor(progress, log, settings.output_bounds)
    with single_threaded_blas(), _sigint_sets_flag(monitor):
        return _fit_nlp(settings, FitProblem(x, u, settings), theta0, monitor, t0)


def _start(
    problem: FitProblem,
    settings: FitSettings,
    theta0: np.ndarray | None,
    start: int,
    scales: tuple[float, ...],
) -> np.ndarray:
    """θ of one start: the given warm start, or the seeded initialisation number ``start``.

    ``scales``: the width factors the initialisation tries (the method's).
    """
    if theta0 is not None:
        return problem.check_theta(theta0)
    rng = np.random.default_rng([int(settings.seed), start])
    return initial_theta(
        problem.x, problem.u, problem.n_hidden, settings.width_bounds, rng, width_scales=scales
    )


def _weights_qp(
    q_mat: np.ndarray, g: np.ndarray, a: np.ndarray, lo: float, hi: float
) -> np.ndarray | None:
    """Minimise ½ wᵀQw + gᵀw subject to lo ≤ A w ≤ hi (V); None if no solver finds w."""
    j = q_mat.shape[0]
    sizes = {"h": ca.Sparsity.dense(j, j), "a": ca.Sparsity.dense(*a.shape)}
    for plugin, opts in _QP_SOLVERS:
        solver = ca.conic("rbf_weights_qp", plugin, sizes, opts)
        sol = solver(h=q_mat, g=g, a=a, lba=lo, uba=hi)
        if solver.stats()["success"]:
            return np.asarray(sol["x"]).ravel()
    return None


def _feasible_weights(problem: FitProblem, theta: np.ndarray) -> np.ndarray | None:
    """θ with the weights re-solved so that lo ≤ U_n ≤ hi (V) on every sample, or None.

    With the centres and widths of θ fixed, U_n = H w (H the N×J node outputs), and
    ``min ½‖H w − U‖² + ½ λ_w ‖w‖²  s.t.  lo ≤ H w ≤ hi`` is a convex QP in w. It is solved
    exactly (:data:`_QP_SOLVERS`) with the bounds on a growing set of samples: each round
    adds the worst violators (at most max(200, 4 J)) until no sample violates the bounds
    by more than 1e-9 V. Returns None if the QP is infeasible (no w satisfies the bounds).
    """
    j, w_slice = problem.n_hidden, theta_slices(problem.n_hidden)[2]
    h = problem.node_outputs(theta)
    q_mat = h.T @ h
    # λ_w, plus a ridge at rounding level so that Q is definite when λ_w = 0 (redundant nodes)
    q_mat[np.diag_indices(j)] += problem.lam_diag[w_slice] + 1e-14 * max(np.trace(q_mat), 1.0)
    g = -(h.T @ problem.u)
    lo, hi = problem.output_bounds
    w = theta[w_slice].copy()
    rows = np.zeros(0, dtype=int)
    for _ in range(_QP_MAX_ROUNDS):
        out = h @ w
        viol = np.maximum(lo - out, out - hi)
        bad = np.flatnonzero(viol > 1e-9)
        if bad.size == 0:
            break
        worst = bad[np.argsort(viol[bad])[::-1][: max(_QP_ROWS_PER_ROUND, 4 * j)]]
        rows = np.union1d(rows, worst)
        w = _weights_qp(q_mat, g, h[rows], lo, hi)
        if w is None:
            return None
    new = theta.copy()
    new[w_slice] = w
    return new


def _feasibility_step(
    problem: FitProblem, candidates: list[np.ndarray], monitor: _FitMonitor
) -> tuple[np.ndarray, float, bool] | None:
    """Make each candidate θ feasible (weights QP if needed); keep the lowest objective.

    Returns (θ, its violation before the step in V, whether the QP was used), or None if
    no candidate can be made feasible.
    """
    lo, hi = problem.output_bounds
    best: tuple[float, np.ndarray, float, bool] | None = None
    for theta in candidates:
        before = problem.max_violation(theta)
        used = before > VIOLATION_TOL_V
        if used:
            monitor.log(
                f"feasibility step: the output exceeds [{lo:g}, {hi:g}] V by up to "
                f"{before:.2g} V (SSE {problem.sse(theta):.6g} V²); re-solving the "
                f"{problem.n_hidden} weights as a QP with the bounds on all "
                f"{problem.x.shape[0]} samples (centres and widths fixed)"
            )
            t0 = time.perf_counter()
            theta = _feasible_weights(problem, theta)
            if theta is None:
                monitor.log("feasibility step: no weights satisfy the bounds")
                continue
            monitor.log(
                f"feasibility step: max violation {problem.max_violation(theta):.2g} V, "
                f"SSE {problem.sse(theta):.6g} V² ({time.perf_counter() - t0:.2f} s)"
            )
        f = 0.5 * problem.sse(theta) + 0.5 * float(theta @ (problem.lam_diag * theta))
        if best is None or f < best[0]:
            best = (f, theta, before, used)
    return None if best is None else best[1:]


def _fit_nlp(
    settings: FitSettings,
    problem: FitProblem,
    theta0: np.ndarray | None,
    monitor: _FitMonitor,
    t0: float,
) -> tuple[np.ndarray, FitReport]:
    """Body of :func:`fit_nlp`: the best of the starts (``t0``: its start, s)."""
    best: tuple[float, SolveResult, int, int] | None = None
    total_iter = 0
    n_starts = 1 if theta0 is not None else max(1, int(settings.n_starts))
    strategy = solve_method(settings.method, usable=_USABLE_STATUS)
    sub = strategy.continuation_subset(problem, settings)
    for start in range(n_starts):
        if monitor.interrupted:
            break
        # with a continuation the initialisation (k-means++) runs on its subset
        init_problem = problem if sub is None else sub
        theta = _start(init_problem, settings, theta0, start, strategy.init_width_scales)
        res, iterations, n_cons, method = strategy.solve_start(
            problem, settings, theta, monitor, sub
        )
        total_iter += iterations
        sse = problem.sse(res.theta)
        if best is None or (res.success and (not best[1].success or sse < best[0])):
            best = (sse, res, n_cons, method)
    sse, res, n_cons, method = best
    interrupted = monitor.interrupted
    status = "interrupted" if interrupted else res.status
    report = functools.partial(
        _report, settings, problem, status, total_iter, n_cons, t0, method=method
    )
    if res.success and not interrupted:
        if problem.max_violation(res.theta) <= VIOLATION_TOL_V:
            return res.theta, report(res.theta, converged=res.status in CONVERGED_STATUS, sse=sse)
        candidates = [res.theta]
    else:
        candidates = monitor.candidates()
        if not candidates:
            raise FitError("IPOPT failed", report(res.theta))
        what = "interrupted" if interrupted else f"failed ({res.status})"
        monitor.log(
            f"IPOPT {what}; keeping the best of {len(candidates)} iterates (lowest objective, "
            "lowest feasible objective, last) after the feasibility step"
        )
    kept = _feasibility_step(problem, candidates, monitor)
    if kept is None:
        lo, hi = problem.output_bounds
        raise FitError(
            f"no weights keep the output within the bounds [{lo:g}, {hi:g}] V on every "
            "training sample with the fitted centres and widths (0 V is outside them)",
            report(candidates[0]),
        )
    theta, before, used = kept
    rep = report(
        theta,
        converged=res.status in CONVERGED_STATUS and not interrupted,
        step="weights-qp" if used else None,
        violation_before=before if used else None,
    )
    if rep.max_violation_v > VIOLATION_TOL_V:
        raise FitError("output bounds still violated after the feasibility step", rep)
    if interrupted:
        raise FitInterrupted(theta, replace(rep, success=False))
    return theta, rep


def _report(
    settings: FitSettings,
    problem: FitProblem,
    status: str,
    iterations: int,
    n_cons: int,
    t0: float,
    theta: np.ndarray,
    *,
    converged: bool = False,
    step: str | None = None,
    violation_before: float | None = None,
    sse: float | None = None,
    method: str = "full",
) -> FitReport:
    """Build the :class:`FitReport` of θ (``sse`` in V² if known; ``t0``: fit start, s).

    ``success`` is True if the output bounds hold on every sample (to 1e-6 V).
    """
    sse = problem.sse(theta) if sse is None else sse
    max_viol = problem.max_violation(theta)
    return FitReport(
        solver=LM_SOLVER if method == "lm" else "ipopt",
        status=status,
        success=max_viol <= VIOLATION_TOL_V,
        converged=converged,
        iterations=iterations,
        sse=sse,
        rms_v=math.sqrt(sse / problem.x.shape[0]),
        max_violation_v=max_viol,
        wall_time_s=time.perf_counter() - t0,
        n_samples=int(problem.x.shape[0]),
        n_constraint_samples=int(n_cons),
        hessian={"varpro": REDUCED_HESSIAN, "lm": LM_HESSIAN}.get(method, str(settings.hessian)),
        feasibility_step=step,
        violation_before_step_v=violation_before,
        method=method,
    )
