"""Online learning of the RBF feedforward (paper §II-C): the update law and its evaluators.

The update law
--------------
For one sample with scaled features x (the network's input space, where the centres C
and widths b live), target control U (V) and parameters θ = [C (J×4, row-major), b, w]::

    U_n   = Σ_j w_j exp(−‖x − C_j‖² / (2 b_j²))                       (eqs. 3, 7)
    E_l   = ½ (U − U_n)²  +  ½ Σ_g λ_g ‖θ_g‖²,   g ∈ {C, b, w}          (eq. 15)
    θ⁺    = P( θ − η ⊙ ∇_θ E_l )                                      (eqs. 16–21, descent)

with one learning rate η_g and one regularisation λ_g per group and P the projection of
the widths onto [b_min, b_max] (default [0.05, 2]). Where the paper differs:

* the gradient is CasADi's exact AD gradient, so it includes the factor h_j that eq. 10
  and eq. 16 omit and has the right signs;
* the step *descends*: eqs. 19–21 add η·Δ while eq. 18's Δ is a gradient of E_l, which
  would ascend the regulariser (docs/design.md §5);
* b ∈ [0, 2] becomes [b_min, 2] with b_min > 0, since b = 0 is a singularity of eq. 3;
* U_n (returned for the sample, computed with the parameters *before* the step) is
  saturated to the output bounds [0, 10] V.

The per-run form sums the data term of eqs. 16–18 over the N samples of a run (a CasADi
``map`` with a sum reduction) and adds λ ⊙ θ once, then takes the same step. Note the
scale: a per-sample law applies λ at every sample, a per-run law once per run.

Feature scaling: the law takes *scaled* features x = scaler(X), not raw r, v, a, jerk.
The scaling is the fitted :class:`~piezo_opt.rbf.scaler.FeatureScaler` of the model; on a
controller it is computed once per sample by :func:`feedforward_function` (raw features
and the 8 scaling constants in, the saturated feedforward and the scaled x out), and the
same x is passed to the update. So one compiled update law serves every model, and the
(comparatively expensive) compression of the scaling is not paid twice.

Safety: if any input or any result is not finite, the parameters are returned unchanged,
bit for bit, and ``status`` says why: :data:`STATUS_OK` = 0;
:data:`STATUS_NONFINITE_INPUT` = 1 for a NaN or ±inf in the sample or the settings (x, U,
η, λ); :data:`STATUS_NONFINITE_RESULT` = 2 for a NaN or ±inf in the parameters θ or in the
step θ − η ⊙ ∇E_l or U_n. (θ needs no test of its own: a non-finite θ_i makes the step's
entry i non-finite.) U_n is 0 V when it is itself not finite. The finiteness test is exact
(a scaled sum, see ``_all_finite``); in the generated C the law does nothing but
arithmetic, comparisons and ``exp`` (see ``_clip``).

Applying the law
----------------
The run-to-run learner (:class:`~piezo_opt.learning.learner.RunToRunLearner`) applies the
law to a run's samples through compiled evaluators built once per node count and bounds
(:mod:`~piezo_opt.learning.law_evaluators`). Why the learner is built as it is, with the
measurements behind each choice: docs/design.md §8.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.paper import U_RANGE_V
from piezo_opt.rbf.core import (
    N_FEATURES,
    per_group,
    rbf_forward,
    rbf_jacobian,
    theta_slices,
    unpack_theta,
)
from piezo_opt.rbf.scaler import FeatureScaler

__all__ = [
    "DEFAULT_OUTPUT_BOUNDS",
    "DEFAULT_WIDTH_BOUNDS",
    "STATUS_NONFINITE_INPUT",
    "STATUS_NONFINITE_RESULT",
    "STATUS_OK",
    "auto_rates",
    "check_bounds",
    "check_hidden",
    "feedforward_function",
    "gradient_function",
    "numpy_update",
    "run_update_law",
    "run_update_parts",
    "scaling_vector",
    "unguarded_update_law",
    "update_law",
]


#: Status of an update: applied.
STATUS_OK = 0


#: Status of an update: the sample or a setting (x, U, η or λ) was NaN or ±inf; θ unchanged.
STATUS_NONFINITE_INPUT = 1


#: Status of an update: θ, the step or U_n was NaN or ±inf; θ returned unchanged.
STATUS_NONFINITE_RESULT = 2


#: Default width bounds [b_min, b_max] (scaled-feature units), as :class:`RBFNetwork`.
DEFAULT_WIDTH_BOUNDS = (0.05, 2.0)


#: Default output bounds of U_n (V).
DEFAULT_OUTPUT_BOUNDS = U_RANGE_V


def _tree(items: list[Any], op: Any) -> Any:
    """Combine ``items`` pairwise (a balanced tree: short dependency chains in C)."""
    while len(items) > 1:
        nxt = [op(items[i], items[i + 1]) for i in range(0, len(items) - 1, 2)]
        if len(items) % 2:
            nxt.append(items[-1])
        items = nxt
    return items[0]


#: Scale of the finiteness test: 2⁻²⁴ keeps the sum of up to 10⁷ scaled entries finite in
#: float and double, and a scaled entry subnormal only for |v| < 2⁻¹⁰² (float).
_FINITE_SCALE = 2.0**-24


def _all_finite(*exprs: ca.SX) -> ca.SX:
    """1 if every entry is finite, else 0.

    ``s = Σ_i 2⁻²⁴ v_i`` (a balanced tree of sums) is NaN or ±inf exactly when some v_i
    is (NaN and inf propagate; the scaling rules out overflow of finite entries), and
    ``|s| < inf`` is false for NaN and ±inf. Two operations per entry instead of a
    comparison and a product per entry. (``v == v`` and ``v − v`` cannot be used: CasADi
    simplifies them to 1 and 0.)
    """
    terms = [e[i] * _FINITE_SCALE for e in exprs for i in range(e.numel())]
    return ca.fabs(_tree(terms, lambda a, b: a + b)) < math.inf


def _clip(v: ca.SX, lo: float, hi: float) -> ca.SX:
    """Return ``v`` clipped to [lo, hi].

    ``fmin``/``fmax``; :mod:`piezo_opt.codegen.generator` emits them as comparisons (the libm calls
    are not inlined without ``-ffast-math``). The two differ only for NaN operands, and the
    law never returns a value clipped from a NaN (the guard or ``_saturate`` replace it).
    """
    return ca.fmin(ca.fmax(v, lo), hi)


def check_bounds(width_bounds: Sequence[float], output_bounds: Sequence[float]) -> None:
    """Raise ``ValueError`` unless 0 < b_min < b_max (finite) and lo < hi (V, finite).

    Parameters
    ----------
    width_bounds : (float, float)
        [b_min, b_max] of the widths (scaled-feature units).
    output_bounds : (float, float)
        [lo, hi] of the network output (V).
    """
    b_min, b_max = (float(v) for v in width_bounds)
    if not (0 < b_min < b_max and math.isfinite(b_max)):
        raise ValueError(
            f"width_bounds must satisfy 0 < b_min < b_max (b = 0 is a singularity of eq. 3), "
            f"got {tuple(width_bounds)}"
        )
    lo, hi = (float(v) for v in output_bounds)
    if not (lo < hi and math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"output_bounds must satisfy lo < hi (V), got {tuple(output_bounds)}")


def check_hidden(n_hidden: int) -> int:
    """Return the node count J as an int; ``ValueError`` unless it is an integer >= 1."""
    if not (isinstance(n_hidden, (int, np.integer)) and n_hidden >= 1):
        raise ValueError(f"n_hidden must be a positive integer, got {n_hidden!r}")
    return int(n_hidden)


def _data_term(theta: ca.SX, x: ca.SX, u: ca.SX, n_hidden: int) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Return (½ e², ∇_θ ½ e², U_n) of one sample (e = U − U_n, exact AD gradient)."""
    c, b, w = unpack_theta(theta, n_hidden)
    u_n = rbf_forward(ca.reshape(x, 1, N_FEATURES), c, b, w)
    e_o = 0.5 * (u - u_n) ** 2
    return e_o, ca.gradient(e_o, theta), u_n


