"""Offline training of the RBF network: the solve of the bounded NLP (paper §II-B).

The problem (objective, width bounds, output bounds on a constraint set) is described in
:mod:`piezo_opt.training.problem`; this module solves it.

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
Levenberg–Marquardt (:func:`_solve_lm`) with the exact Jacobian of the reduced residual
(Golub–Pereyra, :class:`~piezo_opt.training.problem._ReducedLeastSquares`), MINPACK's column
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
from scipy.linalg import cho_factor, cho_solve

from piezo_opt.blas import single_threaded_blas
from piezo_opt.rbf.core import N_FEATURES, theta_slices
from piezo_opt.training.init import initial_theta
from piezo_opt.training.problem import (
    FitProblem,
    FitSettings,
    _LeastSquaresHessian,
    _LeastSquaresState,
    _Objective,
    _ProjectedHessian,
)

__all__ = [
    "FitError",
    "FitInterrupted",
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


#: Status of a variable projection solve stopped because its objective settled: it fell by
#: at most 1e-5 relative over the last 25 iterations (:data:`_SETTLE`), i.e. the SSE still
#: creeps down by less than ~4e-7 relative per iteration along a flat valley.
SETTLED_STATUS = "Objective_Settled"


_SETTLE = (25, 1e-5)


#: The same rule for the continuation's subset, whose solve is only a start: 1e-4.
_SETTLE_SUBSET = (25, 1e-4)


_CONVERGED_STATUS = ("Solve_Succeeded", "Solved_To_Acceptable_Level", SETTLED_STATUS)


#: ``FitReport.hessian`` of a variable projection fit.
REDUCED_HESSIAN = "reduced"


#: ``FitReport.solver`` and ``FitReport.hessian`` of a Levenberg–Marquardt fit
#: (``method='lm'``): the Gauss–Newton matrix of the reduced problem, damped.
LM_SOLVER = "levenberg-marquardt"
LM_HESSIAN = "reduced-gauss-newton"


#: Levenberg–Marquardt of the reduced problem: the start of the damping μ (relative to the
#: squared scaling D², the largest column norms of the reduced Jacobian seen so far, as in
#: MINPACK), the gain ratio below which a step is rejected, and the μ beyond which the solve
#: stops because no step decreases the objective any more (:data:`SETTLED_STATUS`).
_LM_DAMPING = (1e-3, 1e-4, 1e12)


#: The settle rule of the Levenberg–Marquardt solves (the full set and the continuation's
#: subset): stop once the objective fell by at most 1e-4 relative over the last 25 accepted
#: steps. Beyond it the SSE creeps down by less than ~4e-6 relative per step along a flat
#: valley (on the default set at J = 60, 1e-4 relative over the next 400 steps).
_LM_SETTLE = (25, 1e-4)
_LM_SETTLE_SUBSET = _LM_SETTLE


#: Smallest continuation subset of the Levenberg–Marquardt fit per hidden node: a subset of
#: fewer samples per node determines the 5J centres and widths poorly and leads the full
#: set's solve into a worse valley (on the default set at J = 60, 3,000 samples: SSE
#: 3.520 V² after 500 iterations; 6,000: 3.5137 V²).
_LM_SUBSET_PER_NODE = 100


#: IPOPT's acceptable-level stop of the reduced problem: 15 iterations in a row whose
#: objective changes by less than 1e-8 · max(1, |f|) with the scaled optimality error below
#: 1e-2 (``Solved_To_Acceptable_Level``). The flat valleys of the centres and widths
#: otherwise keep it creeping on for hundreds of iterations below the SSE's resolution.
_PROJECTED_ACCEPTABLE: dict[str, Any] = {
    "ipopt.acceptable_tol": 1e-2,
    "ipopt.acceptable_obj_change_tol": 1e-8,
    "ipopt.acceptable_iter": 15,
}


#: Width factors the 'varpro' initialisation tries (:func:`initial_theta`): on the default
#: set the neighbour-distance widths are 2–4× too narrow (initial SSE 4–20× the best
#: factor's at J = 15–60).
_INIT_WIDTH_SCALES = (1.0, 1.5, 2.0, 3.0, 4.0)


#: Seed stream of the continuation subset (apart from the initialisation's starts).
_CONTINUATION_STREAM = 1_000_003


#: Largest number of violating samples added to the weights QP per round (at least 4 J).
_QP_ROWS_PER_ROUND = 200


_QP_MAX_ROUNDS = 100


#: Exact dense QP solvers of the feasibility step, tried in this order.
_QP_SOLVERS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("daqp", {"daqp": {"primal_tol": 1e-12, "dual_tol": 1e-12}, "error_on_fail": False}),
    ("highs", {"highs": {"output_flag": False}, "error_on_fail": False}),
)


#: Statuses whose iterate is a usable fit: converged, or stopped by an iteration/time budget.
_USABLE_STATUS = (*_CONVERGED_STATUS, "Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded")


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
            tol = _VIOLATION_TOL_V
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


class _Progress(ca.Callback):
    """IPOPT iteration callback passing (iteration, θ, objective) to a :class:`_FitMonitor`.

    ``to_theta`` maps the solver's variable to θ (the reduced problem's p = (C, b));
    ``settle`` = (window, rel) also stops the solve once the objective fell by at most
    rel·|f| over the last ``window`` iterations (``settled`` is then True).

    Returns 1 (IPOPT stops with ``User_Requested_Stop``) once the monitor asks to stop.
    """

    def __init__(
        self,
        solver_sizes: dict[str, int],
        monitor: _FitMonitor,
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
    monitor: _FitMonitor,
    warm: tuple[np.ndarray, np.ndarray] | None = None,
) -> _SolveResult:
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
        hess = _LeastSquaresHessian(state, problem.x[cons_idx], n_p, exact)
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
        return _SolveResult(theta.copy(), "interrupted", False, cb.k, *zeros)
    if monitor.error is not None:
        raise monitor.error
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


def _solve_projected(
    problem: FitProblem,
    settings: FitSettings,
    theta0: np.ndarray,
    monitor: _FitMonitor,
    settle: tuple[int, float] = (25, 1e-5),
) -> _SolveResult:
    """One IPOPT solve of the reduced problem over p = (C, b), the weights solved exactly.

    Variable projection (see :class:`~piezo_opt.training.problem._ProjectedState`): the
    width bounds are the only bounds; the output bounds are checked by the caller. The
    result carries θ = (p, w*(p)); its multipliers are zero (no constraint was imposed).
    ``settle`` = (window, rel): the solve also stops once the objective fell by at most
    rel·|f| over the last ``window`` iterations (status :data:`SETTLED_STATUS`).
    """
    state = problem.projected_state()
    obj = _Objective(state)
    hess = _ProjectedHessian(state)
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
        return _SolveResult(theta.copy(), "interrupted", False, cb.k, *_no_multipliers(problem))
    if monitor.error is not None:
        raise monitor.error
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    if cb.settled and not monitor.interrupted:
        status = SETTLED_STATUS
    p_opt = np.asarray(sol["x"]).ravel()
    theta = state.theta(p_opt) if np.all(np.isfinite(p_opt)) else problem.check_theta(theta0)
    del obj, hess, cb
    return _SolveResult(
        theta=theta,
        status=status,
        success=status in _USABLE_STATUS,
        iterations=int(stats.get("iter_count", 0)),
        lam_x=np.zeros(problem.n_theta),
        lam_g=np.zeros(0),
    )


def _solve_lm(
    problem: FitProblem,
    settings: FitSettings,
    theta0: np.ndarray,
    monitor: _FitMonitor,
    settle: tuple[int, float] = _LM_SETTLE,
) -> _SolveResult:
    """One Levenberg–Marquardt solve of the reduced problem over p = (C, b).

    The residual and its exact Jacobian are those of
    :class:`~piezo_opt.training.problem._ReducedLeastSquares` (the weights solved exactly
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
    return _SolveResult(
        theta=theta,
        status=status,
        success=status in _USABLE_STATUS,
        iterations=k,
        lam_x=np.zeros(problem.n_theta),
        lam_g=np.zeros(0),
    )


def _project(problem: FitProblem, theta: np.ndarray) -> np.ndarray:
    """θ with the weights re-solved exactly on ``problem``'s data (centres, widths kept)."""
    lam_w = problem.lam_diag[5 * problem.n_hidden :]
    return problem.residuals.project_weights(theta[: 5 * problem.n_hidden], lam_w)


def _no_multipliers(problem: FitProblem) -> tuple[np.ndarray, np.ndarray]:
    """Zero multipliers (λ_x, λ_g) of a solve without constraints."""
    return np.zeros(problem.n_theta), np.zeros(0)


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
    problem: FitProblem, settings: FitSettings, theta0: np.ndarray | None, start: int
) -> np.ndarray:
    """θ of one start: the given warm start, or the seeded initialisation number ``start``."""
    if theta0 is not None:
        return problem.check_theta(theta0)
    rng = np.random.default_rng([int(settings.seed), start])
    scales = _INIT_WIDTH_SCALES if settings.method in ("varpro", "lm") else (1.0,)
    return initial_theta(
        problem.x, problem.u, problem.n_hidden, settings.width_bounds, rng, width_scales=scales
    )


