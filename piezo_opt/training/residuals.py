"""Compiled per-sample terms of the offline fit: residuals, Jacobian, second-order terms.

The residual e_k = U_k − U_n(x_k; θ) (V) of every sample, its Jacobian ∂e/∂θ and the
block-diagonal Σ e ∇²e term, as CasADi functions compiled to C (cached on disk) and mapped
over chunks of samples; :class:`Residuals` evaluates them on one data set straight into numpy
arrays. Shared by the NLP (:mod:`piezo_opt.training.problem`), its solves and the paper's
gradient descent (:mod:`piezo_opt.training.gradient_descent`).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.blas import dsyrk

from piezo_opt.compiled import ChunkedMap, compile_function, memoize
from piezo_opt.rbf.core import (
    N_FEATURES,
    node_positions,
    rbf_forward,
    theta_slices,
    unpack_theta,
)

__all__ = [
    "SMALL_CHUNK",
    "Residuals",
    "constraint_hessian_map",
    "hessian_pattern",
    "least_squares_terms_function",
    "node_exponent_function",
    "output_hessian_function",
    "residual_jacobian_function",
]


#: Samples per compiled call of the per-sample terms (data sets with fewer: the small one).
_CHUNK = 500


#: Samples per compiled call of the constraint terms and of small data sets.
SMALL_CHUNK = 50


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
    """Nonzeros of ω·∇²U_n in the order of :func:`hessian_pattern` (SX).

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


def hessian_pattern(n_hidden: int) -> tuple[np.ndarray, np.ndarray]:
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
    rows, cols = hessian_pattern(n_hidden)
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
    rows, cols = hessian_pattern(n_hidden)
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


class Residuals:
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
        chunk = int(chunk or (_CHUNK if self.n >= _CHUNK else SMALL_CHUNK))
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


def constraint_hessian_map(n_hidden: int) -> ChunkedMap:
    """Compiled Σ_c ω_c ∇²U_n(x_c) over constraint samples (one per J and process)."""
    return memoize(
        "training",
        ("constraint_hessian", n_hidden, SMALL_CHUNK),
        lambda: ChunkedMap(output_hessian_function(n_hidden)[0], chunk=SMALL_CHUNK, reduce=True),
    )