def _regulariser(theta: ca.SX, lam: ca.SX, n_hidden: int) -> ca.SX:
    """½ Σ_g λ_g ‖θ_g‖² of eq. 15 (one λ per group C, b, w)."""
    return 0.5 * ca.sum1(per_group(lam, n_hidden) * theta**2)


def _sample_step(
    theta: ca.SX, x: ca.SX, u: ca.SX, eta: ca.SX, lam: ca.SX, n_hidden: int
) -> tuple[ca.SX, ca.SX]:
    """Return (η ⊙ ∇_θ E_l, U_n) of one sample, the gradient written out per node.

    The same gradient as the AD one of :func:`_data_term` plus λ ⊙ θ (equal to round-off),
    in fewer operations: one exponential h_j per node shared by U_n and every derivative,
    one division 1/b_j per node (‖x − C_j‖²/b_j is taken as (‖x − C_j‖²/b_j²)·b_j), and the
    group factors η_g λ_g and η_g e s_j taken out of the per-entry products
    (e = U − U_n, s_j = e w_j h_j / b_j²)::

        δC_ji = η_C λ_C C_ji − η_C s_j (x_i − C_ji)
        δb_j  = η_b λ_b b_j − η_b s_j ‖x − C_j‖² / b_j
        δw_j  = η_w λ_w w_j − η_w e h_j
    """
    c, b, w = unpack_theta(theta, n_hidden)
    nodes = []
    for k in range(n_hidden):
        d = [x[i] - c[k, i] for i in range(N_FEATURES)]
        q = _tree([di * di for di in d], lambda p, s: p + s)
        r = 1 / b[k]
        r2 = r * r
        qr2 = q * r2
        h = ca.exp(-0.5 * qr2)
        nodes.append((d, qr2 * b[k], r2, h, w[k] * h))
    u_n = _tree([node[-1] for node in nodes], lambda p, s: p + s)
    e = u - u_n
    el = [eta[g] * lam[g] for g in range(3)]
    ew = eta[2] * e
    d_c, d_b, d_w = [], [], []
    for k, (d, q_b, r2, h, wh) in enumerate(nodes):
        s = e * wh * r2
        sc = eta[0] * s
        d_c += [el[0] * c[k, i] - sc * d[i] for i in range(N_FEATURES)]
        d_b.append(el[1] * b[k] - (eta[1] * s) * q_b)
        d_w.append(el[2] * w[k] - ew * h)
    return ca.vertcat(*d_c, *d_b, *d_w), u_n


