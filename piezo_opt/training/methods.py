"""The solve methods of the offline fit as strategy objects: 'full', 'varpro' and 'lm'.

:func:`solve_method` returns the strategy of ``FitSettings.method``;
:func:`~piezo_opt.training.solve.fit_nlp` takes from it the width factors of the
initialisation and the continuation subset, and lets it solve from each start
(:meth:`SolveMethod.solve_start`). :class:`FullSpace` solves the bounded NLP over all of θ
(IPOPT, with refinement rounds); :class:`VariableProjection` (IPOPT) and
:class:`LevenbergMarquardt` solve the reduced problem over p = (C, b) with the weights
solved exactly, on the continuation subset first, and fall back to the full-space NLP from
their θ if it violates the output bounds or the solve failed (docs/design.md §7).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar, Protocol

import numpy as np

from piezo_opt.training.ipopt import (
    VIOLATION_TOL_V,
    IterateMonitor,
    SolveResult,
    solve_and_refine,
    solve_projected,
)
from piezo_opt.training.lm import solve_lm
from piezo_opt.training.problem import FitProblem, FitSettings

__all__ = [
    "FullSpace",
    "LevenbergMarquardt",
    "SolveMethod",
    "VariableProjection",
    "solve_method",
]


#: Width factors the reduced methods' initialisation tries
#: (:func:`~piezo_opt.training.init.initial_theta`): on the default set the
#: neighbour-distance widths are 2–4× too narrow.
_INIT_WIDTH_SCALES = (1.0, 1.5, 2.0, 3.0, 4.0)


#: Seed stream of the continuation subset (apart from the initialisation's starts).
_CONTINUATION_STREAM = 1_000_003


class SolveMethod(Protocol):
    """How one fit is solved from a start θ (``FitSettings.method``)."""

    #: ``FitSettings.method`` of the strategy.
    name: str
    #: Width factors the initialisation tries.
    init_width_scales: tuple[float, ...]

    def continuation_subset(self, problem: FitProblem, settings: FitSettings) -> FitProblem | None:
        """Return the problem on the seeded continuation subset (None: no continuation)."""
        ...

    def solve_start(
        self,
        problem: FitProblem,
        settings: FitSettings,
        theta: np.ndarray,
        monitor: IterateMonitor,
        sub: FitProblem | None = None,
    ) -> tuple[SolveResult, int, int, str]:
        """Solve from θ; return the last solve, iterations, constraint samples, method label."""
        ...


@dataclass(frozen=True)
class FullSpace:
    """'full': the bounded NLP over all of θ by IPOPT, with refinement rounds.

    Parameters
    ----------
    usable : tuple of str
        Solver statuses whose iterate is a usable fit.
    """

    usable: tuple[str, ...]
    name: ClassVar[str] = "full"
    init_width_scales: ClassVar[tuple[float, ...]] = (1.0,)

    def continuation_subset(self, problem: FitProblem, settings: FitSettings) -> FitProblem | None:
        """Return None: the full-space solve has no continuation."""
        return None

    def solve_start(
        self,
        problem: FitProblem,
        settings: FitSettings,
        theta: np.ndarray,
        monitor: IterateMonitor,
        sub: FitProblem | None = None,
    ) -> tuple[SolveResult, int, int, str]:
        """Solve and refine from θ (``sub`` is not used)."""
        res, more, n_cons = solve_and_refine(problem, settings, theta, monitor, usable=self.usable)
        return res, more, n_cons, "full"


def _project(problem: FitProblem, theta: np.ndarray) -> np.ndarray:
    """θ with the weights re-solved exactly on ``problem``'s data (centres, widths kept)."""
    lam_w = problem.lam_diag[5 * problem.n_hidden :]
    return problem.residuals.project_weights(theta[: 5 * problem.n_hidden], lam_w)


