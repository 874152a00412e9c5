"""Offline training of the RBF network: a bounded NLP solved by IPOPT (paper §II-B).

Problem (scaled features x_k, targets U_k in V, parameters θ = (C, b, w))::

    minimise    ½ Σ_k (U_k − U_n(x_k; θ))²  +  ½ Σ_g λ_g ‖θ_g‖²      (eq. 8, eq. 15's λ)
    subject to  b_min ≤ b_j ≤ b_max                                    (widths)
                u_lo ≤ U_n(x_k; θ) ≤ u_hi   for k in a constraint set   (output, V)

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
round restarts cold from θ (warm starts from unconverged multipliers left constrained
samples infeasible, 8e-4 V after four rounds of 40 iterations on a user plant). A cold
round after a converged one re-centred the iterate and needed hundreds of iterations; on a
250-sample problem with targets above the bound the cold-only scheme failed after a 1e-14
relative perturbation of the targets (max violation 3e-4 V after four rounds of 300
iterations), which this scheme fits (SSE 114.4–115.75 V²).

Measured (2 cores, the default set of ``benchmarks/bench_training.py``: N = 20,000, 15
nodes, 197 constraint samples, 500 iterations, least-squares Hessian). Before: 37 s on an
idle machine (74 ms/iteration: Hessian callback 54 ms — residual-Jacobian map 13 ms,
exact output Hessians 22 ms, JᵀJ 6.5 ms; MX gradient 25 ms and objective 9.5 ms; IPOPT's
own work ~6 ms; nlpsol build 1 s). With the other core busy the same code took 57–63 s
for 100 iterations: OpenBLAS's second thread (MUMPS's KKT solves, JᵀJ) busy-waited and
doubled the CPU time. After: 21.9–22.8 s (load average ≤ 2; 44–46 ms/iteration, one core;
``solver.stats()`` of a 25 s run: accepted-point pass with gradient 24 ms, trial-point
objective 7.4 ms per call (1.1 calls per iteration), Hessian callback (``syrk`` and
assembly) 6.9 ms, IPOPT's search direction 8.5 ms, constraint Jacobian 0.9 ms). The
iterates are those of the old code up to rounding (SSE after 100 iterations 12.835 V²
both); after 500 iterations the SSE is 5.97–6.05 V² depending on rounding (old 6.04 V²).
The SSE still falls ~2 % per 50 iterations at 500, so the iteration limit is kept.

Initialisation: seeded k-means++ centres refined by Lloyd iterations, widths from the
distances to the nearest centres clipped to the bounds, and weights by bounded linear least
squares (given C and b the output is linear in w).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg.blas import dsyrk
from scipy.optimize import lsq_linear

from piezo_opt.compiled import ChunkedMap, compile_function
from piezo_opt.rbf import N_FEATURES, pack_theta, rbf_forward, unpack_theta

__all__ = [
    "FitError",
    "FitReport",
    "fit_nlp",
    "initial_theta",
    "kmeans_plus_plus",
    "residual_jacobian_function",
]

_MAX_REFINE_ROUNDS = 3
_WARM_REFINEMENT = True
_VIOLATION_TOL_V = 1e-6
_MARQUARDT_DAMPING = 1e-4
#: Samples per compiled call of the per-sample terms (data sets with fewer: the small one).
_CHUNK = 500
_SMALL_CHUNK = 50
#: Compiled mapped functions of this process, by (name, kind, chunk, reduced outputs).
_COMPILED: dict[tuple[str, str, int, tuple[int, ...]], ca.Function] = {}
_COMPILED_MAPS: dict[tuple[str, str, int, tuple[int, ...]], ChunkedMap] = {}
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


# -- BLAS threads ----------------------------------------------------------------------------
_BLAS_THREAD_SYMBOLS = (
    ("openblas_get_num_threads", "openblas_set_num_threads"),
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
)


def _openblas_libraries() -> list[tuple[Callable[[], int], Callable[[int], None]]]:
    """(get, set) thread-count functions of every OpenBLAS in the process (Linux; else [])."""
    paths = {str(p) for p in Path(ca.__file__).parent.glob("libcasadi-tp-openblas.so*")}
    try:
        with open("/proc/self/maps") as fh:
            paths |= {line.split()[-1] for line in fh if "openblas" in line.lower()}
    except OSError:
        pass
    libs = []
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in _BLAS_THREAD_SYMBOLS:
            if hasattr(lib, get_name) and hasattr(lib, set_name):
                libs.append((getattr(lib, get_name), getattr(lib, set_name)))
                break
    return libs


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
    """Run the block with one OpenBLAS thread (numpy, scipy and CasADi's MUMPS), then restore.

    The matrices here are small (a KKT system of a few hundred rows, J of 6J columns):
    on 2 cores, OpenBLAS's extra thread bought nothing and its busy-waiting doubled the
    process's CPU time; with the other core loaded a fit took 1.7–2.3× longer.
    """
    libs = _openblas_libraries()
    saved = [get() for get, _ in libs]
    for _, set_threads in libs:
        set_threads(1)
    try:
        yield
    finally:
        for (_, set_threads), n in zip(libs, saved, strict=True):
            set_threads(int(n))


# -- initialisation -------------------------------------------------------------------------
def kmeans_plus_plus(
    x: np.ndarray, k: int, rng: np.random.Generator, n_lloyd: int = 20
) -> np.ndarray:
    """k-means++ seeding followed by Lloyd iterations.

    Parameters
    ----------
    x : numpy.ndarray, shape (N, d)
        Samples.
    k : int
        Number of centres.
    rng : numpy.random.Generator
        Random source (seeded by the caller).
    n_lloyd : int, default 20
        Lloyd iterations after seeding.

    Returns
    -------
    numpy.ndarray, shape (k, d)
        Centres.
    """
    n = x.shape[0]
    if n < k:
        raise ValueError(f"need at least n_hidden = {k} samples to place the centres, got {n}")
    centres = [x[rng.integers(n)]]
    d2 = np.sum((x - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        total = d2.sum()
        idx = rng.integers(n) if total <= 0 else rng.choice(n, p=d2 / total)
        centres.append(x[idx])
        d2 = np.minimum(d2, np.sum((x - x[idx]) ** 2, axis=1))
    c = np.array(centres)
    for _ in range(n_lloyd):
        labels = np.argmin(np.sum((x[:, None, :] - c[None]) ** 2, axis=2), axis=1)
        for j in range(k):
            members = x[labels == j]
            if members.size:
                c[j] = members.mean(axis=0)
    return c


def _hidden(x: np.ndarray, c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hidden-layer outputs h (N×J); ``rbf_forward`` with unit weights per column."""
    return np.column_stack([rbf_forward(x, c, b, np.eye(c.shape[0])[j]) for j in range(len(b))])


def initial_theta(
    x: np.ndarray,
    u: np.ndarray,
    n_hidden: int,
    width_bounds: tuple[float, float],
    rng: np.random.Generator,
    w_max_v: float = 1e3,
) -> np.ndarray:
    """Return initial parameters: k-means++ centres, neighbour-distance widths, LS weights.

    Parameters
    ----------
    x : numpy.ndarray, shape (N, 4)
        Scaled features.
    u : numpy.ndarray, shape (N,)
        Targets (V).
    n_hidden : int
        Hidden nodes J.
    width_bounds : tuple of float
        (b_min, b_max).
    rng : numpy.random.Generator
        Random source.
    w_max_v : float, default 1000
        Bound on |w_j| in the linear least-squares fit of the weights (V).

    Returns
    -------
    numpy.ndarray
        θ = [C, b, w].
    """
    c = kmeans_plus_plus(x, n_hidden, rng)
    if n_hidden > 1:
        d = np.sqrt(np.sum((c[:, None, :] - c[None]) ** 2, axis=2))
        np.fill_diagonal(d, np.inf)
        nearest = np.sort(d, axis=1)[:, : min(2, n_hidden - 1)].mean(axis=1)
    else:
        nearest = np.array([np.sqrt(np.sum(np.var(x, axis=0)))])
    b = np.clip(nearest, *width_bounds)
    h = _hidden(x, c, b)
    w = lsq_linear(h, u, bounds=(-w_max_v, w_max_v)).x
    return pack_theta(c, b, w)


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
    j_tot = n_hidden
    rows, cols = [], []
    for j in range(j_tot):
        cj = [4 * j + i for i in range(N_FEATURES)]
        bj, wj = 4 * j_tot + j, 5 * j_tot + j
        pairs = [(cj[i], cj[k]) for i in range(N_FEATURES) for k in range(i, N_FEATURES)]
        pairs += [(ci, bj) for ci in cj] + [(ci, wj) for ci in cj] + [(bj, bj), (bj, wj)]
        rows.extend(r for r, _ in pairs)
        cols.extend(c for _, c in pairs)
    return np.asarray(rows), np.asarray(cols)


def _theta_order(n_hidden: int) -> np.ndarray:
    """Positions in θ = [C row-major, b, w] of the per-node gradient entries of _node_terms."""
    j = n_hidden
    order = [
        idx
        for n in range(j)
        for idx in (4 * n, 4 * n + 1, 4 * n + 2, 4 * n + 3, 4 * j + n, 5 * j + n)
    ]
    return np.asarray(order)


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
        key = (fun.name(), kind, chunk, tuple(reduce))
        if key not in _COMPILED:
            mapped = fun.map(f"{fun.name()}_x{chunk}", "serial", chunk, [0], list(reduce))
            _COMPILED[key] = compile_function(mapped)
        self._fun = _COMPILED[key]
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
        np.dot(self._h[: self.n], theta[5 * self.n_hidden :], out=self._e)
        np.subtract(self._u, self._e, out=self._e)
        self._h_theta = np.array(theta, dtype=float)
        return self._e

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


class _Objective(ca.Callback):
    """f(θ) = ½ Σ e² + ½ Σ λ θ² for IPOPT, with its gradient as the Jacobian callback."""

    def __init__(self, state: _LeastSquaresState) -> None:
        ca.Callback.__init__(self)
        self._state = state
        self._n = state.lam.size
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
        self, state: _LeastSquaresState, name: str, inames: list[str], onames: list[str], opts: dict
    ) -> None:
        ca.Callback.__init__(self)
        self._state = state
        self._n = state.lam.size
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
    key = ("constraint_hessian", str(n_hidden), _SMALL_CHUNK, (0,))
    if key not in _COMPILED_MAPS:
        fun = output_hessian_function(n_hidden)[0]
        _COMPILED_MAPS[key] = ChunkedMap(fun, chunk=_SMALL_CHUNK, reduce=True)
    return _COMPILED_MAPS[key]