def _step(
    theta: ca.SX,
    delta: ca.SX,
    ok_in: ca.SX,
    extra_results: ca.SX,
    n_hidden: int,
    width_bounds: Sequence[float],
) -> tuple[ca.SX, ca.SX]:
    """Descent step θ − δ, width projection and the finiteness guard; returns (θ⁺, status)."""
    j = n_hidden
    b_min, b_max = (float(v) for v in width_bounds)
    cand = theta - delta
    ok_out = _all_finite(cand, extra_results)
    ok = ok_in * ok_out
    status = _status(ok_in, ok_out)
    # When ok = 0 every entry is θ − (+0.0): θ bit for bit (also −0.0 and NaN payloads; a
    # sum of two ``if_else`` branches would turn −0.0 into +0.0). When ok = 1 the centres
    # and weights are θ − ηg, exactly ``cand``; the widths are selected twice so that the
    # projected value is returned exactly (inside [b_min, b_max]).
    cen, wid, wei = theta_slices(j)
    widths = _clip(cand[wid], b_min, b_max)
    c_next = theta[cen] - ca.if_else(ok, delta[cen], 0.0)
    b_next = ca.if_else(ok, 0.0, theta[wid]) - ca.if_else(ok, -widths, 0.0)
    w_next = theta[wei] - ca.if_else(ok, delta[wei], 0.0)
    theta_next = ca.vertcat(c_next, b_next, w_next)
    return theta_next, status


def _status(ok_in: ca.SX, ok_out: ca.SX) -> ca.SX:
    """Status of an update from the two finiteness tests (0, 1 or 2)."""
    return ca.if_else(
        ok_in,
        ca.if_else(ok_out, float(STATUS_OK), float(STATUS_NONFINITE_RESULT)),
        float(STATUS_NONFINITE_INPUT),
    )


def _unguarded_step(
    theta: ca.SX,
    delta: ca.SX,
    ok_in: ca.SX,
    extra_results: ca.SX,
    n_hidden: int,
    width_bounds: Sequence[float],
) -> tuple[ca.SX, ca.SX]:
    """Descent step θ − δ and width projection, whatever the tests; returns (θ⁺, status).

    The same operations as :func:`_step` without its final selection: where ``status``
    is 0 the result equals :func:`_step`'s bit for bit.
    """
    b_min, b_max = (float(v) for v in width_bounds)
    cand = theta - delta
    ok_out = _all_finite(cand, extra_results)
    cen, wid, wei = theta_slices(n_hidden)
    theta_next = ca.vertcat(cand[cen], _clip(cand[wid], b_min, b_max), cand[wei])
    return theta_next, _status(ok_in, ok_out)