@dataclass(frozen=True)
class _ReducedMethod:
    """A reduced problem over p = (C, b), then the full-space NLP if the bounds are violated."""

    usable: tuple[str, ...]
    name: ClassVar[str]
    init_width_scales: ClassVar[tuple[float, ...]] = _INIT_WIDTH_SCALES
    #: Settle rule (window, rel) of the solve on the full set and on the continuation subset.
    settle: ClassVar[tuple[int, float]]
    settle_subset: ClassVar[tuple[int, float]]
    #: Smallest continuation subset per hidden node (0: no minimum).
    subset_per_node: ClassVar[int] = 0
    #: Names of the solver and of the method in the log.
    solver: ClassVar[str]
    what: ClassVar[str]

    def solve(
        self,
        problem: FitProblem,
        settings: FitSettings,
        theta0: np.ndarray,
        monitor: IterateMonitor,
        settle: tuple[int, float],
    ) -> SolveResult:
        """One solve of the reduced problem from θ0 (implemented by each method)."""
        raise NotImplementedError

    def continuation_subset(self, problem: FitProblem, settings: FitSettings) -> FitProblem | None:
        """Return the problem on the seeded continuation subset (None: no continuation).

        The subset has ``settings.continuation_samples`` samples (at least
        :attr:`subset_per_node` per node); there is none with more than half the samples.
        """
        n_sub, n = settings.continuation_samples, problem.x.shape[0]
        if self.subset_per_node and n_sub:
            n_sub = max(n_sub, self.subset_per_node * problem.n_hidden)
        if not n_sub or n <= 2 * n_sub or n_sub < problem.n_hidden:
            return None
        rng = np.random.default_rng([int(settings.seed), _CONTINUATION_STREAM])
        idx = np.sort(rng.choice(n, n_sub, replace=False))
        return FitProblem(problem.x[idx], problem.u[idx], settings)

    def solve_start(
        self,
        problem: FitProblem,
        settings: FitSettings,
        theta: np.ndarray,
        monitor: IterateMonitor,
        sub: FitProblem | None = None,
    ) -> tuple[SolveResult, int, int, str]:
        """Solve the reduced problem from θ (on ``sub`` first, if given), then the full NLP.

        The full-space NLP (with refinement) follows from the reduced solve's θ if that
        violates the output bounds on some sample, or the solve failed.
        """
        iterations = 0
        method = self.name
        if sub is not None:
            n_sub = sub.x.shape[0]
            res = self.solve(sub, settings, theta, monitor, self.settle_subset)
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
        res = self.solve(problem, settings, theta, monitor, self.settle)
        iterations += res.iterations
        if monitor.interrupted:
            return res, iterations, 0, method
        viol = problem.max_violation(res.theta)
        if res.success and viol <= VIOLATION_TOL_V:
            return res, iterations, 0, method
        why = (
            f"the output bounds are violated by up to {viol:.2g} V"
            if res.success
            else f"{self.solver} failed ({res.status})"
        )
        monitor.log(
            f"{self.what} ({res.iterations} iterations, {res.status}): {why}; "
            "solving the full-space NLP with the output constraints from its iterate"
        )
        theta = res.theta
        res, more, n_cons = solve_and_refine(problem, settings, theta, monitor, usable=self.usable)
        return res, iterations + more, n_cons, f"{method}+full"


@dataclass(frozen=True)
class VariableProjection(_ReducedMethod):
    """'varpro': the reduced problem by IPOPT (:func:`~piezo_opt.training.ipopt.solve_projected`).

    Parameters
    ----------
    usable : tuple of str
        Solver statuses whose iterate is a usable fit.
    """

    name: ClassVar[str] = "varpro"
    #: Stop once the objective fell by at most 1e-5 relative over the last 25 iterations;
    #: on the continuation's subset, whose solve is only a start, 1e-4.
    settle: ClassVar[tuple[int, float]] = (25, 1e-5)
    settle_subset: ClassVar[tuple[int, float]] = (25, 1e-4)
    solver: ClassVar[str] = "IPOPT"
    what: ClassVar[str] = "variable projection"

    def solve(
        self,
        problem: FitProblem,
        settings: FitSettings,
        theta0: np.ndarray,
        monitor: IterateMonitor,
        settle: tuple[int, float],
    ) -> SolveResult:
        """One IPOPT solve of the reduced problem from θ0."""
        return solve_projected(problem, settings, theta0, monitor, settle, usable=self.usable)


@dataclass(frozen=True)
class LevenbergMarquardt(_ReducedMethod):
    """'lm': the reduced problem by Levenberg–Marquardt (:func:`~piezo_opt.training.lm.solve_lm`).

    Parameters
    ----------
    usable : tuple of str
        Solver statuses whose iterate is a usable fit.
    """

    name: ClassVar[str] = "lm"
    #: Stop once the objective fell by at most 1e-4 relative over the last 25 accepted
    #: steps (the full set and the continuation's subset); beyond it the SSE creeps down
    #: along a flat valley (docs/design.md §7).
    settle: ClassVar[tuple[int, float]] = (25, 1e-4)
    settle_subset: ClassVar[tuple[int, float]] = (25, 1e-4)
    #: A subset of fewer samples per node determines the 5J centres and widths poorly and
    #: leads the full set's solve into a worse valley.
    subset_per_node: ClassVar[int] = 100
    solver: ClassVar[str] = "Levenberg–Marquardt"
    what: ClassVar[str] = "Levenberg–Marquardt"

    def solve(
        self,
        problem: FitProblem,
        settings: FitSettings,
        theta0: np.ndarray,
        monitor: IterateMonitor,
        settle: tuple[int, float],
    ) -> SolveResult:
        """One Levenberg–Marquardt solve of the reduced problem from θ0."""
        return solve_lm(problem, settings, theta0, monitor, settle, usable=self.usable)


_METHODS: dict[str, type[FullSpace] | type[_ReducedMethod]] = {
    "full": FullSpace,
    "varpro": VariableProjection,
    "lm": LevenbergMarquardt,
}


def solve_method(name: str, *, usable: tuple[str, ...]) -> SolveMethod:
    """Return the strategy of ``FitSettings.method`` ``name`` ('full', 'varpro' or 'lm').

    ``usable`` names the solver statuses whose iterate is a usable fit.
    """
    return _METHODS[name](usable=usable)