class _LeastSquaresHessian(ca.Callback):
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
        ca.Callback.__init__(self)
        self._state = state
        self._lam = state.lam
        self._n = state.lam.size
        self._exact = exact
        self._xw = np.zeros((x_cons.shape[0], N_FEATURES + 1))
        self._xw[:, :N_FEATURES] = x_cons
        n_hidden = self._n // 6
        if exact:
            self._rows, self._cols = _hessian_pattern(n_hidden)
            self._cons = _constraint_hessian_map(n_hidden) if x_cons.shape[0] else None
        sp = ca.Sparsity.upper(self._n)
        self._sp = sp
        tri_r, tri_c = sp.get_triplet()
        self._tri = (np.asarray(tri_r), np.asarray(tri_c))
        self._h = np.zeros((self._n, self._n))
        self._sizes = (self._n, n_p, 1, x_cons.shape[0])
        self.construct("rbf_least_squares_hessian", {})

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
        theta = np.frombuffer(arg[0], dtype=np.float64)
        sigma = float(np.frombuffer(arg[2], dtype=np.float64)[0])
        st = self._state
        st.update(theta)
        # upper triangle of JᵀJ (Jᵀ is F-contiguous: no copy)
        h = dsyrk(1.0, st.jac.T, trans=0, lower=0)
        if self._exact:
            h[self._rows, self._cols] += st.ehe
            h[np.diag_indices(self._n)] += self._lam
            h *= sigma
            lam_g = np.frombuffer(arg[3], dtype=np.float64)
            if self._cons is not None and np.any(lam_g):
                self._xw[:, N_FEATURES] = lam_g
                h[self._rows, self._cols] += self._cons(theta, self._xw)
        else:
            d = np.diag(h).copy()
            h[np.diag_indices(self._n)] += self._lam + _MARQUARDT_DAMPING * d
            h *= sigma
        np.frombuffer(res[0], dtype=np.float64)[:] = h[self._tri]
        return 0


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