def auto_rates(jac: np.ndarray, n_hidden: int, step_fraction: float) -> np.ndarray:
    """Learning rates ``step_fraction / L_g`` per group (C, b, w), the learner's 'auto'.

    L_g is the largest eigenvalue of the group's block of the mean Gauss–Newton matrix
    ``JᵀJ / N``, J (N×6J) the Jacobian of the residual or of the output in θ (the sign does
    not matter); a group with L_g = 0 gets rate 0.
    """
    rates = []
    for sl in theta_slices(n_hidden):
        block = jac[:, sl]
        lip = float(np.linalg.eigvalsh(block.T @ block / jac.shape[0])[-1])
        rates.append(step_fraction / lip if lip > 0 else 0.0)
    return np.array(rates)


def _saturate(u_n: ca.SX, output_bounds: Sequence[float]) -> ca.SX:
    """U_n clipped to the output bounds (V); 0 V if U_n is not finite."""
    lo, hi = (float(v) for v in output_bounds)
    return ca.if_else(ca.fabs(u_n) < math.inf, _clip(u_n, lo, hi), 0.0)


# -- the functions -------------------------------------------------------------------------
def gradient_function(n_hidden: int = 15) -> ca.Function:
    """Loss of eq. 15 for one sample and its exact gradient (CasADi AD).

    Parameters
    ----------
    n_hidden : int, default 15
        Hidden nodes J.

    Returns
    -------
    casadi.Function
        ``rbf_loss_gradient(theta[6J], x[4], u, lam[3]) -> (loss, grad[6J], u_n)``: scaled
        features x, target U (V), λ per group (C, b, w); ``loss`` = E_l (V²), ``grad`` =
        ∇_θ E_l, ``u_n`` the unsaturated network output (V).
    """
    j = check_hidden(n_hidden)
    theta = ca.SX.sym("theta", 6 * j)
    x = ca.SX.sym("x", N_FEATURES)
    u = ca.SX.sym("u")
    lam = ca.SX.sym("lam", 3)
    e_o, g_o, u_n = _data_term(theta, x, u, j)
    reg = _regulariser(theta, lam, j)
    return ca.Function(
        "rbf_loss_gradient",
        [theta, x, u, lam],
        [e_o + reg, g_o + ca.gradient(reg, theta), u_n],
        ["theta", "x", "u", "lam"],
        ["loss", "grad", "u_n"],
    )


def _law_function(
    name: str,
    n_hidden: int,
    width_bounds: Sequence[float],
    output_bounds: Sequence[float],
    step: Any,
) -> ca.Function:
    """Build the per-sample law as an SX function, its guarded or unguarded ``step`` last."""
    j = check_hidden(n_hidden)
    check_bounds(width_bounds, output_bounds)
    theta = ca.SX.sym("theta", 6 * j)
    x = ca.SX.sym("x", N_FEATURES)
    u = ca.SX.sym("u")
    eta = ca.SX.sym("eta", 3)
    lam = ca.SX.sym("lam", 3)
    delta, u_n = _sample_step(theta, x, u, eta, lam, j)
    ok_in = _all_finite(x, u, eta, lam)
    theta_next, status = step(theta, delta, ok_in, u_n, j, width_bounds)
    return ca.Function(
        name,
        [theta, x, u, eta, lam],
        [theta_next, _saturate(u_n, output_bounds), status],
        ["theta", "x", "u", "eta", "lam"],
        ["theta_next", "u_n", "status"],
    )


def update_law(
    n_hidden: int = 15,
    *,
    width_bounds: Sequence[float] = DEFAULT_WIDTH_BOUNDS,
    output_bounds: Sequence[float] = DEFAULT_OUTPUT_BOUNDS,
    name: str = "rbf_update",
) -> ca.Function:
    """Per-sample online update law (eqs. 15–21, descent) as an expanded SX function.

    Parameters
    ----------
    n_hidden : int, default 15
        Hidden nodes J.
    width_bounds : (float, float), default (0.05, 2.0)
        Projection interval [b_min, b_max] of the widths (scaled-feature units).
    output_bounds : (float, float), default (0, 10)
        Saturation of the returned U_n (V).
    name : str, default 'rbf_update'
        Function name (also the C symbol of generated code).

    Returns
    -------
    casadi.Function
        ``rbf_update(theta[6J], x[4], u, eta[3], lam[3]) -> (theta_next[6J], u_n, status)``.
        ``theta`` = [C row-major, b, w]; ``x`` scaled features (see the module notes);
        ``u`` the target control U (V); ``eta``, ``lam`` the learning rate and
        regularisation per group (C, b, w). ``u_n`` is U_n before the step, saturated;
        ``status`` is 0 (applied), 1 (non-finite x, U, η or λ) or 2 (non-finite θ, step
        or U_n), and
        ``theta_next`` equals ``theta`` bit for bit unless ``status`` is 0.
    """
    return _law_function(name, n_hidden, width_bounds, output_bounds, _step)