def _solve_and_refine(
    problem: FitProblem,
    settings: FitSettings,
    theta: np.ndarray,
    monitor: _FitMonitor,
) -> tuple[_SolveResult, int, int]:
    """Solve, add the samples that violate the output bounds, re-solve (a few rounds).

    Returns the last solve, the iterations over all rounds and the constraint samples used.
    """
    cons_idx = _constraint_subset(problem.x, problem.u, int(settings.constraint_samples))
    warm = None
    iterations = 0
    for round_ in range(_MAX_REFINE_ROUNDS + 1):
        res = _solve(problem, settings, cons_idx, theta, monitor, warm)
        theta = res.theta
        iterations += res.iterations
        if not res.success or monitor.interrupted:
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
        used = before > _VIOLATION_TOL_V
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


def _continuation_subset(problem: FitProblem, settings: FitSettings) -> FitProblem | None:
    """Return the problem on the seeded continuation subset (None: no continuation).

    With 'lm' the subset has at least :data:`_LM_SUBSET_PER_NODE` samples per node.
    """
    n_sub, n = settings.continuation_samples, problem.x.shape[0]
    if settings.method == "lm" and n_sub:
        n_sub = max(n_sub, _LM_SUBSET_PER_NODE * problem.n_hidden)
    reduced = settings.method in ("varpro", "lm")
    if not reduced or not n_sub or n <= 2 * n_sub or n_sub < problem.n_hidden:
        return None
    rng = np.random.default_rng([int(settings.seed), _CONTINUATION_STREAM])
    idx = np.sort(rng.choice(n, n_sub, replace=False))
    return FitProblem(problem.x[idx], problem.u[idx], settings)


