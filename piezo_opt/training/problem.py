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
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.blas import dsyrk

from piezo_opt.compiled import ChunkedMap, compile_function, memoize
from piezo_opt.paper import U_RANGE_V
from piezo_opt.rbf.core import (
    N_FEATURES,
    node_positions,
    per_group,
    rbf_forward,
    theta_slices,
    unpack_theta,
)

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
        :class:`_ProjectedState`), then the full-space NLP only if the output bounds are
        violated — faster to a low SSE, but at λ = 1e-6 its weights grow large and partly
        cancel, and the network extrapolates worse (docs/design.md §7). 'lm': the same
        reduced problem solved by Levenberg–Marquardt with its exact Jacobian
        (:class:`_ReducedLeastSquares`), the same fallback.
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


_MARQUARDT_DAMPING = 1e-4


#: Marquardt term c·diag of the reduced (variable projection) Gauss–Newton Hessian: its
#: start, range and the gain ratios that adapt it between iterations (Levenberg–Marquardt).
_PROJECTED_DAMPING = (1e-4, 1e-9, 1e2)
_PROJECTED_RATIOS = (0.25, 0.75)


#: Samples per compiled call of the per-sample terms (data sets with fewer: the small one).
_CHUNK = 500


_SMALL_CHUNK = 50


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


def _node_terms(
    theta: ca.SX, x: ca.SX, n_hidden: int, h_in: ca.SX | None = None
) -> list[dict[str, Any]]:
    """Per-node pieces of U_n(x; θ) and its gradient, written out by hand (SX).

    For node j with D = x − C_j, d² = ‖D‖², q = d²/b_j², h = exp(−q/2) and t = w_j h / b_j²:
    U_n = Σ_j w_j h, ∂U_n/∂C_ji = t D_i, ∂U_n/∂b_j = t d² / b_j, ∂U_n/∂w_j = h. Each entry
    holds the gradient in the order (C_j0..C_j3, b_j, w_j) and the pieces that
    :func:`_weighted_hessian` reuses. ``h_in`` (J), if given, supplies the node outputs h
    already computed at the same θ and x (the exponentials are most of the cost).
    """
    c, b, w = unpack_theta(theta, n_hidden)
    nodes = []
    for j in range(n_hidden):
        d = [x[i] - c[j, i] for i in range(N_FEATURES)]
        d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + d[3] * d[3]
        ib = 1.0 / b[j]
        ib2 = ib * ib
        h = ca.exp(-0.5 * d2 * ib2) if h_in is None else h_in[j]
        wh = w[j] * h
        t = wh * ib2
        td2ib = t * d2 * ib
        nodes.append(
            {
                "u": wh,
                "grad": [t * d[0], t * d[1], t * d[2], t * d[3], td2ib, h],
                "d": d,
                "q": d2 * ib2,
                "ib": ib,
                "ib2": ib2,
                "h": h,
                "t": t,
            }
        )
    return nodes


def _weighted_hessian(nodes: list[dict[str, Any]], omega: ca.SX) -> list[ca.SX]:
    """Nonzeros of ω·∇²U_n in the order of :func:`_hessian_pattern` (SX).

    The nonzero second derivatives of node j (∂²/∂w_j² = 0)::

        ∂²/∂C_ji∂C_jk = t (D_i D_k / b_j² − δ_ik)    ∂²/∂C_ji∂b_j = t D_i (q − 2) / b_j
        ∂²/∂b_j²      = t q (q − 3)                   ∂²/∂C_ji∂w_j = h D_i / b_j²
        ∂²/∂b_j∂w_j   = h q / b_j

    with the weight ω folded in first (about 60 operations per node, against about 170
    for ``ca.hessian`` of the same output).
    """
    out = []
    for nd in nodes:
        d, q, ib, ib2 = nd["d"], nd["q"], nd["ib"], nd["ib2"]
        wt = omega * nd["t"]
        oh = omega * nd["h"]
        wh2 = oh * ib2
        p = [wt * ib2 * di for di in d]
        for i in range(N_FEATURES):
            for k in range(i, N_FEATURES):
                out.append(p[i] * d[k] - wt if i == k else p[i] * d[k])
        wcb = wt * (q - 2.0) * ib
        out.extend(wcb * di for di in d)
        out.extend(wh2 * di for di in d)
        out.append(wt * q * (q - 3.0))
        out.append(oh * q * ib)
    return out