def unguarded_update_law(
    n_hidden: int = 15,
    *,
    width_bounds: Sequence[float] = DEFAULT_WIDTH_BOUNDS,
    output_bounds: Sequence[float] = DEFAULT_OUTPUT_BOUNDS,
    name: str = "rbf_update",
) -> ca.Function:
    """Return the update law without the guard's final selection (for generated code).

    The same function as :func:`update_law` except where ``status`` is not 0: there
    ``theta_next`` is the step's result (possibly NaN) instead of ``theta``, and the
    caller keeps ``theta``. The generated C (:mod:`piezo_opt.codegen`) writes this step's
    result straight into the output and copies ``theta`` over it when ``status`` is not
    0, which gives :func:`update_law`'s outputs without holding the 6J step entries
    until the finiteness test is known.

    Parameters
    ----------
    n_hidden : int, default 15
        Hidden nodes J.
    width_bounds : (float, float), default (0.05, 2.0)
        Projection interval [b_min, b_max] of the widths (scaled-feature units).
    output_bounds : (float, float), default (0, 10)
        Saturation of the returned U_n (V).
    name : str, default 'rbf_update'
        Function name (also the C symbol of generated code).

    Returns
    -------
    casadi.Function
        ``(theta[6J], x[4], u, eta[3], lam[3]) -> (theta_next[6J], u_n, status)`` as
        :func:`update_law`; where ``status`` is 0 all outputs equal :func:`update_law`'s
        bit for bit.
    """
    return _law_function(name, n_hidden, width_bounds, output_bounds, _unguarded_step)


def _sample_kernel(n_hidden: int) -> ca.Function:
    """Return the per-run law's sample term ``(theta, x, u) -> (grad, u_n, bad_in, bad_out)``."""
    theta = ca.SX.sym("theta", 6 * n_hidden)
    x = ca.SX.sym("x", N_FEATURES)
    u = ca.SX.sym("u")
    _, g_o, u_n = _data_term(theta, x, u, n_hidden)
    bad_in = 1 - _all_finite(x, u)
    bad_out = 1 - _all_finite(u_n)
    return ca.Function(
        f"rbf_sample_term_{n_hidden}",
        [theta, x, u],
        [g_o, u_n, bad_in, bad_out],
        ["theta", "x", "u"],
        ["grad", "u_n", "bad_in", "bad_out"],
    )


def _run_step_function(n_hidden: int, width_bounds: Sequence[float]) -> ca.Function:
    """Return the per-run law's step on the summed gradient.

    ``rbf_run_step_J(theta[6J], g[6J], eta[3], lam[3], bad[2]) -> (theta_next[6J], status)``:
    ``g`` the sum over the run of ∇_θ ½ e², ``bad`` the counts of samples with a non-finite
    input and a non-finite U_n; λ ⊙ θ is added once, then the step, projection and guard of
    :func:`update_law`.
    """
    j = n_hidden
    th_s = ca.SX.sym("theta", 6 * j)
    g_s = ca.SX.sym("g", 6 * j)
    eta_s = ca.SX.sym("eta", 3)
    lam_s = ca.SX.sym("lam", 3)
    bad_s = ca.SX.sym("bad", 2)
    ok_in = _all_finite(eta_s, lam_s) * (bad_s[0] == 0)
    delta = per_group(eta_s, j) * (g_s + per_group(lam_s, j) * th_s)
    th_next, status = _step(th_s, delta, ok_in, bad_s[1], j, width_bounds)
    return ca.Function(f"rbf_run_step_{j}", [th_s, g_s, eta_s, lam_s, bad_s], [th_next, status])


