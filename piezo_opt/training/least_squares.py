"""The least-squares pieces the solves of the offline fit see (V, V²).

:class:`LeastSquaresState` (objective, gradient, Hessian terms of the full-space problem at
the last accepted θ), :class:`ProjectedState` (the reduced problem over p = (C, b), the
weights solved exactly: variable projection) and :class:`ReducedLeastSquares` (the same
reduced problem as a residual and its Golub–Pereyra Jacobian, for Levenberg–Marquardt), and
the CasADi callbacks IPOPT calls on them (:class:`Objective`, :class:`LeastSquaresHessian`,
:class:`ProjectedHessian`). Built by :class:`~piezo_opt.training.problem.FitProblem`.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.blas import dsyrk

from piezo_opt.rbf.core import (
    N_FEATURES,
)
from piezo_opt.training.residuals import Residuals, constraint_hessian_map, hessian_pattern

__all__ = [
    "LeastSquaresHessian",
    "LeastSquaresState",
    "Objective",
    "ProjectedHessian",
    "ProjectedState",
    "ReducedLeastSquares",
]


_MARQUARDT_DAMPING = 1e-4


#: Marquardt term c·diag of the reduced (variable projection) Gauss–Newton Hessian: its
#: start, range and the gain ratios that adapt it between iterations (Levenberg–Marquardt).
_PROJECTED_DAMPING = (1e-4, 1e-9, 1e2)
_PROJECTED_RATIOS = (0.25, 0.75)


class LeastSquaresState:
    """Objective, gradient and Hessian pieces at the last θ, shared by the IPOPT callbacks.

    IPOPT asks for ∇f and the Hessian of the Lagrangian at the same (accepted) iterate; both
    come from one pass over the data (e, J and Σ e ∇²e), kept until θ changes.
    """

    def __init__(self, residuals: Residuals, lam_diag: np.ndarray, with_hessian: bool) -> None:
        self.res = residuals
        self.lam = lam_diag
        #: Entries of the IPOPT variable (θ).
        self.size = lam_diag.size
        self.with_hessian = with_hessian
        self.theta: np.ndarray | None = None
        self.e = self.jac = self.jte = np.zeros(0)
        self.ehe: np.ndarray | None = None
        self._f_theta: np.ndarray | None = None
        self._f = math.nan

    def objective(self, theta: np.ndarray) -> float:
        """Objective ½ Σ e² + ½ Σ λ θ² (V²); IPOPT asks twice at accepted points (cached)."""
        if self._f_theta is None or not np.array_equal(theta, self._f_theta):
            e = self.res.residuals(theta)
            self._f = 0.5 * float(e @ e) + 0.5 * float(theta @ (self.lam * theta))
            self._f_theta = np.array(theta, dtype=float)
        return self._f

    def update(self, theta: np.ndarray) -> None:
        """Evaluate e, J (and Σ e ∇²e) at θ unless they are already there."""
        if self.theta is not None and np.array_equal(theta, self.theta):
            return
        self.e, self.jac, self.jte, self.ehe = self.res.terms(theta, self.with_hessian)
        self.theta = np.array(theta, dtype=float)

    def gradient(self, theta: np.ndarray) -> np.ndarray:
        """∇f = Jᵀe + λθ."""
        self.update(theta)
        return self.jte + self.lam * theta


#: Use the exact reduced Hessian where it is positive definite (else Gauss–Newton).
_PROJECTED_EXACT = True


def _schur(m: np.ndarray, n_p: int) -> np.ndarray:
    """Schur complement M_pp − M_pw M_ww⁻¹ M_wp of the upper triangle ``m`` (n_p leading rows)."""
    m = np.triu(m) + np.triu(m, 1).T
    m_ww = m[n_p:, n_p:]
    m_ww[np.diag_indices(m_ww.shape[0])] += 1e-14 * max(float(np.trace(m_ww)), 1.0)
    m_pw = m[:n_p, n_p:]
    try:
        z = cho_solve(cho_factor(m_ww, check_finite=False), m_pw.T)
    except np.linalg.LinAlgError:
        z = np.linalg.lstsq(m_ww, m_pw.T, rcond=None)[0]
    return m[:n_p, :n_p] - m_pw @ z


class ProjectedState:
    """The reduced problem of variable projection, shared by its IPOPT callbacks.

    The variable is p = (C, b), the first 5J entries of θ; the weights are eliminated,
    w = w*(p) (:meth:`Residuals.project_weights`). The reduced objective
    φ(p) = f(p, w*(p)) = ½ Σ e² + ½ Σ λ θ² (V²) has the gradient ∇φ = (Jᵀe)_p + λ_p p
    (∂f/∂w = 0 at w*), and its Hessian is the Schur complement M_pp − M_pw M_ww⁻¹ M_wp
    of the full-space Hessian M = JᵀJ + Σ e ∇²e + diag λ at (p, w*) where that is positive
    definite, else of its Gauss–Newton part JᵀJ + diag λ (the Hessian of the reduced
    Gauss–Newton model), plus a Marquardt term c·diag whose factor c is adapted as in
    Levenberg–Marquardt: from the ratio of the actual to the predicted decrease of the
    step IPOPT took to reach the point. Evaluations are kept until p changes.
    """

    def __init__(self, residuals: Residuals, lam_diag: np.ndarray) -> None:
        self.res = residuals
        j = residuals.n_hidden
        self._np = 5 * j
        self.lam = lam_diag
        #: Entries of the IPOPT variable p = (C, b): 5J.
        self.size = self._np
        self._p: np.ndarray | None = None
        self._theta = np.zeros(6 * j)
        self._f = math.nan
        self._terms_p: np.ndarray | None = None
        self.grad = np.zeros(self._np)
        self.hess = np.zeros((self._np, self._np))
        self._gn = np.zeros((self._np, self._np))
        self._f_terms = math.nan
        #: Current Marquardt factor c (adapted from step to step).
        self.damping = _PROJECTED_DAMPING[0]

    def theta(self, p: np.ndarray) -> np.ndarray:
        """θ = (p, w*(p)) (a new array)."""
        self._project(p)
        return self._theta.copy()

    def _project(self, p: np.ndarray) -> None:
        if self._p is not None and np.array_equal(p, self._p):
            return
        self._theta = self.res.project_weights(p, self.lam[self._np :])
        e = self.res._e
        self._f = 0.5 * float(e @ e) + 0.5 * float(self._theta @ (self.lam * self._theta))
        self._p = np.array(p, dtype=float)

    def objective(self, p: np.ndarray) -> float:
        """Reduced objective φ(p) (V²)."""
        self._project(p)
        return self._f

    def update(self, p: np.ndarray) -> None:
        """Evaluate the gradient and the Hessian model at p unless already there."""
        if self._terms_p is not None and np.array_equal(p, self._terms_p):
            return
        self._project(p)
        _, jac, jte, ehe = self.res.terms(self._theta, with_hessian=_PROJECTED_EXACT)
        n_p = self._np
        m = dsyrk(1.0, jac.T, trans=0, lower=0)
        m[np.diag_indices(m.shape[0])] += self.lam
        model = _schur(m, n_p)
        if ehe is not None:
            m[self.res.hess_rows, self.res.hess_cols] += ehe
            exact = _schur(m, n_p)
            try:
                cho_factor(exact, check_finite=False)
                model = exact
            except np.linalg.LinAlgError:
                pass
        grad = jte[:n_p] + self.lam[:n_p] * self._p
        if self._terms_p is not None:
            self._adapt_damping(self._p - self._terms_p)
        self._gn, self.grad, self._f_terms = model, grad, self._f
        self.hess = model.copy()
        self.hess[np.diag_indices(n_p)] += self.damping * np.abs(np.diag(model))
        self._terms_p = self._p.copy()

    def _adapt_damping(self, step: np.ndarray) -> None:
        """Adapt c from the gain ratio ρ of the step from the previous evaluation point.

        ρ = actual decrease of φ / decrease predicted by the Gauss–Newton model there
        (``self._gn``, ``self.grad`` and φ still of the previous point); c shrinks by 3
        when ρ > 0.75 and grows by 4 when ρ < 0.25 (within :data:`_PROJECTED_DAMPING`).
        """
        pred = -(self.grad @ step + 0.5 * step @ (self._gn @ step))
        actual = self._f_terms - self._f
        if not pred > 0:
            return
        rho = actual / pred
        lo_ratio, hi_ratio = _PROJECTED_RATIOS
        _, c_min, c_max = _PROJECTED_DAMPING
        if rho > hi_ratio:
            self.damping = max(c_min, self.damping / 3.0)
        elif rho < lo_ratio:
            self.damping = min(c_max, self.damping * 4.0)

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """∇φ(p) = (Jᵀe)_p + λ_p p."""
        self.update(p)
        return self.grad


class ReducedLeastSquares:
    """The reduced problem of variable projection as a least-squares problem in p = (C, b).

    For the Levenberg–Marquardt solve (``method='lm'``). With the weights eliminated,
    w = w*(p) = argmin_w f(p, w) (ridge least squares: (HᵀH + diag λ_w) w = HᵀU, H the
    N×J node outputs), the reduced objective is φ(p) = ½‖r(p)‖² with the augmented residual
    ``r = [e; √λ_w w*; √λ_p p]`` (V; e = U − H w*), equal to the objective of eq. 15.
    Its exact Jacobian (Golub–Pereyra, by implicit differentiation of the normal
    equations) is::

        ∂w*/∂p = (HᵀH + diag λ_w)⁻¹ (B − Hᵀ A),   ∂e/∂p = −(A + H ∂w*/∂p)

    with A = ∂(H w)/∂p at fixed w (N×5J) and B_j = Σ_k e_k ∂H_kj/∂p (row j nonzero only
    in node j's five entries), from the hand-written derivatives of eq. 3
    (∂h/∂C_ji = h D_i / b_j², ∂h/∂b_j = h ‖D‖² / b_j³, D = x − C_j). Everything is numpy
    on the whole data set; :meth:`evaluate` keeps the pieces at p for :meth:`jacobian`.
    """

    def __init__(self, x: np.ndarray, u: np.ndarray, lam_diag: np.ndarray) -> None:
        self.x = np.ascontiguousarray(x, dtype=float)
        self._x2 = np.einsum("nk,nk->n", self.x, self.x)
        self.u = np.asarray(u, dtype=float)
        self.n_hidden = lam_diag.size // 6
        j = self.n_hidden
        self.lam_p = lam_diag[: 5 * j]
        self.lam_w = lam_diag[5 * j :]
        #: Entries of p = (C, b): 5J.
        self.size = 5 * j
        # θ position t of p's entries ← column order[t] of the feature-major Jacobian
        nodes, feats = np.divmod(np.arange(N_FEATURES * j), N_FEATURES)
        self._order = np.concatenate([feats * j + nodes, np.arange(N_FEATURES * j, 5 * j)])
        self._at: tuple[np.ndarray, ...] | None = None

    def evaluate(self, p: np.ndarray) -> float:
        """φ(p) = ½ Σ e² + ½ Σ λ θ² at θ = (p, w*(p)) (V²); keeps the pieces at p."""
        j = self.n_hidden
        c = p[: N_FEATURES * j].reshape(j, N_FEATURES)
        b = p[N_FEATURES * j :]
        # ‖x − C_j‖² = ‖x‖² − 2 x·C_j + ‖C_j‖² by one GEMM (≥ 0 against rounding)
        d2 = self._x2[:, None] - 2.0 * (self.x @ c.T) + np.einsum("jk,jk->j", c, c)
        np.maximum(d2, 0.0, out=d2)
        ib2 = 1.0 / (b * b)
        h = np.exp(-0.5 * ib2 * d2)
        gram = dsyrk(1.0, h.T, trans=0, lower=0)
        gram[np.diag_indices(j)] += self.lam_w + 1e-14 * max(float(np.trace(gram)), 1.0)
        try:
            factor = cho_factor(gram, lower=False, check_finite=False)
        except np.linalg.LinAlgError:
            factor = None
        w = self._solve_gram(factor, gram, h.T @ self.u)
        e = self.u - h @ w
        f = 0.5 * (float(e @ e) + float(self.lam_w @ (w * w)) + float(self.lam_p @ (p * p)))
        self._at = (np.array(p, dtype=float), c, b, ib2, d2, h, gram, factor, w, e)
        return f

    @staticmethod
    def _solve_gram(factor: Any, gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve (HᵀH + diag λ_w) z = rhs: Cholesky, or least squares if not definite."""
        if factor is not None:
            return cho_solve(factor, rhs, check_finite=False)
        return np.linalg.lstsq(np.triu(gram) + np.triu(gram, 1).T, rhs, rcond=None)[0]

    def theta(self) -> np.ndarray:
        """θ = (p, w*(p)) at the last evaluated p (a new array)."""
        if self._at is None:
            raise RuntimeError("evaluate(p) first")
        return np.concatenate([self._at[0], self._at[8]])

    def jacobian(self) -> tuple[np.ndarray, np.ndarray]:
        """Gradient ∇φ (5J) and Gauss–Newton matrix JᵣᵀJᵣ (5J×5J) at the last evaluated p.

        Jᵣ is the exact Jacobian of the augmented residual r (class notes).
        """
        if self._at is None:
            raise RuntimeError("evaluate(p) first")
        p, c, b, ib2, d2, h, gram, factor, w, e = self._at
        j, n = self.n_hidden, self.x.shape[0]
        nc = N_FEATURES * j
        hw = h * (w * ib2)
        eh = h * (e[:, None] * ib2)
        # A = ∂(H w)/∂p at fixed w, its C columns feature-major (feature i, node j: i J + j;
        # contiguous blocks), permuted to θ's row-major order at the end
        a = np.empty((n, 5 * j))
        for i in range(N_FEATURES):
            np.multiply(hw, self.x[:, i : i + 1] - c[:, i], out=a[:, i * j : (i + 1) * j])
        np.multiply(hw, d2 * (1.0 / b), out=a[:, nc:])
        # B_j = Σ_k e_k ∂H_kj/∂p: Σ_k eh_kj (x_ki − C_ji) and Σ_k eh_kj ‖D_kj‖² / b_j
        bmat = np.zeros((j, 5 * j))
        rows = np.arange(j)
        bc = (self.x.T @ eh).T - c * eh.sum(axis=0)[:, None]
        bmat[rows[:, None], j * np.arange(N_FEATURES) + rows[:, None]] = bc
        bmat[rows, nc + rows] = np.einsum("nj,nj->j", eh, d2) / b
        s_mat = h.T @ a
        dw = self._solve_gram(factor, gram, bmat - s_mat)
        # JᵣᵀJᵣ = (A + H ∂w*/∂p)ᵀ(A + H ∂w*/∂p) + ∂w*ᵀ diag λ_w ∂w*, expanded so that the
        # N×5J product H ∂w*/∂p is never formed (gram = HᵀH + diag λ_w)
        m = dsyrk(1.0, a.T, trans=0, lower=0)
        cross = s_mat.T @ dw
        m += cross + cross.T + dw.T @ ((np.triu(gram) + np.triu(gram, 1).T) @ dw)
        m = np.triu(m) + np.triu(m, 1).T  # exactly symmetric
        order = self._order
        m = m[np.ix_(order, order)]
        m[np.diag_indices(5 * j)] += self.lam_p
        # ∇φ = ∂f/∂p (∂f/∂w = 0 at w*) = −Aᵀe + λ_p p
        grad = self.lam_p * p - (a.T @ e)[order]
        return grad, m


class _UpperHessian(ca.Callback):
    """An IPOPT ``hess_lag`` callback: ``(x, p, lam_f, lam_g) -> upper triangle`` of n×n.

    Subclasses give the input sizes and :meth:`_hessian`, the full symmetric matrix at
    ``x`` for the objective factor σ and the constraint multipliers; its upper triangle is
    written straight into the nonzero buffer (no DM conversions).
    """

    def __init__(self, name: str, sizes: tuple[int, int, int, int]) -> None:
        ca.Callback.__init__(self)
        self._n = sizes[0]
        self._sizes = sizes
        self._sp = ca.Sparsity.upper(self._n)
        tri_r, tri_c = self._sp.get_triplet()
        self._tri = (np.asarray(tri_r), np.asarray(tri_c))
        self.construct(name, {})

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
        return self._sp

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: Any, res: Any) -> int:
        x = np.frombuffer(arg[0], dtype=np.float64)
        sigma = float(np.frombuffer(arg[2], dtype=np.float64)[0])
        lam_g = np.frombuffer(arg[3], dtype=np.float64) if self._sizes[3] else np.zeros(0)
        np.frombuffer(res[0], dtype=np.float64)[:] = self._hessian(x, sigma, lam_g)[self._tri]
        return 0

    def _hessian(self, x: np.ndarray, sigma: float, lam_g: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class ProjectedHessian(_UpperHessian):
    """IPOPT Hessian of the reduced problem (no constraints), upper triangle.

    σ times the damped Gauss–Newton Schur complement of :class:`ProjectedState`.
    """

    def __init__(self, state: ProjectedState) -> None:
        self._state = state
        super().__init__("rbf_projected_hessian", (state.size, 0, 1, 0))

    def _hessian(self, x: np.ndarray, sigma: float, lam_g: np.ndarray) -> np.ndarray:
        self._state.update(x)
        return sigma * self._state.hess


class Objective(ca.Callback):
    """f(θ) = ½ Σ e² + ½ Σ λ θ² for IPOPT, with its gradient as the Jacobian callback."""

    def __init__(self, state: LeastSquaresState | ProjectedState) -> None:
        ca.Callback.__init__(self)
        self._state = state
        self._n = state.size
        self._grad: _ObjectiveGradient | None = None
        self.construct("rbf_fit_objective", {})

    def get_n_in(self) -> int:
        """One input, θ."""
        return 1

    def get_n_out(self) -> int:
        """One output, the objective (V²)."""
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        """θ is a dense column."""
        return ca.Sparsity.dense(self._n, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        """Return a dense scalar: the objective."""
        return ca.Sparsity.dense(1, 1)

    def has_eval_buffer(self) -> bool:
        """Evaluate through buffers (no DM conversion)."""
        return True

    def eval_buffer(self, arg: Any, res: Any) -> int:
        """Write the objective at θ into the output buffer."""
        theta = np.frombuffer(arg[0], dtype=np.float64)
        np.frombuffer(res[0], dtype=np.float64)[0] = self._state.objective(theta)
        return 0

    def has_jacobian(self) -> bool:
        """Say that the gradient is supplied (the shared state's)."""
        return True

    def get_jacobian(self, name: str, inames: list[str], onames: list[str], opts: dict) -> Any:
        """Return the gradient callback (kept alive by this object)."""
        self._grad = _ObjectiveGradient(self._state, name, inames, onames, opts)
        return self._grad


class _ObjectiveGradient(ca.Callback):
    """Jacobian of :class:`Objective`: ``(θ, f) -> ∇fᵀ`` (1 × 6J)."""

    def __init__(
        self,
        state: LeastSquaresState | ProjectedState,
        name: str,
        inames: list[str],
        onames: list[str],
        opts: dict,
    ) -> None:
        ca.Callback.__init__(self)
        self._state = state
        self._n = state.size
        self._inames, self._onames = inames, onames
        self.construct(name, opts)

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return self._inames[i]

    def get_name_out(self, i: int) -> str:
        return self._onames[i]

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._n, 1) if i == 0 else ca.Sparsity.dense(1, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, self._n)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: Any, res: Any) -> int:
        theta = np.frombuffer(arg[0], dtype=np.float64)
        np.frombuffer(res[0], dtype=np.float64)[:] = self._state.gradient(theta)
        return 0


