"""The paper's Algorithm 1: batch gradient descent on the RBF network (eqs. 8–14).

The loss is the offline NLP's objective (:mod:`piezo_opt.training.solve`)::

    f(θ) = ½ Σ_k (U_k − U_n(x_k; θ))²  +  ½ Σ_g λ_g ‖θ_g‖²        (eq. 8 plus eq. 15's λ)

and one iteration updates every parameter group g ∈ {C, b, w} (eqs. 12–14)::

    θ_g ← θ_g − η_g · ∇_g f(θ) / N,        then b ← clip(b, b_min, b_max)

Differences from the paper (docs/design.md §5), all deliberate:

* The gradient is exact: ``∇f = Jᵀe + λθ`` with J = ∂e/∂θ the residual Jacobian that
  CasADi differentiates (the same compiled function as IPOPT's Hessian). The paper's eq. 10
  misses the factor h_j and eqs. 10–11 have the opposite sign of eq. 9; descending along
  them would not minimise eq. 8.
* The step sizes η_g act on the gradient *per sample* (∇f / N), so the same η works for a
  data set of 400 or 20,000 samples. The paper's η (applied to the summed gradient of eqs.
  9–11) is η_g / N.
* Widths are projected onto [b_min, b_max] with b_min > 0 (b = 0 is a singularity of eq. 3)
  after each step: this is projected gradient descent.
* The initialisation is the NLP's (:func:`~piezo_opt.training.init.initial_theta`,
  seeded k-means++ centres, neighbour-distance widths, least-squares weights), not the
  paper's random assignment, so that gradient descent and IPOPT start from the same point.
* The output bound 0 ≤ U_n ≤ 10 V is not enforced (there is no simple projection for it); it
  is checked on every sample and reported in ``max_violation_v``.

The default ``step='fixed'`` is the paper's fixed-step method; ``step='armijo'`` adds a
projected Armijo backtracking line search on the same (scaled) direction.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_opt.rbf.core import check_features, check_targets, per_group, theta_slices
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.training.init import initial_theta
from piezo_opt.training.problem import FitSettings
from piezo_opt.training.residuals import Residuals
from piezo_opt.training.solve import FitError, FitReport

__all__ = [
    "DEFAULT_LEARNING_RATES",
    "STEP_RULES",
    "DescentHistory",
    "DescentResult",
    "LossGradient",
    "fit_gradient_descent",
    "gradient_descent",
]


#: Default per-sample step sizes (η1 centres, η2 widths, η3 weights): the largest values on
#: a grid of factors of 2 for which the fixed-step SSE of the default training set decreases
#: at every one of 2,000 iterations (how they were measured: docs/design.md §7).
DEFAULT_LEARNING_RATES: tuple[float, float, float] = (0.04, 0.01, 0.25)


#: Step rules: the paper's fixed step, or Armijo backtracking on the same direction.
STEP_RULES = ("fixed", "armijo")


_VIOLATION_TOL_V = 1e-6


#: A loss this many times its initial value counts as diverged.
_DIVERGENCE_FACTOR = 1e6


_ARMIJO_C = 1e-4


_ARMIJO_SHRINK = 0.5


_ARMIJO_MAX_HALVINGS = 40


class LossGradient:
    """Loss ``f(θ)`` of the offline fit and its exact gradient on one data set.

    ``f = ½ Σ e_k² + ½ Σ λ_i θ_i²`` with ``e = U − U_n(x; θ)`` (V) and
    ``∇f = Jᵀe + λ θ``, J = ∂e/∂θ (N × 6J) from the compiled CasADi residual Jacobian
    (automatic differentiation, no finite differences).

    Parameters
    ----------
    n_hidden : int
        Hidden nodes J.
    x : numpy.ndarray, shape (N, 4)
        Scaled features.
    u : numpy.ndarray, shape (N,)
        Targets (V).
    lambdas : array_like of 3 floats
        λ per group (C, b, w).
    """

    def __init__(self, n_hidden: int, x: np.ndarray, u: np.ndarray, lambdas: Any) -> None:
        self.n_hidden = int(n_hidden)
        self.n_samples = int(x.shape[0])
        self.lam_diag = per_group(lambdas, self.n_hidden)
        self._res = Residuals(self.n_hidden, x, u)

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        """Residuals ``e = U − U_n`` (V) at θ."""
        return self._res(theta)[0]

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray, float]:
        """Return ``(f, ∇f, SSE)`` at θ; SSE = Σ e² (V²)."""
        e, jac = self._res(theta)
        sse = float(e @ e)
        reg = self.lam_diag * theta
        f = 0.5 * sse + 0.5 * float(theta @ reg)
        return f, jac.T @ e + reg, sse


@dataclass(frozen=True)
class DescentHistory:
    """Per-iteration record of a gradient-descent fit.

    Entry 0 is the initial point; entry i the iterate after i steps.

    Attributes
    ----------
    iteration : numpy.ndarray of int
        Iteration numbers.
    sse : numpy.ndarray
        Training SSE Σ (U − U_n)² (V²).
    objective : numpy.ndarray
        Loss f = ½ SSE + ½ Σ λ θ² (V²).
    wall_time_s : numpy.ndarray
        Wall time since the fit started (initialisation included) when the iterate was
        evaluated (s).
    """

    iteration: np.ndarray
    sse: np.ndarray
    objective: np.ndarray
    wall_time_s: np.ndarray

    def time_to_reach(self, sse_target: float) -> float | None:
        """Wall time (s) of the first iterate with SSE ≤ ``sse_target`` (V²), or None."""
        hit = np.flatnonzero(self.sse <= sse_target)
        return float(self.wall_time_s[hit[0]]) if hit.size else None

    def sse_at(self, time_s: float) -> float:
        """Lowest SSE (V²) reached within ``time_s`` seconds (inf if none was evaluated)."""
        ok = self.wall_time_s <= time_s
        return float(np.min(self.sse[ok])) if np.any(ok) else math.inf

    def to_dict(self) -> dict[str, list[float]]:
        """Plain-data form (JSON)."""
        return {
            "iteration": self.iteration.astype(int).tolist(),
            "sse_v2": self.sse.tolist(),
            "objective_v2": self.objective.tolist(),
            "wall_time_s": self.wall_time_s.tolist(),
        }


@dataclass(frozen=True)
class DescentResult:
    """Outcome of :func:`gradient_descent` on scaled data.

    Attributes
    ----------
    theta : numpy.ndarray
        Final θ = [C, b, w].
    status : str
        ``'target_reached'``, ``'converged'`` (relative loss decrease below ``tol``),
        ``'max_iter'``, ``'time_budget'`` or ``'diverged'`` (loss non-finite or above 10⁶
        times its initial value, or no decrease found by the line search).
    iterations : int
        Steps taken.
    history : DescentHistory
        SSE per iteration with wall time.
    """

    theta: np.ndarray
    status: str
    iterations: int
    history: DescentHistory


def _check_rates(learning_rates: Any) -> np.ndarray:
    eta = np.asarray(learning_rates, dtype=float)
    if eta.shape != (3,) or not np.all(np.isfinite(eta)) or np.any(eta < 0):
        raise ValueError(
            "learning_rates must be three finite step sizes >= 0 (η1 centres, η2 widths, "
            f"η3 weights), got {learning_rates!r}"
        )
    return eta


def gradient_descent(
    loss: LossGradient,
    theta0: np.ndarray,
    width_bounds: tuple[float, float],
    *,
    learning_rates: tuple[float, float, float] = DEFAULT_LEARNING_RATES,
    max_iter: int = 2000,
    time_budget_s: float | None = None,
    tol: float = 1e-12,
    target_sse: float | None = None,
    step: str = "fixed",
    progress: Callable[[int, float], None] | None = None,
    t_start: float | None = None,
) -> DescentResult:
    """Run projected batch gradient descent from θ0 (Algorithm 1, steps 3–7).

    Parameters
    ----------
    loss : LossGradient
        Loss and gradient on the training data.
    theta0 : numpy.ndarray
        Initial θ (widths already within ``width_bounds``).
    width_bounds : tuple of float
        (b_min, b_max), 0 < b_min < b_max; widths are clipped to it after every step.
    learning_rates : tuple of float
        Per-sample step sizes (η1 centres, η2 widths, η3 weights); see the module notes.
    max_iter : int, default 2000
        Largest number of steps.
    time_budget_s : float, optional
        Stop once this much wall time (s, counted from ``t_start``) has passed.
    tol : float, default 1e-12
        Stop when a step lowers the loss by less than ``tol`` times its value.
    target_sse : float, optional
        Stop once the SSE is at most this value (V²): the paper's "target value".
    step : {'fixed', 'armijo'}, default 'fixed'
        Fixed step (the paper) or projected Armijo backtracking, which starts each
        iteration from twice the previous accepted scale (at most 1) and halves it until
        the loss decreases sufficiently.
    progress : callable, optional
        ``progress(iteration, objective)`` after every evaluation.
    t_start : float, optional
        ``time.perf_counter()`` value that wall times are measured from (default: now).

    Returns
    -------
    DescentResult
        Final θ, status and history.
    """
    if step not in STEP_RULES:
        raise ValueError(f"step must be one of {STEP_RULES}, got {step!r}")
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0, got {max_iter}")
    t0 = time.perf_counter() if t_start is None else t_start
    project = _WidthProjection(loss.n_hidden, width_bounds)
    scale = per_group(_check_rates(learning_rates), loss.n_hidden) / loss.n_samples
    theta = project(np.array(theta0, dtype=float))
    f, grad, sse = loss(theta)
    record = _Record(t0)
    record.add(0, sse, f, progress)
    status = "max_iter" if math.isfinite(f) else "diverged"
    alpha = 1.0
    k = 0
    while status == "max_iter":
        status = _stop_before_step(sse, k, record.times[-1], target_sse, max_iter, time_budget_s)
        if status != "max_iter" or k >= max_iter:
            break
        direction = scale * grad
        if step == "fixed":
            new = project(theta - direction)
            f_new, g_new, sse_new = loss(new)
        else:
            alpha = min(1.0, 2.0 * alpha)
            found = _armijo(loss, project, theta, f, grad, direction, alpha)
            if found is None:
                status = "diverged"
                break
            new, f_new, g_new, sse_new, alpha = found
        k += 1
        if not (math.isfinite(f_new) and f_new <= _DIVERGENCE_FACTOR * record.objs[0]):
            status = "diverged"
            break
        decrease = f - f_new
        theta, f, grad, sse = new, f_new, g_new, sse_new
        record.add(k, sse, f, progress)
        if 0 <= decrease <= tol * abs(f_new):
            status = "converged"
    return DescentResult(theta=theta, status=status, iterations=k, history=record.history())


class _WidthProjection:
    """Clip the widths of θ = [C, b, w] to [b_min, b_max] (in place; returns θ)."""

    def __init__(self, n_hidden: int, width_bounds: tuple[float, float]) -> None:
        self.widths = theta_slices(n_hidden)[1]
        self.b_min, self.b_max = (float(v) for v in width_bounds)

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        theta[self.widths] = np.clip(theta[self.widths], self.b_min, self.b_max)
        return theta


class _Record:
    """Iterations, SSE, objective and wall time of the iterates (``t0``: start, s)."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.its: list[int] = []
        self.sses: list[float] = []
        self.objs: list[float] = []
        self.times: list[float] = []

    def add(
        self, k: int, sse: float, f: float, progress: Callable[[int, float], None] | None
    ) -> None:
        self.its.append(k)
        self.sses.append(sse)
        self.objs.append(f)
        self.times.append(time.perf_counter() - self.t0)
        if progress is not None:
            progress(k, f)

    def history(self) -> DescentHistory:
        return DescentHistory(
            iteration=np.asarray(self.its, dtype=int),
            sse=np.asarray(self.sses),
            objective=np.asarray(self.objs),
            wall_time_s=np.asarray(self.times),
        )