def run_update_parts(
    n_hidden: int, *, width_bounds: Sequence[float] = DEFAULT_WIDTH_BOUNDS
) -> tuple[ca.Function, ca.Function]:
    """Return the two halves of :func:`run_update_law`: the sample term and the step.

    :func:`run_update_law` is ``step(θ, Σ_k grad_k, η, λ, [Σ_k bad_in_k, Σ_k bad_out_k])``,
    the sums over the run's samples in sample order starting from 0. A caller that forms
    those sums itself, in the same order, gets the same bits without holding the N
    per-sample gradients (e.g. a compiled loop over the samples that accumulates them).

    Parameters
    ----------
    n_hidden : int
        Hidden nodes J.
    width_bounds : (float, float), default (0.05, 2.0)
        Projection interval [b_min, b_max] of the widths (scaled-feature units).

    Returns
    -------
    sample_term : casadi.Function
        ``rbf_sample_term_J(theta[6J], x[4], u) -> (grad[6J], u_n, bad_in, bad_out)``: the
        gradient of ½ (U − U_n)² (exact AD), the unsaturated U_n (V), and 1 where the
        sample (x, U), respectively U_n, is not finite, else 0.
    step : casadi.Function
        ``rbf_run_step_J(theta[6J], g[6J], eta[3], lam[3], bad[2]) -> (theta_next[6J],
        status)`` with ``status`` as in :func:`update_law`.
    """
    j = check_hidden(n_hidden)
    check_bounds(width_bounds, DEFAULT_OUTPUT_BOUNDS)
    return _sample_kernel(j), _run_step_function(j, width_bounds)


def run_update_law(
    n_hidden: int,
    n_samples: int,
    *,
    width_bounds: Sequence[float] = DEFAULT_WIDTH_BOUNDS,
    output_bounds: Sequence[float] = DEFAULT_OUTPUT_BOUNDS,
    name: str = "rbf_run_update",
) -> ca.Function:
    """Per-run update law: the sums of eqs. 16–18 over a run, then one descent step.

    The per-sample gradient of ½ (U_k − U_n(x_k))² is mapped over the samples with a sum
    reduction (``Function.map``), λ ⊙ θ is added once, and the step, projection and guard
    are those of :func:`update_law` (the two halves: :func:`run_update_parts`).

    Parameters
    ----------
    n_hidden : int
        Hidden nodes J.
    n_samples : int
        Samples N per run.
    width_bounds, output_bounds : (float, float)
        As in :func:`update_law`.
    name : str, default 'rbf_run_update'
        Function name.

    Returns
    -------
    casadi.Function
        ``(theta[6J], x[4×N], u[1×N], eta[3], lam[3]) -> (theta_next[6J], u_n[1×N],
        status)``; ``x`` holds one sample's scaled features per column.
    """
    j = check_hidden(n_hidden)
    check_bounds(width_bounds, output_bounds)
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 1):
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    kernel = _sample_kernel(j).map(
        f"rbf_sample_sum_{j}_{n_samples}", "serial", n_samples, [0], [0, 2, 3]
    )
    theta = ca.MX.sym("theta", 6 * j)
    x = ca.MX.sym("x", N_FEATURES, n_samples)
    u = ca.MX.sym("u", 1, n_samples)
    eta = ca.MX.sym("eta", 3)
    lam = ca.MX.sym("lam", 3)
    g_sum, u_n, bad_in, bad_out = kernel(theta, x, u)
    step = _run_step_function(j, width_bounds)
    th_next_mx, status_mx = step(theta, g_sum, eta, lam, ca.vertcat(bad_in, bad_out))
    lo, hi = (float(v) for v in output_bounds)
    u_n_sat = ca.if_else(bad_out == 0, ca.fmin(ca.fmax(u_n, lo), hi), ca.MX.zeros(1, n_samples))
    return ca.Function(
        name,
        [theta, x, u, eta, lam],
        [th_next_mx, u_n_sat, status_mx],
        ["theta", "x", "u", "eta", "lam"],
        ["theta_next", "u_n", "status"],
    )