def _solve(
    net: Any,
    x: np.ndarray,
    u: np.ndarray,
    cons_idx: np.ndarray,
    theta0: np.ndarray,
    residuals: _Residuals,
    progress: Callable[[int, float], None] | None,
    warm: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, str, bool, int, np.ndarray, np.ndarray]:
    """One IPOPT solve; returns (θ, status, success, iterations, λ_x, λ_g).

    ``warm`` = (λ_x, λ_g) of a previous solve (λ_g per row of ``cons_idx``, 0 for new rows)
    starts IPOPT from those multipliers with a small barrier parameter: a refinement round
    then continues from the previous optimum instead of re-centring away from it.
    """
    j = net.n_hidden
    n, m = x.shape[0], cons_idx.size
    n_th = 6 * j
    theta = ca.MX.sym("theta", n_th)
    c, b, w = unpack_theta(theta, j)
    lam = net.lambdas
    lam_diag = np.concatenate([np.full(4 * j, lam[0]), np.full(j, lam[1]), np.full(j, lam[2])])
    keep: list[Any] = []  # callbacks must outlive the solve
    if net.hessian == "exact":
        # CasADi differentiates the whole-matrix MX objective (data as parameters)
        n_p = N_FEATURES * n + n + N_FEATURES * m
        p = ca.MX.sym("p", n_p)
        xs = ca.reshape(p[: N_FEATURES * n], n, N_FEATURES)
        us = p[N_FEATURES * n : N_FEATURES * n + n]
        e = us - rbf_forward(xs, c, b, w)
        f = 0.5 * ca.sumsqr(e) + 0.5 * ca.sum1(ca.DM(lam_diag) * theta**2)
        pv = np.concatenate([x.ravel(order="F"), u, x[cons_idx].ravel(order="F")])
    else:
        # objective and gradient from the compiled per-sample terms (Python callbacks); only
        # the constraint samples are parameters of the NLP
        n_p = N_FEATURES * m
        p = ca.MX.sym("p", n_p)
        state = _LeastSquaresState(residuals, lam_diag, net.hessian == "least-squares")
        obj = _Objective(state)
        keep.append(obj)
        f = obj(theta)
        pv = x[cons_idx].ravel(order="F")
    xc = ca.reshape(p[n_p - N_FEATURES * m :], m, N_FEATURES)
    g = rbf_forward(xc, c, b, w)
    opts: dict[str, Any] = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": int(net.max_iter),
        "ipopt.tol": float(net.tol),
        "ipopt.acceptable_tol": max(1e-6, 100 * float(net.tol)),
        # the output bounds must hold to 1e-6 V on every sample, not IPOPT's default 1e-4
        "ipopt.constr_viol_tol": 1e-8,
        "ipopt.bound_relax_factor": 0.0,
    }
    if warm is not None:
        opts.update(_WARM_START_OPTIONS)
    if net.hessian in ("least-squares", "gauss-newton"):
        exact = net.hessian == "least-squares"
        hess = _LeastSquaresHessian(state, x[cons_idx], n_p, exact)
        keep.append(hess)
        opts["hess_lag"] = hess
        if not exact:
            # the watchdog's trial steps jump to objective values 1e4 times larger here
            opts["ipopt.watchdog_shortened_iter_trigger"] = 0
    elif net.hessian == "limited-memory":
        opts["ipopt.hessian_approximation"] = "limited-memory"
    if progress is not None:
        cb = _Progress({"x": n_th, "g": m, "p": n_p}, progress)
        keep.append(cb)
        opts["iteration_callback"] = cb
    solver = ca.nlpsol("rbf_fit", "ipopt", {"x": theta, "p": p, "f": f, "g": g}, opts)
    b_min, b_max = net.width_bounds
    lbx = np.full(n_th, -np.inf)
    ubx = np.full(n_th, np.inf)
    lbx[4 * j : 5 * j], ubx[4 * j : 5 * j] = b_min, b_max
    lo, hi = net.output_bounds
    args: dict[str, Any] = {"x0": theta0, "p": pv, "lbx": lbx, "ubx": ubx, "lbg": lo, "ubg": hi}
    if warm is not None:
        args["lam_x0"], args["lam_g0"] = warm
    sol = solver(**args)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    success = status in _USABLE_STATUS
    del keep
    return (
        np.asarray(sol["x"]).ravel(),
        status,
        success,
        int(stats.get("iter_count", 0)),
        np.asarray(sol["lam_x"]).ravel(),
        np.asarray(sol["lam_g"]).ravel(),
    )