def _solve_start(
    problem: FitProblem,
    settings: FitSettings,
    theta: np.ndarray,
    monitor: _FitMonitor,
    sub: FitProblem | None = None,
) -> tuple[_SolveResult, int, int, str]:
    """Solve from one start θ by ``settings.method``.

    'varpro' and 'lm': the reduced problem first (by IPOPT or Levenberg–Marquardt; on the
    continuation subset ``sub`` first, if given); if its θ violates the output bounds on
    some sample, or the solve failed, the full-space NLP (with refinement) follows from that θ.
    Returns the last solve, the iterations over all solves, the constraint samples of the
    last solve and the method label of :class:`FitReport`.
    """
    iterations = 0
    method = settings.method
    if method in ("varpro", "lm"):
        if method == "lm":
            sub_solve = functools.partial(_solve_lm, settle=_LM_SETTLE_SUBSET)
            full_solve = functools.partial(_solve_lm, settle=_LM_SETTLE)
        else:
            sub_solve = functools.partial(_solve_projected, settle=_SETTLE_SUBSET)
            full_solve = functools.partial(_solve_projected, settle=_SETTLE)
        if sub is not None:
            n_sub = sub.x.shape[0]
            res = sub_solve(sub, settings, theta, monitor)
            iterations += res.iterations
            if monitor.interrupted:
                return replace(res, theta=_project(problem, res.theta)), iterations, 0, method
            monitor.forget_iterates()
            monitor.log(
                f"continuation: {res.iterations} iterations ({res.status}) on {n_sub} of "
                f"{problem.x.shape[0]} samples; solving on all of them"
            )
            if res.success:
                theta = res.theta
        res = full_solve(problem, settings, theta, monitor)
        iterations += res.iterations
        if monitor.interrupted:
            return res, iterations, 0, method
        viol = problem.max_violation(res.theta)
        if res.success and viol <= _VIOLATION_TOL_V:
            return res, iterations, 0, method
        solver = "Levenberg–Marquardt" if method == "lm" else "IPOPT"
        why = (
            f"the output bounds are violated by up to {viol:.2g} V"
            if res.success
            else f"{solver} failed ({res.status})"
        )
        what = "Levenberg–Marquardt" if method == "lm" else "variable projection"
        monitor.log(
            f"{what} ({res.iterations} iterations, {res.status}): {why}; "
            "solving the full-space NLP with the output constraints from its iterate"
        )
        theta = res.theta
    res, more, n_cons = _solve_and_refine(problem, settings, theta, monitor)
    return res, iterations + more, n_cons, "full" if method == "full" else f"{method}+full"


def _fit_nlp(
    settings: FitSettings,
    problem: FitProblem,
    theta0: np.ndarray | None,
    monitor: _FitMonitor,
    t0: float,
) -> tuple[np.ndarray, FitReport]:
    """Body of :func:`fit_nlp`: the best of the starts (``t0``: its start, s)."""
    best: tuple[float, _SolveResult, int, int] | None = None
    total_iter = 0
    n_starts = 1 if theta0 is not None else max(1, int(settings.n_starts))
    sub = _continuation_subset(problem, settings)
    for start in range(n_starts):
        if monitor.interrupted:
            break
        # with a continuation the initialisation (k-means++) runs on its subset
        theta = _start(problem if sub is None else sub, settings, theta0, start)
        res, iterations, n_cons, method = _solve_start(problem, settings, theta, monitor, sub)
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
        if problem.max_violation(res.theta) <= _VIOLATION_TOL_V:
            return res.theta, report(res.theta, converged=res.status in _CONVERGED_STATUS, sse=sse)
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
        converged=res.status in _CONVERGED_STATUS and not interrupted,
        step="weights-qp" if used else None,
        violation_before=before if used else None,
    )
    if rep.max_violation_v > _VIOLATION_TOL_V:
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
        success=max_viol <= _VIOLATION_TOL_V,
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