def _hessian_pattern(n_hidden: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions (row ≤ col) in θ = [C row-major, b, w] of :func:`_weighted_hessian`'s output."""
    rows, cols = [], []
    for pos in node_positions(n_hidden).tolist():
        cj, bj, wj = pos[:N_FEATURES], pos[N_FEATURES], pos[N_FEATURES + 1]
        pairs = [(cj[i], cj[k]) for i in range(N_FEATURES) for k in range(i, N_FEATURES)]
        pairs += [(ci, bj) for ci in cj] + [(ci, wj) for ci in cj] + [(bj, bj), (bj, wj)]
        rows.extend(r for r, _ in pairs)
        cols.extend(c for _, c in pairs)
    return np.asarray(rows), np.asarray(cols)


def _theta_order(n_hidden: int) -> np.ndarray:
    """Positions in θ = [C row-major, b, w] of the per-node gradient entries of _node_terms."""
    return node_positions(n_hidden).ravel()


def output_hessian_function(n_hidden: int) -> tuple[ca.Function, np.ndarray, np.ndarray]:
    """Weighted per-sample Hessian of the network output, ``(theta, [x; ω]) -> ω·∇²U_n``.

    ∇²U_n(x; θ) is block diagonal (node j's C_j, b_j, w_j do not meet other nodes'), so its
    upper triangle has only 20 J structural nonzeros (∂²U_n/∂w_j² = 0); the function returns
    them, from the hand-written derivatives of :func:`_node_terms`.

    Returns
    -------
    fun : casadi.Function
        The weighted Hessian nonzeros.
    rows, cols : numpy.ndarray of int
        Positions of those nonzeros in the (6J × 6J) upper triangle (row ≤ col).
    """
    theta = ca.SX.sym("theta", 6 * n_hidden)
    xw = ca.SX.sym("xw", N_FEATURES + 1)
    exprs = _weighted_hessian(_node_terms(theta, xw, n_hidden), xw[N_FEATURES])
    rows, cols = _hessian_pattern(n_hidden)
    fun = ca.Function(
        f"rbf_output_hessian_{n_hidden}",
        [theta, xw],
        [ca.vertcat(*exprs)],
        ["theta", "xw"],
        ["w_hess_nz"],
    )
    return fun, rows, cols


def least_squares_terms_function(
    n_hidden: int, with_hessian: bool = True
) -> tuple[ca.Function, np.ndarray, np.ndarray]:
    """Per-sample least-squares terms, ``(theta, [x; U; s], h) -> (e, ∂e/∂θ, s·e·∂e/∂θ, s·e·∇²e)``.

    ``e = U − U_n(x; θ)`` (V); ``∂e/∂θ`` has 6J entries in θ order; summed over the samples,
    ``s·e·∂e/∂θ`` is the gradient Jᵀe of ½ Σ e²; the last output is the residual-weighted
    Hessian nonzeros ``s·e·∇²e = −s·e·∇²U_n`` (20 J entries, positions ``rows``, ``cols``),
    whose sum is the second-order part of the Hessian of ½ Σ e². ``s`` is a sample weight
    (1 for data, 0 for padding); ``h`` are the J node outputs at (θ, x), from
    :func:`node_exponent_function` (exponentiated). With ``with_hessian=False`` the last
    output is left out.

    Returns
    -------
    fun : casadi.Function
        The per-sample terms (SX).
    rows, cols : numpy.ndarray of int
        Positions of the Hessian nonzeros in the (6J × 6J) upper triangle.
    """
    theta = ca.SX.sym("theta", 6 * n_hidden)
    xus = ca.SX.sym("xus", N_FEATURES + 2)
    h = ca.SX.sym("h", n_hidden)
    nodes = _node_terms(theta, xus, n_hidden, h)
    un = 0
    for node in nodes:
        un = un + node["u"]
    e = xus[N_FEATURES] - un
    grad = [None] * (6 * n_hidden)
    for pos, ex in zip(
        _theta_order(n_hidden), (g for nd in nodes for g in nd["grad"]), strict=True
    ):
        grad[pos] = -ex
    jac = ca.vertcat(*grad)
    outs = [e, jac, (xus[N_FEATURES + 1] * e) * jac]
    names = ["e", "jac", "e_jac"]
    rows, cols = _hessian_pattern(n_hidden)
    if with_hessian:
        # Σ e ∇²e = −Σ e ∇²U_n: weight ω = −s e
        outs.append(ca.vertcat(*_weighted_hessian(nodes, -xus[N_FEATURES + 1] * e)))
        names.append("e_hess_e_nz")
    name = f"rbf_ls_terms_{n_hidden}" if with_hessian else f"rbf_ls_jac_{n_hidden}"
    fun = ca.Function(name, [theta, xus, h], outs, ["theta", "xus", "h"], names)
    return fun, rows, cols


def node_exponent_function(n_hidden: int) -> ca.Function:
    """Per-sample exponents of the hidden nodes, ``(theta, [x; U; s]) -> a``.

    ``a_j = −‖x − C_j‖² / (2 b_j²)``, so that h_j = exp(a_j) (eq. 3); ``U`` and ``s`` are
    unused. The exponentials are taken in numpy, whose vectorised ``exp`` is about ten times
    faster than the scalar ``exp`` the generated C code calls.
    """
    theta = ca.SX.sym("theta", 6 * n_hidden)
    xus = ca.SX.sym("xus", N_FEATURES + 2)
    c, b, _ = unpack_theta(theta, n_hidden)
    a = []
    for j in range(n_hidden):
        d = [xus[i] - c[j, i] for i in range(N_FEATURES)]
        d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + d[3] * d[3]
        ib = 1.0 / b[j]
        a.append(-0.5 * d2 * (ib * ib))
    return ca.Function(
        f"rbf_node_exponent_{n_hidden}", [theta, xus], [ca.vertcat(*a)], ["theta", "xus"], ["a"]
    )


class _ChunkedOutputs:
    """A compiled per-sample function mapped over fixed chunks, writing into whole arrays.

    ``fun(theta, a_k, b_k, ...)``: θ is shared, the other inputs are rows of the arrays in
    ``data`` (C-contiguous, a whole number of chunks). The per-sample outputs of every chunk
    go straight into row slices of preallocated arrays (``Function.buffer`` re-pointed per
    chunk, no copies); an output listed in ``reduce`` is summed over the chunk by the
    compiled map and over the chunks in numpy.
    """

    def __init__(
        self,
        fun: ca.Function,
        data: list[np.ndarray],
        chunk: int,
        reduce: tuple[int, ...],
        kind: str = "",
    ):
        self.chunk = chunk
        self.n_chunks = data[0].shape[0] // chunk
        n_out = fun.n_out()
        # the compiled map is kept per process: code generation and hashing take ~0.1 s
        self._fun = memoize(
            "training",
            ("map", fun.name(), kind, chunk, tuple(reduce)),
            lambda: compile_function(
                fun.map(f"{fun.name()}_x{chunk}", "serial", chunk, [0], list(reduce))
            ),
        )
        self._reduce = reduce
        self._theta = np.zeros(fun.size1_in(0))
        self._data = data
        self.out = [
            np.zeros((self.n_chunks, fun.size1_out(i)))
            if i in reduce
            else np.zeros((data[0].shape[0], fun.size1_out(i)))
            for i in range(n_out)
        ]
        self._buf, self._eval = self._fun.buffer()
        self._buf.set_arg(0, memoryview(self._theta))

    def __call__(self, theta: np.ndarray) -> list[np.ndarray]:
        self._theta[:] = theta
        buf, chunk = self._buf, self.chunk
        for k in range(self.n_chunks):
            rows = slice(k * chunk, (k + 1) * chunk)
            for i, arr in enumerate(self._data, start=1):
                buf.set_arg(i, memoryview(arr[rows]))
            for i, arr in enumerate(self.out):
                buf.set_res(i, memoryview(arr[k] if i in self._reduce else arr[rows]))
            self._eval()
        return [arr.sum(axis=0) if i in self._reduce else arr for i, arr in enumerate(self.out)]


class _Residuals:
    """Residuals e (N), Jacobian ∂e/∂θ (N×6J) and Hessian terms of a data set, compiled.

    The data are stored once, padded to a whole number of chunks (padding rows repeat the
    last sample with weight 0). Each kind of evaluation has its own compiled function and
    output arrays, created on first use: ``residuals`` (e and the node outputs h),
    ``__call__`` (e, J) and ``terms`` (e, J, Jᵀe and Σ e ∇²e); the last two reuse h from a
    ``residuals`` pass at the same θ (IPOPT evaluates f at a trial point, then ∇f and the
    Hessian there once it is accepted), or run one first.
    """

    def __init__(
        self, n_hidden: int, x: np.ndarray, u: np.ndarray, chunk: int | None = None
    ) -> None:
        self.n_hidden = int(n_hidden)
        self.n = int(x.shape[0])
        # two chunk sizes, so that data sets of any size share the compiled functions
        chunk = int(chunk or (_CHUNK if self.n >= _CHUNK else _SMALL_CHUNK))
        n_pad = -(-self.n // chunk) * chunk
        data = np.empty((n_pad, N_FEATURES + 2))
        data[: self.n, :N_FEATURES] = x
        data[: self.n, N_FEATURES] = u
        data[: self.n, N_FEATURES + 1] = 1.0
        data[self.n :] = data[self.n - 1]
        data[self.n :, N_FEATURES + 1] = 0.0
        self._data = data
        self._u = np.array(u, dtype=float)
        self._h = np.zeros((n_pad, self.n_hidden))
        self._e = np.zeros(self.n)
        self._chunk = chunk
        self._evals: dict[str, _ChunkedOutputs] = {}
        self._h_theta: np.ndarray | None = None
        self.hess_rows = self.hess_cols = np.zeros(0, dtype=int)

    def _get(self, kind: str) -> _ChunkedOutputs:
        ev = self._evals.get(kind)
        if ev is None:
            if kind == "e":
                fun, data, reduce = node_exponent_function(self.n_hidden), [self._data], ()
            else:
                fun, self.hess_rows, self.hess_cols = least_squares_terms_function(
                    self.n_hidden, with_hessian=kind == "terms"
                )
                reduce = (2, 3) if kind == "terms" else (2,)
                data = [self._data, self._h]
            ev = self._evals[kind] = _ChunkedOutputs(fun, data, self._chunk, reduce, kind)
        return ev

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        """Residuals ``e = U − U_n`` (V) at θ (a view of an internal buffer).

        The node outputs h = exp(a) are kept for the Jacobian and Hessian passes at θ.
        """
        np.exp(self._get("e")(theta)[0], out=self._h)
        np.dot(self._h[: self.n], theta[theta_slices(self.n_hidden)[2]], out=self._e)
        np.subtract(self._u, self._e, out=self._e)
        self._h_theta = np.array(theta, dtype=float)
        return self._e

    def project_weights(self, p: np.ndarray, lam_w: np.ndarray) -> np.ndarray:
        """θ = (p, w*) with the weights w* solved exactly for the centres and widths ``p``.

        ``p`` holds the first 5J entries of θ (C row-major, b). With them fixed the output
        is linear in w, U_n = H w (H the N×J node outputs), and
        ``w* = argmin ½‖U − H w‖² + ½ Σ λ_w w²`` solves (HᵀH + diag λ_w) w = HᵀU (Cholesky;
        a ridge at rounding level keeps it definite when λ_w = 0). The residuals and node
        outputs at θ are kept for the Jacobian pass.
        """
        j = self.n_hidden
        theta = np.zeros(6 * j)
        theta[: 5 * j] = p
        np.exp(self._get("e")(theta)[0], out=self._h)
        h = self._h[: self.n]
        gram = dsyrk(1.0, h.T, trans=0, lower=0)
        gram[np.diag_indices(j)] += lam_w + 1e-14 * max(float(np.trace(gram)), 1.0)
        rhs = h.T @ self._u
        try:
            w = cho_solve(cho_factor(gram, lower=False, check_finite=False), rhs)
        except np.linalg.LinAlgError:
            w = np.linalg.lstsq(np.triu(gram) + np.triu(gram, 1).T, rhs, rcond=None)[0]
        theta[5 * j :] = w
        np.dot(h, w, out=self._e)
        np.subtract(self._u, self._e, out=self._e)
        self._h_theta = theta.copy()
        return theta

    def node_outputs(self, theta: np.ndarray) -> np.ndarray:
        """Node outputs h_j(x_k) at θ, a new (N, J) array (U_n = h @ w, V)."""
        self.residuals(theta)
        return self._h[: self.n].copy()

    def _node_outputs_at(self, theta: np.ndarray) -> None:
        """Make sure the stored node outputs h are those at θ."""
        if self._h_theta is None or not np.array_equal(theta, self._h_theta):
            self.residuals(theta)

    def __call__(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (N) and their Jacobian (N×6J, C-contiguous) at θ (internal buffers)."""
        ev = self._get("jac")
        self._node_outputs_at(theta)
        e, jac, _ = ev(theta)
        return e[: self.n, 0], jac[: self.n]

    def terms(
        self, theta: np.ndarray, with_hessian: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Residuals, Jacobian, Jᵀe and (``with_hessian``) the nonzeros of Σ_k e_k ∇²e_k.

        The Hessian nonzeros sit at ``hess_rows``, ``hess_cols``; without them it is None.
        """
        ev = self._get("terms" if with_hessian else "jac")
        self._node_outputs_at(theta)
        if with_hessian:
            e, jac, jte, ehe = ev(theta)
        else:
            (e, jac, jte), ehe = ev(theta), None
        return e[: self.n, 0], jac[: self.n], jte, ehe


class _LeastSquaresState:
    """Objective, gradient and Hessian pieces at the last θ, shared by the IPOPT callbacks.

    IPOPT asks for ∇f and the Hessian of the Lagrangian at the same (accepted) iterate; both
    come from one pass over the data (e, J and Σ e ∇²e), kept until θ changes.
    """

    def __init__(self, residuals: _Residuals, lam_diag: np.ndarray, with_hessian: bool) -> None:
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


class _ProjectedState:
    """The reduced problem of variable projection, shared by its IPOPT callbacks.

    The variable is p = (C, b), the first 5J entries of θ; the weights are eliminated,
    w = w*(p) (:meth:`_Residuals.project_weights`). The reduced objective
    φ(p) = f(p, w*(p)) = ½ Σ e² + ½ Σ λ θ² (V²) has the gradient ∇φ = (Jᵀe)_p + λ_p p
    (∂f/∂w = 0 at w*), and its Hessian is the Schur complement M_pp − M_pw M_ww⁻¹ M_wp
    of the full-space Hessian M = JᵀJ + Σ e ∇²e + diag λ at (p, w*) where that is positive
    definite, else of its Gauss–Newton part JᵀJ + diag λ (the Hessian of the reduced
    Gauss–Newton model), plus a Marquardt term c·diag whose factor c is adapted as in
    Levenberg–Marquardt: from the ratio of the actual to the predicted decrease of the
    step IPOPT took to reach the point. Evaluations are kept until p changes.
    """

    def __init__(self, residuals: _Residuals, lam_diag: np.ndarray) -> None:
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


class _ReducedLeastSquares:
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


class _ProjectedHessian(_UpperHessian):
    """IPOPT Hessian of the reduced problem (no constraints), upper triangle.

    σ times the damped Gauss–Newton Schur complement of :class:`_ProjectedState`.
    """

    def __init__(self, state: _ProjectedState) -> None:
        self._state = state
        super().__init__("rbf_projected_hessian", (state.size, 0, 1, 0))

    def _hessian(self, x: np.ndarray, sigma: float, lam_g: np.ndarray) -> np.ndarray:
        self._state.update(x)
        return sigma * self._state.hess


class _Objective(ca.Callback):
    """f(θ) = ½ Σ e² + ½ Σ λ θ² for IPOPT, with its gradient as the Jacobian callback."""

    def __init__(self, state: _LeastSquaresState | _ProjectedState) -> None:
        ca.Callback.__init__(self)
        self._state = state
        self._n = state.size
        self._grad: _ObjectiveGradient | None = None
        self.construct("rbf_fit_objective", {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._n, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, 1)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: Any, res: Any) -> int:
        theta = np.frombuffer(arg[0], dtype=np.float64)
        np.frombuffer(res[0], dtype=np.float64)[0] = self._state.objective(theta)
        return 0

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name: str, inames: list[str], onames: list[str], opts: dict) -> Any:
        self._grad = _ObjectiveGradient(self._state, name, inames, onames, opts)
        return self._grad


class _ObjectiveGradient(ca.Callback):
    """Jacobian of :class:`_Objective`: ``(θ, f) -> ∇fᵀ`` (1 × 6J)."""

    def __init__(
        self,
        state: _LeastSquaresState | _ProjectedState,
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


def _constraint_hessian_map(n_hidden: int) -> ChunkedMap:
    """Compiled Σ_c ω_c ∇²U_n(x_c) over constraint samples (one per J and process)."""
    return memoize(
        "training",
        ("constraint_hessian", n_hidden, _SMALL_CHUNK),
        lambda: ChunkedMap(output_hessian_function(n_hidden)[0], chunk=_SMALL_CHUNK, reduce=True),
    )


class _LeastSquaresHessian(_UpperHessian):
    """IPOPT Lagrangian Hessian assembled from the least-squares structure (upper triangle).

    ``σ (JᵀJ + Σ_k e_k ∇²e_k + diag(λ)) + Σ_c λ_g,c ∇²U_n(x_c)`` with J the residual
    Jacobian (N×6J; JᵀJ by one BLAS ``syrk``), ∇²e_k = −∇²U_n(x_k) block diagonal and
    summed in the same compiled pass that gives e and J (shared with the gradient through
    :class:`_LeastSquaresState`), and the constraint curvature from a compiled map over the
    constraint samples. With ``exact=False`` only the Gauss–Newton part is kept, plus a
    small Marquardt term c·diag(JᵀJ): without it IPOPT's line search takes steps of 1/256
    along the nearly flat directions of redundant nodes and stalls. The output is written
    straight into the upper-triangular nonzero buffer (no DM conversions).
    """

    def __init__(
        self,
        state: _LeastSquaresState,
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
            self._rows, self._cols = _hessian_pattern(n_hidden)
            self._cons = _constraint_hessian_map(n_hidden) if x_cons.shape[0] else None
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
        self.residuals = _Residuals(self.n_hidden, x, u)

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

    def least_squares_state(self, with_hessian: bool) -> _LeastSquaresState:
        """Shared objective, gradient and Hessian pieces for the IPOPT callbacks."""
        return _LeastSquaresState(self.residuals, self.lam_diag, with_hessian)

    def reduced_least_squares(self) -> _ReducedLeastSquares:
        """Return the reduced problem over p = (C, b) as least squares (Levenberg–Marquardt)."""
        return _ReducedLeastSquares(self.x, self.u, self.lam_diag)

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

    def projected_state(self) -> _ProjectedState:
        """Shared pieces of the reduced (variable projection) problem over p = (C, b)."""
        return _ProjectedState(self.residuals, self.lam_diag)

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