def fit_nlp(
    net: Any,
    x: np.ndarray,
    u: np.ndarray,
    *,
    theta0: np.ndarray | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[np.ndarray, FitReport]:
    """Fit θ by IPOPT on scaled features ``x`` and targets ``u`` (V).

    Parameters
    ----------
    net : RBFNetwork
        Supplies the hyper-parameters (nodes, bounds, λ, Hessian, tolerances, seed, starts).
    x : numpy.ndarray, shape (N, 4)
        Scaled features.
    u : numpy.ndarray, shape (N,)
        Targets (V).
    theta0 : numpy.ndarray, optional
        Starting θ (warm start, one start); default the seeded initialisation of
        :func:`initial_theta`, ``net.n_starts`` times.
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
    with _single_threaded_blas():
        return _fit_nlp(net, x, u, theta0, progress, t0)


def _fit_nlp(
    net: Any,
    x: np.ndarray,
    u: np.ndarray,
    theta0: np.ndarray | None,
    progress: Callable[[int, float], None] | None,
    t0: float,
) -> tuple[np.ndarray, FitReport]:
    """Body of :func:`fit_nlp` (``t0``: its start, ``time.perf_counter`` s)."""
    residuals = _Residuals(net.n_hidden, x, u)
    lo, hi = net.output_bounds
    best: tuple[float, np.ndarray, str, bool, int, int] | None = None
    total_iter = 0
    n_starts = 1 if theta0 is not None else max(1, int(net.n_starts))
    for start in range(n_starts):
        if theta0 is not None:
            theta = np.array(theta0, dtype=float)
            if theta.shape != (6 * net.n_hidden,) or not np.all(np.isfinite(theta)):
                raise ValueError(f"theta0 must be {6 * net.n_hidden} finite values")
        else:
            rng = np.random.default_rng([int(net.seed), start])
            theta = initial_theta(x, u, net.n_hidden, tuple(net.width_bounds), rng)
        cons_idx = _constraint_subset(x, u, int(net.constraint_samples))
        warm = None
        for _round in range(_MAX_REFINE_ROUNDS + 1):
            theta, status, success, iters, lam_x, lam_g = _solve(
                net, x, u, cons_idx, theta, residuals, progress, warm
            )
            total_iter += iters
            if not success:
                break
            un = u - residuals.residuals(theta)
            viol = np.maximum(lo - un, un - hi)
            bad = np.flatnonzero(viol > _VIOLATION_TOL_V)
            if bad.size == 0:
                break
            worst = bad[np.argsort(viol[bad])[::-1][: max(50, cons_idx.size // 10)]]
            new_idx = np.union1d(cons_idx, worst)
            warm = None
            if _WARM_REFINEMENT and status in _CONVERGED_STATUS:
                # only from a converged solve: after an iteration limit the multipliers
                # and a small barrier parameter left constrained samples infeasible
                lam_g_new = np.zeros(new_idx.size)
                lam_g_new[np.searchsorted(new_idx, cons_idx)] = lam_g
                warm = (lam_x, lam_g_new)
            cons_idx = new_idx
        e = residuals.residuals(theta)
        sse = float(e @ e)
        if best is None or (success and (not best[3] or sse < best[0])):
            best = (sse, theta, status, success, total_iter, cons_idx.size)
    sse, theta, status, success, _, n_cons = best
    un = u - residuals.residuals(theta)
    max_viol = float(max(0.0, np.max(lo - un), np.max(un - hi)))
    report = FitReport(
        solver="ipopt",
        status=status,
        success=success and max_viol <= _VIOLATION_TOL_V,
        converged=status in _CONVERGED_STATUS,
        iterations=total_iter,
        sse=sse,
        rms_v=math.sqrt(sse / x.shape[0]),
        max_violation_v=max_viol,
        wall_time_s=time.perf_counter() - t0,
        n_samples=int(x.shape[0]),
        n_constraint_samples=int(n_cons),
        hessian=str(net.hessian),
    )
    if not success:
        raise FitError("IPOPT failed", report)
    if max_viol > _VIOLATION_TOL_V:
        raise FitError("output bounds still violated after refinement", report)
    return theta, report