class LeastSquaresHessian(_UpperHessian):
    """IPOPT Lagrangian Hessian assembled from the least-squares structure (upper triangle).

    ``σ (JᵀJ + Σ_k e_k ∇²e_k + diag(λ)) + Σ_c λ_g,c ∇²U_n(x_c)`` with J the residual
    Jacobian (N×6J; JᵀJ by one BLAS ``syrk``), ∇²e_k = −∇²U_n(x_k) block diagonal and
    summed in the same compiled pass that gives e and J (shared with the gradient through
    :class:`LeastSquaresState`), and the constraint curvature from a compiled map over the
    constraint samples. With ``exact=False`` only the Gauss–Newton part is kept, plus a
    small Marquardt term c·diag(JᵀJ): without it IPOPT's line search takes steps of 1/256
    along the nearly flat directions of redundant nodes and stalls. The output is written
    straight into the upper-triangular nonzero buffer (no DM conversions).
    """

    def __init__(
        self,
        state: LeastSquaresState,
        x_cons: np.ndarray,
        n_p: int,
        exact: bool,
    ):
        self._state = state
        self._lam = state.lam
        n = state.lam.size
        self._exact = exact
        self._xw = np.zeros((x_cons.shape[0], N_FEATURES + 1))
        self._xw[:, :N_FEATURES] = x_cons
        n_hidden = n // 6
        if exact:
            self._rows, self._cols = hessian_pattern(n_hidden)
            self._cons = constraint_hessian_map(n_hidden) if x_cons.shape[0] else None
        super().__init__("rbf_least_squares_hessian", (n, n_p, 1, x_cons.shape[0]))

    def _hessian(self, x: np.ndarray, sigma: float, lam_g: np.ndarray) -> np.ndarray:
        st = self._state
        st.update(x)
        # upper triangle of JᵀJ (Jᵀ is F-contiguous: no copy)
        h = dsyrk(1.0, st.jac.T, trans=0, lower=0)
        if self._exact:
            h[self._rows, self._cols] += st.ehe
            h[np.diag_indices(self._n)] += self._lam
            h *= sigma
            if self._cons is not None and np.any(lam_g):
                self._xw[:, N_FEATURES] = lam_g
                h[self._rows, self._cols] += self._cons(x, self._xw)
        else:
            d = np.diag(h).copy()
            h[np.diag_indices(self._n)] += self._lam + _MARQUARDT_DAMPING * d
            h *= sigma
        return h