def _stop_before_step(
    sse: float,
    k: int,
    elapsed_s: float,
    target_sse: float | None,
    max_iter: int,
    time_budget_s: float | None,
) -> str:
    """Status that ends the descent before step k+1, or 'max_iter' (also when k hit it)."""
    if target_sse is not None and sse <= target_sse:
        return "target_reached"
    if k >= max_iter:
        return "max_iter"
    if time_budget_s is not None and elapsed_s >= time_budget_s:
        return "time_budget"
    return "max_iter"


def _armijo(
    loss: LossGradient,
    project: _WidthProjection,
    theta: np.ndarray,
    f: float,
    grad: np.ndarray,
    direction: np.ndarray,
    alpha: float,
) -> tuple[np.ndarray, float, np.ndarray, float, float] | None:
    """Projected Armijo backtracking from scale α; (θ, f, ∇f, SSE, α) or None if none found."""
    for _ in range(_ARMIJO_MAX_HALVINGS):
        new = project(theta - alpha * direction)
        f_new, g_new, sse_new = loss(new)
        if math.isfinite(f_new) and f_new <= f + _ARMIJO_C * float(grad @ (new - theta)):
            return new, f_new, g_new, sse_new, alpha
        alpha *= _ARMIJO_SHRINK
    return None


def fit_gradient_descent(
    net: Any,
    X: np.ndarray,
    U: np.ndarray,
    *,
    learning_rates: tuple[float, float, float] = DEFAULT_LEARNING_RATES,
    max_iter: int = 2000,
    time_budget_s: float | None = None,
    tol: float = 1e-12,
    target_sse: float | None = None,
    step: str = "fixed",
    seed: int | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> Any:
    """Fit an RBF network's settings by the paper's gradient descent.

    The counterpart of ``net.fit(X, U)`` (IPOPT): the same feature scaling, loss (with the
    network's λ), width bounds and initialisation, so the two can be compared from the same
    starting point. The network's ``n_hidden``, ``width_bounds``, ``output_bounds``,
    ``regularization`` and ``compress`` are used; its IPOPT settings are not. ``net``
    itself is left as it is.

    Parameters
    ----------
    net : RBFNetwork
        The network whose hyper-parameters are used.
    X : numpy.ndarray, shape (N, 4)
        Features r (µm), v (µm/s), a (µm/s²), jerk (µm/s³).
    U : numpy.ndarray, shape (N,)
        Target control (V).
    learning_rates : tuple of float, default :data:`DEFAULT_LEARNING_RATES`
        Per-sample step sizes (η1 centres, η2 widths, η3 weights); the paper's η is η_g / N.
    max_iter : int, default 2000
        Largest number of iterations.
    time_budget_s : float, optional
        Wall-time budget (s), initialisation included.
    tol : float, default 1e-12
        Relative loss decrease below which the descent counts as converged.
    target_sse : float, optional
        Stop as soon as the training SSE is at most this (V²).
    step : {'fixed', 'armijo'}, default 'fixed'
        The paper's fixed step, or Armijo backtracking on the same direction.
    seed : int, optional
        Initialisation seed; default ``net.seed`` (then the start equals IPOPT's first
        start).
    progress : callable, optional
        ``progress(iteration, objective)`` after every iteration.

    Returns
    -------
    RBFNetwork
        A new fitted network (``net.from_theta`` with ``net``'s hyper-parameters) whose
        ``fit_report_`` has ``solver='gradient-descent'`` (``success`` True unless the
        descent diverged or the output bounds are violated on some training sample;
        ``converged`` True when the target SSE or the tolerance was reached) and whose
        ``fit_history_`` is a :class:`DescentHistory` with the SSE (V²) and wall time (s)
        of every iteration.

    Raises
    ------
    FitError
        If the descent diverged (non-finite loss).
    """
    t0 = time.perf_counter()
    settings: FitSettings = net.fit_settings()
    X = check_features(X)
    U = check_targets(U, X.shape[0])
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0, got {max_iter}")
    _check_rates(learning_rates)
    scaler = FeatureScaler.from_data(X, net.compress)
    x = scaler.transform(X)
    rng = np.random.default_rng([int(settings.seed if seed is None else seed), 0])
    theta0 = initial_theta(x, U, settings.n_hidden, settings.width_bounds, rng)
    loss = LossGradient(settings.n_hidden, x, U, settings.lambdas)
    res = gradient_descent(
        loss,
        theta0,
        settings.width_bounds,
        learning_rates=learning_rates,
        max_iter=max_iter,
        time_budget_s=time_budget_s,
        tol=tol,
        target_sse=target_sse,
        step=step,
        progress=progress,
        t_start=t0,
    )
    report = _descent_report(loss, res, U, settings.output_bounds, step, t0)
    if res.status == "diverged" or not math.isfinite(report.sse):
        raise FitError("gradient descent diverged (lower the learning rates)", report)
    fitted = net.from_theta(res.theta, scaler, fit_report=report, **net.get_params())
    fitted.fit_history_ = res.history
    return fitted


def _descent_report(
    loss: LossGradient,
    res: DescentResult,
    U: np.ndarray,
    output_bounds: tuple[float, float],
    step: str,
    t0: float,
) -> FitReport:
    """FitReport of a descent: SSE and bound violation on every training sample."""
    e = loss.residuals(res.theta)
    sse = float(e @ e) if np.all(np.isfinite(e)) else math.inf
    un = U - e
    lo, hi = output_bounds
    max_viol = float(max(0.0, np.max(lo - un), np.max(un - hi))) if math.isfinite(sse) else math.inf
    return FitReport(
        solver="gradient-descent",
        status=res.status,
        success=res.status != "diverged" and max_viol <= _VIOLATION_TOL_V,
        converged=res.status in ("target_reached", "converged"),
        iterations=res.iterations,
        sse=sse,
        rms_v=math.sqrt(sse / U.size),
        max_violation_v=max_viol,
        wall_time_s=time.perf_counter() - t0,
        n_samples=int(U.size),
        n_constraint_samples=0,
        hessian=f"none, {step} step",
    )