def feedforward_function(
    n_hidden: int = 15,
    *,
    compress: str | None = None,
    output_bounds: Sequence[float] = DEFAULT_OUTPUT_BOUNDS,
    name: str = "rbf_feedforward",
) -> ca.Function:
    """Network evaluation on raw features, with the feature scaling as an input.

    Parameters
    ----------
    n_hidden : int, default 15
        Hidden nodes J.
    compress : {'asinh', 'cbrt', 'linear'}, optional
        Compression of the scaled derivative features; default that of
        :class:`~piezo_opt.rbf.scaler.FeatureScaler`.
    output_bounds : (float, float), default (0, 10)
        Saturation of the feedforward (V).
    name : str, default 'rbf_feedforward'
        Function name.

    Returns
    -------
    casadi.Function
        ``rbf_feedforward(X[4], scaling[8], theta[6J]) -> (u_ff, x[4])``: raw features
        X = [r (µm), v (µm/s), a (µm/s²), jerk (µm/s³)], ``scaling`` = [center (4),
        half_range (4)] of the model's :class:`~piezo_opt.rbf.scaler.FeatureScaler`; ``u_ff`` the
        saturated network output (V), ``x`` the scaled features to pass to the update law.
    """
    j = check_hidden(n_hidden)
    check_bounds(DEFAULT_WIDTH_BOUNDS, output_bounds)
    X = ca.SX.sym("X", N_FEATURES)
    scaling = ca.SX.sym("scaling", 2 * N_FEATURES)
    theta = ca.SX.sym("theta", 6 * j)
    affine = (X - scaling[:N_FEATURES]) / scaling[N_FEATURES:]
    x = _unit_scaler(compress).transform(affine.T).T
    c, b, w = unpack_theta(theta, j)
    u_n = rbf_forward(x.T, c, b, w)
    return ca.Function(
        name,
        [X, scaling, theta],
        [_saturate(u_n, output_bounds), x],
        ["X", "scaling", "theta"],
        ["u_ff", "x"],
    )


def _unit_scaler(compress: str | None) -> FeatureScaler:
    """Return a scaler with an identity affine part: only its compression acts."""
    zeros, ones = (0.0,) * N_FEATURES, (1.0,) * N_FEATURES
    return FeatureScaler(zeros, ones) if compress is None else FeatureScaler(zeros, ones, compress)


def scaling_vector(scaler: FeatureScaler) -> np.ndarray:
    """Scaling constants of a fitted scaler as the ``scaling`` input [center, half_range]."""
    return np.concatenate([scaler.center, scaler.half_range])


def numpy_update(
    theta: np.ndarray,
    x: np.ndarray,
    u: float,
    eta: Sequence[float],
    lam: Sequence[float],
    *,
    n_hidden: int = 15,
    width_bounds: Sequence[float] = DEFAULT_WIDTH_BOUNDS,
    output_bounds: Sequence[float] = DEFAULT_OUTPUT_BOUNDS,
) -> tuple[np.ndarray, float, int]:
    """Straightforward numpy version of :func:`update_law` (reference and benchmark).

    The gradient is written out by hand (eq. 10 with the factor h_j, eqs. 9, 11)::

        ∂E/∂w_j = −e h_j,  ∂E/∂C_j = −e w_j h_j (x − C_j)/b_j²,
        ∂E/∂b_j = −e w_j h_j ‖x − C_j‖²/b_j³,   plus λ_g θ,   e = U − U_n.

    Returns
    -------
    theta_next : numpy.ndarray
        Updated parameters.
    u_n : float
        Saturated U_n before the step (V).
    status : int
        0, 1 or 2 as for :func:`update_law`.
    """
    j = n_hidden
    theta = np.asarray(theta, dtype=float)
    x = np.asarray(x, dtype=float)
    eta_a = np.asarray(eta, dtype=float)
    lam_a = np.asarray(lam, dtype=float)
    lo, hi = output_bounds
    with np.errstate(all="ignore"):
        c, b, w = unpack_theta(theta, j)
        jac = rbf_jacobian(x[None, :], c, b, w)[0]
        u_n = float(jac[theta_slices(j)[2]] @ w)
        u_sat = min(max(u_n, lo), hi) if math.isfinite(u_n) else 0.0
        if not all(np.all(np.isfinite(a)) for a in (x, eta_a, lam_a)) or not math.isfinite(u):
            return theta.copy(), u_sat, STATUS_NONFINITE_INPUT
        grad = -(u - u_n) * jac + per_group(lam_a, j) * theta
        cand = theta - per_group(eta_a, j) * grad
        if not (np.all(np.isfinite(cand)) and math.isfinite(u_n)):
            return theta.copy(), u_sat, STATUS_NONFINITE_RESULT
        wid = theta_slices(j)[1]
        cand[wid] = np.clip(cand[wid], *width_bounds)
    return cand, u_sat, STATUS_OK
