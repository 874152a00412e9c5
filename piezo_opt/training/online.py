"""Online learning of the RBF feedforward (paper §II-C): update law and run-to-run learner.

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
  would ascend the regulariser (DESIGN.md §5);
* b ∈ [0, 2] becomes [b_min, 2] with b_min > 0, since b = 0 is a singularity of eq. 3;
* U_n (returned for the sample, computed with the parameters *before* the step) is
  saturated to the output bounds [0, 10] V.

The per-run form sums the data term of eqs. 16–18 over the N samples of a run (a CasADi
``map`` with a sum reduction) and adds λ ⊙ θ once, then takes the same step. Note the
scale: a per-sample law applies λ at every sample, a per-run law once per run.

Feature scaling: the law takes *scaled* features x = scaler(X), not raw r, v, a, jerk.
The scaling is the fitted :class:`~piezo_opt.rbf.FeatureScaler` of the model; on a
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

The run-to-run learner
----------------------
:class:`RunToRunLearner` is the paper's Algorithm 2 on any Plant, each run simulated by
:func:`piezo_opt.closed_loop.simulate`: run 1 with feedback only (or a given offline
network); after each run the network learns the total control u_ff + u_fb of that run
(features of the reference, or of the measured output) and the next run uses it. A
trigger starts learning only when the tracking error exceeds a threshold (the paper's
unknown-trajectory case) and a stopping rule ends it. The learning curve (e_max, e_rms per
run, µm) comes back as a :class:`LearningCurve`.

Choices, measured on the built-in stage with the designed PI + notch at 100 Hz (3 periods
at 20 kHz, seed 0; e_rms 4.13 µm with feedback only):

* per-run updates (the compiled per-run law applied 300 times to the run's samples) rather
  than per-sample updates streamed over the run: 0.77 → 0.53 µm in runs 2–3 against 0.77
  µm (3 passes per run, no further gain);
* learning rates α / L_g per group from the largest eigenvalue of the group's block of the
  Gauss–Newton matrix on the run's data (α = 0.5; the loss is checked and the rates halved
  if it rose): no tuning per plant or trajectory, and the three groups' very different
  curvatures (C, b, w) get rates of their own;
* learning the total control is an ILC-like iteration, e_{i+1} ≈ S e_i: it converges
  where the loop's sensitivity |S| < 1 and amplifies the rest, so at 100 Hz e_rms rises
  again after run 3 (0.53, 0.57, 0.62, … 1.47 µm at run 10 without a guard; refitting
  each run with IPOPT instead, measured with cube-root features, also diverges from run 4
  on). The learner therefore stops when e_rms exceeds its best by ``rise_tol`` and
  restores the best network;
* its own feature scaling is fitted to the trajectory it learns, without compression.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.compiled import ChunkedMap, ChunkedRunner, StepEvaluator
from piezo_opt.rbf import N_FEATURES, FeatureScaler, RBFNetwork, rbf_forward, unpack_theta

__all__ = [
    "DEFAULT_OUTPUT_BOUNDS",
    "DEFAULT_WIDTH_BOUNDS",
    "MODES",
    "STATUS_NONFINITE_INPUT",
    "STATUS_NONFINITE_RESULT",
    "STATUS_OK",
    "LearningCurve",
    "RunRecord",
    "RunToRunLearner",
    "feedforward_function",
    "gradient_function",
    "numpy_update",
    "per_group",
    "run_update_law",
    "scaling_vector",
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
DEFAULT_OUTPUT_BOUNDS = (0.0, 10.0)


# -- symbolic helpers --------------------------------------------------------------------
def per_group(values: Any, n_hidden: int) -> Any:
    """Expand one value per group (C, b, w) to one value per entry of θ.

    Parameters
    ----------
    values : array_like or casadi.SX of length 3
        Values for the centres, widths and weights.
    n_hidden : int
        Hidden nodes J.

    Returns
    -------
    numpy.ndarray or casadi.SX of length 6J
        ``[values[0]] * 4J + [values[1]] * J + [values[2]] * J``.
    """
    j = n_hidden
    if isinstance(values, (ca.SX, ca.MX)):
        return ca.vertcat(
            ca.repmat(values[0], 4 * j, 1), ca.repmat(values[1], j, 1), ca.repmat(values[2], j, 1)
        )
    v = np.broadcast_to(np.asarray(values, dtype=float), (3,))
    return np.concatenate([np.full(4 * j, v[0]), np.full(j, v[1]), np.full(j, v[2])])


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

    ``fmin``/``fmax``; :mod:`piezo_opt.codegen` emits them as comparisons (the libm calls
    are not inlined without ``-ffast-math``). The two differ only for NaN operands, and the
    law never returns a value clipped from a NaN (the guard or ``_saturate`` replace it).
    """
    return ca.fmin(ca.fmax(v, lo), hi)


def _check_bounds(width_bounds: Sequence[float], output_bounds: Sequence[float]) -> None:
    b_min, b_max = (float(v) for v in width_bounds)
    if not (0 < b_min < b_max and math.isfinite(b_max)):
        raise ValueError(
            f"width_bounds must satisfy 0 < b_min < b_max (b = 0 is a singularity of eq. 3), "
            f"got {tuple(width_bounds)}"
        )
    lo, hi = (float(v) for v in output_bounds)
    if not (lo < hi and math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"output_bounds must satisfy lo < hi (V), got {tuple(output_bounds)}")


def _check_hidden(n_hidden: int) -> int:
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


def _step(
    theta: ca.SX,
    grad: ca.SX,
    eta: ca.SX,
    ok_in: ca.SX,
    extra_results: ca.SX,
    n_hidden: int,
    width_bounds: Sequence[float],
) -> tuple[ca.SX, ca.SX]:
    """Descent step, width projection and the finiteness guard; returns (θ⁺, status)."""
    j = n_hidden
    b_min, b_max = (float(v) for v in width_bounds)
    delta = per_group(eta, j) * grad
    cand = theta - delta
    ok_out = _all_finite(cand, extra_results)
    ok = ok_in * ok_out
    # When ok = 0 every entry is θ − (+0.0): θ bit for bit (also −0.0 and NaN payloads; a
    # sum of two ``if_else`` branches would turn −0.0 into +0.0). When ok = 1 the centres
    # and weights are θ − ηg, exactly ``cand``; the widths are selected twice so that the
    # projected value is returned exactly (inside [b_min, b_max]).
    wid = slice(4 * j, 5 * j)
    widths = _clip(cand[wid], b_min, b_max)
    c_next = theta[: 4 * j] - ca.if_else(ok, delta[: 4 * j], 0.0)
    b_next = ca.if_else(ok, 0.0, theta[wid]) - ca.if_else(ok, -widths, 0.0)
    w_next = theta[5 * j :] - ca.if_else(ok, delta[5 * j :], 0.0)
    theta_next = ca.vertcat(c_next, b_next, w_next)
    status = ca.if_else(
        ok_in, ca.if_else(ok_out, float(STATUS_OK), float(STATUS_NONFINITE_RESULT)), 1.0
    )
    return theta_next, status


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
    j = _check_hidden(n_hidden)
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
    j = _check_hidden(n_hidden)
    _check_bounds(width_bounds, output_bounds)
    theta = ca.SX.sym("theta", 6 * j)
    x = ca.SX.sym("x", N_FEATURES)
    u = ca.SX.sym("u")
    eta = ca.SX.sym("eta", 3)
    lam = ca.SX.sym("lam", 3)
    _, g_o, u_n = _data_term(theta, x, u, j)
    grad = g_o + per_group(lam, j) * theta
    ok_in = _all_finite(x, u, eta, lam)
    theta_next, status = _step(theta, grad, eta, ok_in, u_n, j, width_bounds)
    return ca.Function(
        name,
        [theta, x, u, eta, lam],
        [theta_next, _saturate(u_n, output_bounds), status],
        ["theta", "x", "u", "eta", "lam"],
        ["theta_next", "u_n", "status"],
    )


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
    are those of :func:`update_law`.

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
    j = _check_hidden(n_hidden)
    _check_bounds(width_bounds, output_bounds)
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

    # the step on the summed gradient, as an SX function called once
    th_s = ca.SX.sym("theta", 6 * j)
    g_s = ca.SX.sym("g", 6 * j)
    eta_s = ca.SX.sym("eta", 3)
    lam_s = ca.SX.sym("lam", 3)
    bad_s = ca.SX.sym("bad", 2)
    ok_in = _all_finite(eta_s, lam_s) * (bad_s[0] == 0)
    th_next, status = _step(
        th_s, g_s + per_group(lam_s, j) * th_s, eta_s, ok_in, bad_s[1], j, width_bounds
    )
    step = ca.Function(f"rbf_run_step_{j}", [th_s, g_s, eta_s, lam_s, bad_s], [th_next, status])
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
        :class:`~piezo_opt.rbf.FeatureScaler`.
    output_bounds : (float, float), default (0, 10)
        Saturation of the feedforward (V).
    name : str, default 'rbf_feedforward'
        Function name.

    Returns
    -------
    casadi.Function
        ``rbf_feedforward(X[4], scaling[8], theta[6J]) -> (u_ff, x[4])``: raw features
        X = [r (µm), v (µm/s), a (µm/s²), jerk (µm/s³)], ``scaling`` = [center (4),
        half_range (4)] of the model's :class:`~piezo_opt.rbf.FeatureScaler`; ``u_ff`` the
        saturated network output (V), ``x`` the scaled features to pass to the update law.
    """
    j = _check_hidden(n_hidden)
    _check_bounds(DEFAULT_WIDTH_BOUNDS, output_bounds)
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
        d = x[None, :] - c
        d2 = np.sum(d * d, axis=1)
        h = np.exp(-d2 / (2.0 * b * b))
        u_n = float(h @ w)
        u_sat = min(max(u_n, lo), hi) if math.isfinite(u_n) else 0.0
        if not all(np.all(np.isfinite(a)) for a in (x, eta_a, lam_a)) or not math.isfinite(u):
            return theta.copy(), u_sat, STATUS_NONFINITE_INPUT
        e = u - u_n
        wh = w * h
        g_c = (-e * (wh / (b * b)))[:, None] * d
        g_b = -e * wh * d2 / (b * b * b)
        g_w = -e * h
        grad = np.concatenate([g_c.ravel(), g_b, g_w]) + per_group(lam_a, j) * theta
        cand = theta - per_group(eta_a, j) * grad
        if not (np.all(np.isfinite(cand)) and math.isfinite(u_n)):
            return theta.copy(), u_sat, STATUS_NONFINITE_RESULT
        cand[4 * j : 5 * j] = np.clip(cand[4 * j : 5 * j], *width_bounds)
    return cand, u_sat, STATUS_OK


# -- compiled evaluators -----------------------------------------------------------------------
def _as_step(law: ca.Function, n_hidden: int, n_samples: int) -> ca.Function:
    """Wrap a law as ``(x=θ, w=[x_1..x_N, U_1..U_N], p=[η, λ]) -> (θ⁺, [status, U_n])``.

    The shape :class:`~piezo_opt.compiled.StepEvaluator` and
    :class:`~piezo_opt.compiled.ChunkedRunner` evaluate.
    """
    theta = ca.MX.sym("x", 6 * n_hidden)
    w = ca.MX.sym("w", (N_FEATURES + 1) * n_samples)
    p = ca.MX.sym("p", 6)
    x = ca.reshape(w[: N_FEATURES * n_samples], N_FEATURES, n_samples)
    u = ca.reshape(w[N_FEATURES * n_samples :], 1, n_samples)
    th_next, u_n, status = law(theta, x, u, p[:3], p[3:])
    return ca.Function(
        f"{law.name()}_step",
        [theta, w, p],
        [th_next, ca.vertcat(status, ca.reshape(u_n, n_samples, 1))],
        ["x", "w", "p"],
        ["x_next", "out"],
    )


_CACHE: dict[tuple[Any, ...], Any] = {}


def _per_run_evaluator(
    n_hidden: int, n_samples: int, width_bounds: Sequence[float], output_bounds: Sequence[float]
) -> StepEvaluator:
    """Compiled per-run law for N samples (built once per shape and bounds)."""
    key = ("run", n_hidden, n_samples, tuple(width_bounds), tuple(output_bounds))
    if key not in _CACHE:
        law = run_update_law(
            n_hidden,
            n_samples,
            width_bounds=width_bounds,
            output_bounds=output_bounds,
            name=f"rbf_run_update_{n_hidden}_{n_samples}",
        )
        _CACHE[key] = StepEvaluator(_as_step(law, n_hidden, n_samples))
    return _CACHE[key]


def _per_sample_runner(
    n_hidden: int, width_bounds: Sequence[float], output_bounds: Sequence[float]
) -> ChunkedRunner:
    """Compiled per-sample law streamed over a run (``mapaccum`` over chunks)."""
    key = ("sample", n_hidden, tuple(width_bounds), tuple(output_bounds))
    if key not in _CACHE:
        law = update_law(
            n_hidden,
            width_bounds=width_bounds,
            output_bounds=output_bounds,
            name=f"rbf_update_{n_hidden}",
        )
        theta = ca.SX.sym("x", 6 * n_hidden)
        w = ca.SX.sym("w", N_FEATURES + 1)
        p = ca.SX.sym("p", 6)
        th_next, u_n, status = law(theta, w[:N_FEATURES], w[N_FEATURES], p[:3], p[3:])
        step = ca.Function(
            f"rbf_update_stream_{n_hidden}",
            [theta, w, p],
            [th_next, ca.vertcat(status, u_n)],
            ["x", "w", "p"],
            ["x_next", "out"],
        )
        _CACHE[key] = ChunkedRunner(step, chunk=500)
    return _CACHE[key]


# -- run-to-run learning (Algorithm 2) ---------------------------------------------------------
MODES = ("per-run", "per-sample")
INITS = ("least-squares", "zero")
STOP_REASONS = ("converged", "diverging", "n_runs", "not_triggered")


@dataclass(frozen=True)
class RunRecord:
    """One run of a learning curve.

    Attributes
    ----------
    run : int
        Run number (1-based).
    e_max_um, e_rms_um : float
        Maximum and RMS tracking error over the metric window (µm, true position where
        the plant tells it).
    e_max_measured_um, e_rms_measured_um : float
        The same for the measured position (µm).
    n_saturated : int
        Samples with a saturated total command.
    learned : bool
        Whether the network learned from this run (the next run uses the result).
    epochs : int
        Per-run steps (mode 'per-run') or passes over the run (mode 'per-sample') applied.
    loss_before_v2, loss_after_v2 : float or None
        Mean ½ (U − U_n)² over the run's samples before and after learning (V²).
    eta : tuple of float or None
        Learning rates (C, b, w) used: per sample for 'per-sample', on the *mean* gradient
        for 'per-run' (the law receives η / N for its sum).
    status : int or None
        Status of the last update (0 applied, 1 or 2: non-finite, θ kept).
    """

    run: int
    e_max_um: float
    e_rms_um: float
    e_max_measured_um: float
    e_rms_measured_um: float
    n_saturated: int
    learned: bool = False
    epochs: int = 0
    loss_before_v2: float | None = None
    loss_after_v2: float | None = None
    eta: tuple[float, float, float] | None = None
    status: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON)."""
        out = dict(self.__dict__)
        out["eta"] = None if self.eta is None else list(self.eta)
        return out


@dataclass(frozen=True)
class LearningCurve:
    """Tracking error per run of a run-to-run learning session.

    Attributes
    ----------
    runs : tuple of RunRecord
        One record per run, in order.
    trajectory : str
        Name of the tracked reference.
    mode : str
        'per-run' or 'per-sample'.
    features : str
        'reference' or 'output'.
    triggered_at_run : int or None
        Run whose error started the learning (None: never triggered).
    stopped_at_run : int or None
        Run after which learning stopped (None: it did not stop before the last run).
    stop_reason : str
        'converged' (e_rms change below the tolerance), 'diverging' (e_rms rose above the
        best run by more than the allowed fraction: the best network was restored),
        'n_runs' (all runs done) or 'not_triggered'.
    best_run : int
        Run with the lowest e_rms.
    wall_time_s : float
        Wall time of the session (s).
    settings : dict
        The learner's hyper-parameters.
    """

    runs: tuple[RunRecord, ...]
    trajectory: str
    mode: str
    features: str
    triggered_at_run: int | None
    stopped_at_run: int | None
    stop_reason: str
    best_run: int
    wall_time_s: float
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def e_rms_um(self) -> np.ndarray:
        """RMS error per run (µm)."""
        return np.array([r.e_rms_um for r in self.runs])

    @property
    def e_max_um(self) -> np.ndarray:
        """Maximum error per run (µm)."""
        return np.array([r.e_max_um for r in self.runs])

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON-ready; no NaN)."""
        return {
            "trajectory": self.trajectory,
            "mode": self.mode,
            "features": self.features,
            "triggered_at_run": self.triggered_at_run,
            "stopped_at_run": self.stopped_at_run,
            "stop_reason": self.stop_reason,
            "best_run": self.best_run,
            "wall_time_s": self.wall_time_s,
            "e_max_um": self.e_max_um.tolist(),
            "e_rms_um": self.e_rms_um.tolist(),
            "runs": [r.to_dict() for r in self.runs],
            "settings": self.settings,
        }

    def summary(self) -> str:
        """Return the curve as a small text table (µm)."""
        lines = [f"{'run':>4} {'e_max (µm)':>11} {'e_rms (µm)':>11}  learned"]
        for r in self.runs:
            lines.append(
                f"{r.run:>4} {r.e_max_um:>11.4g} {r.e_rms_um:>11.4g}  {'yes' if r.learned else ''}"
            )
        lines.append(f"stop: {self.stop_reason} (best run {self.best_run})")
        return "\n".join(lines)


def _mean_loss(theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int) -> float:
    c, b, w = unpack_theta(theta, n_hidden)
    with np.errstate(all="ignore"):
        e = u - rbf_forward(x, c, b, w)
        return float(0.5 * np.mean(e * e))


class RunToRunLearner:
    """Run-to-run learning of the RBF feedforward (the paper's Algorithm 2) on any Plant.

    Run 1 uses feedback only (or the given ``network``). After a run whose RMS error has
    reached ``trigger_um`` (default: after every run), the network learns the total control
    U = u_ff + u_fb of that run with the online update law and the next run uses the new
    feedforward. Learning stops for good when e_rms changes by less than ``rtol`` between
    two runs ('converged') or when a run is worse than the best so far by more than
    ``rise_tol`` ('diverging': the best run's network is restored, since learning the total
    control is an ILC-like iteration that can amplify errors where the loop's sensitivity
    exceeds 1). Every one of the ``n_runs`` runs is simulated, so the curve always has
    ``n_runs`` entries.

    Parameters
    ----------
    n_hidden : int, default 15
        Hidden nodes J (ignored when ``network`` is given).
    mode : {'per-run', 'per-sample'}, default 'per-run'
        'per-run': the per-run law (sums of eqs. 16–18 over the run) applied ``epochs``
        times after each run; 'per-sample': the per-sample law streamed over the run's
        samples in time order, ``epochs`` passes.
    epochs : int, default 300
        Steps (or passes) per learning run.
    eta : 'auto' or (float, float, float), default 'auto'
        Learning rates (C, b, w). 'auto': ``step_fraction / L_g`` per group, L_g the
        largest eigenvalue of the group's block of the mean Gauss–Newton matrix JᵀJ/N on
        the run's samples (recomputed each run). Given rates act on the mean gradient in
        'per-run' mode and per sample in 'per-sample' mode.
    step_fraction : float, default 0.5
        α of the 'auto' rates (< 2 for a stable step on one group).
    lam : float or (float, float, float), default 1e-6
        λ of eq. 15 per group (C, b, w), on the run's sum ½ Σ e² (per-run mode) or on each
        sample's ½ e² (per-sample mode).
    features : {'reference', 'output'}, default 'reference'
        Features the network learns from: the reference's (the paper) or the measured
        output's (direct inverse learning, DESIGN.md §5). The feedforward always uses the
        reference's.
    trigger_um : float, optional
        Start learning only after a run with e_rms above this (µm): the paper's unknown-
        trajectory case. None learns from run 1 on.
    rtol : float, default 0.01
        Convergence: relative change of e_rms between consecutive learning runs.
    rise_tol : float, default 0.1
        Divergence guard: stop and restore the best network when e_rms exceeds the best run
        by this fraction.
    n_runs : int, default 10
        Runs in the session (run 1 included).
    samples_per_run : int, default 2000
        Samples of a run used for learning, evenly spread (after ``skip_periods``).
    skip_periods : int, default 1
        Leading periods of a periodic reference left out of the learning data.
    init : {'least-squares', 'zero'}, default 'least-squares'
        Start when no ``network`` is given: k-means++ centres and neighbour-distance widths
        on the first learning run's scaled features with weights by bounded least squares
        (:func:`~piezo_opt.training.offline.initial_theta`), or the same with w = 0
        (the paper's zero feedforward).
    network : RBFNetwork, optional
        Fitted offline network to start from (its scaling and bounds are kept).
    width_bounds : (float, float), optional
        [b_min, b_max]; default the network's, else (0.05, 2).
    output_bounds : (float, float), optional
        Bounds of U_n (V); default the network's, else (0, 10).
    compress : {'linear', 'asinh', 'cbrt'}, default 'linear'
        Feature compression of the learner's own scaling (no ``network`` given), fitted to
        the tracked trajectory's features. Compression exists so that one network can serve
        1–100 Hz at once (slow trajectories have tiny derivative features); here the
        scaling comes from the one trajectory being learned, whose features already fill
        [−1, 1], and compression only distorts them. Measured at 100 Hz (3 periods, 10
        runs, PID start): best e_rms 0.53 µm 'linear', 1.28 µm 'cbrt', 2.38 µm 'asinh';
        at 1 Hz 'linear' also lowers e_max (0.06 → 0.01 µm) where the others raise it.
    filter_hz : float, default 1000
        Low-pass corner for output features (Hz).
    seed : int, default 0
        Seed of the initialisation.

    Attributes
    ----------
    network_ : RBFNetwork or None
        The network after the session (the best run's if learning diverged); None when
        there was neither a start network nor a learning run.
    curve_ : LearningCurve
        The learning curve of the last session.
    last_result_ : TrackingResult
        The last run.
    """

    def __init__(
        self,
        n_hidden: int = 15,
        *,
        mode: str = "per-run",
        epochs: int = 300,
        eta: str | Sequence[float] = "auto",
        step_fraction: float = 0.5,
        lam: float | Sequence[float] = 1e-6,
        features: str = "reference",
        trigger_um: float | None = None,
        rtol: float = 0.01,
        rise_tol: float = 0.1,
        n_runs: int = 10,
        samples_per_run: int = 2000,
        skip_periods: int = 1,
        init: str = "least-squares",
        network: RBFNetwork | None = None,
        width_bounds: Sequence[float] | None = None,
        output_bounds: Sequence[float] | None = None,
        compress: str = "linear",
        filter_hz: float = 1000.0,
        seed: int = 0,
    ) -> None:
        self.n_hidden = n_hidden
        self.mode = mode
        self.epochs = epochs
        self.eta = eta
        self.step_fraction = step_fraction
        self.lam = lam
        self.features = features
        self.trigger_um = trigger_um
        self.rtol = rtol
        self.rise_tol = rise_tol
        self.n_runs = n_runs
        self.samples_per_run = samples_per_run
        self.skip_periods = skip_periods
        self.init = init
        self.network = network
        self.width_bounds = width_bounds
        self.output_bounds = output_bounds
        self.compress = compress
        self.filter_hz = filter_hz
        self.seed = seed

    # -- settings ---------------------------------------------------------------------------
    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters as plain data (the start network as its node count)."""
        eta = self.eta if isinstance(self.eta, str) else [float(v) for v in self.eta]
        lam = np.broadcast_to(np.asarray(self.lam, dtype=float), (3,)).tolist()
        return {
            "n_hidden": self._n_hidden(),
            "mode": self.mode,
            "epochs": int(self.epochs),
            "eta": eta,
            "step_fraction": float(self.step_fraction),
            "lam": lam,
            "features": self.features,
            "trigger_um": self.trigger_um,
            "rtol": float(self.rtol),
            "rise_tol": float(self.rise_tol),
            "n_runs": int(self.n_runs),
            "samples_per_run": int(self.samples_per_run),
            "skip_periods": int(self.skip_periods),
            "init": "network" if self.network is not None else self.init,
            "width_bounds": list(self._width_bounds()),
            "output_bounds": list(self._output_bounds()),
            "compress": self.compress,
            "filter_hz": float(self.filter_hz),
            "seed": int(self.seed),
        }

    def _n_hidden(self) -> int:
        return int(self.network.n_hidden) if self.network is not None else int(self.n_hidden)

    def _width_bounds(self) -> tuple[float, float]:
        if self.width_bounds is not None:
            return tuple(float(v) for v in self.width_bounds)
        if self.network is not None:
            return tuple(float(v) for v in self.network.width_bounds)
        return DEFAULT_WIDTH_BOUNDS

    def _output_bounds(self) -> tuple[float, float]:
        if self.output_bounds is not None:
            return tuple(float(v) for v in self.output_bounds)
        if self.network is not None:
            return tuple(float(v) for v in self.network.output_bounds)
        return DEFAULT_OUTPUT_BOUNDS

    def _check(self) -> None:
        _check_hidden(self._n_hidden())
        _check_bounds(self._width_bounds(), self._output_bounds())
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        if self.features not in ("reference", "output"):
            raise ValueError(f"features must be 'reference' or 'output', got {self.features!r}")
        for name in ("epochs", "n_runs", "samples_per_run"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if isinstance(self.eta, str):
            if self.eta != "auto":
                raise ValueError(f"eta must be 'auto' or three rates, got {self.eta!r}")
        else:
            eta = np.asarray(self.eta, dtype=float)
            if eta.shape != (3,) or np.any(eta < 0) or not np.all(np.isfinite(eta)):
                raise ValueError(f"eta must be three finite rates >= 0, got {self.eta!r}")
        lam = np.broadcast_to(np.asarray(self.lam, dtype=float), (3,))
        if np.any(lam < 0) or not np.all(np.isfinite(lam)):
            raise ValueError(f"lam must be >= 0 and finite, got {self.lam!r}")
        if not (math.isfinite(self.step_fraction) and self.step_fraction > 0):
            raise ValueError(f"step_fraction must be > 0, got {self.step_fraction!r}")
        if self.trigger_um is not None and not self.trigger_um >= 0:
            raise ValueError(f"trigger_um must be >= 0 µm or None, got {self.trigger_um!r}")

    # -- the session --------------------------------------------------------------------------
    def run(
        self,
        plant: Any,
        trajectory: Any,
        feedback: Any = None,
        *,
        seed: int | None = None,
    ) -> LearningCurve:
        """Run ``n_runs`` closed-loop runs of ``trajectory``, learning between runs.

        Parameters
        ----------
        plant : Plant
            Any Plant (the built-in stage runs compiled).
        trajectory : Trajectory
            Reference tracked in every run.
        feedback : Feedback, optional
            Feedback law, e.g. ``design_for_stage(stage).controller()``.
        seed : int, optional
            Noise seed of every run (``closed_loop.simulate``).

        Returns
        -------
        LearningCurve
            e_max and e_rms per run (µm); also stored as ``curve_``, the network as
            ``network_``.
        """
        from piezo_opt.closed_loop import simulate  # closed_loop imports nothing from here

        self._check()
        t_start = time.perf_counter()
        j = self._n_hidden()
        if self.network is not None:
            scaler: FeatureScaler | None = self.network.scaler_
            theta: np.ndarray | None = self.network.theta_.copy()
        else:
            scaler = None if self.features == "output" else self._scaler(trajectory.features())
            theta = None
        rng = np.random.default_rng(self.seed)
        records: list[RunRecord] = []
        active = self.trigger_um is None
        triggered = 1 if active else None
        stopped: int | None = None
        reason = "n_runs"
        best = (math.inf, 0, theta)
        last_learned_rms: float | None = None
        for k in range(1, self.n_runs + 1):
            ff = None if theta is None else self._make_network(theta, scaler)
            res = simulate(plant, trajectory, ff, feedback, seed=seed)
            e_rms = res.e_rms_um
            rec = RunRecord(
                run=k,
                e_max_um=res.e_max_um,
                e_rms_um=e_rms,
                e_max_measured_um=res.e_max_measured_um,
                e_rms_measured_um=res.e_rms_measured_um,
                n_saturated=int(res.n_saturated),
            )
            if e_rms < best[0]:
                best = (e_rms, k, None if theta is None else theta.copy())
            if stopped is None and not active and e_rms > self.trigger_um:
                active, triggered = True, k
            if stopped is None and active:
                if last_learned_rms is not None and e_rms > (1 + self.rise_tol) * best[0]:
                    stopped, reason = k, "diverging"
                    theta = None if best[2] is None else best[2].copy()
                elif (
                    last_learned_rms is not None
                    and abs(e_rms - last_learned_rms) <= self.rtol * last_learned_rms
                ):
                    stopped, reason = k, "converged"
                else:
                    data = self._dataset(res)
                    if scaler is None:
                        scaler = self._scaler(data.X)
                    x = scaler.transform(data.X)
                    if theta is None:
                        theta = self._initial_theta(x, data.U, j, rng)
                    theta, info = self._learn(theta, x, data.U, j)
                    rec = dataclasses.replace(rec, learned=True, **info)
                    last_learned_rms = e_rms
            records.append(rec)
            self.last_result_ = res
        if triggered is None:
            reason = "not_triggered"
        self.network_ = None
        if theta is not None and scaler is not None:
            final = best[2] if reason == "diverging" and best[2] is not None else theta
            self.network_ = self._make_network(final, scaler)
        self.curve_ = LearningCurve(
            runs=tuple(records),
            trajectory=getattr(trajectory, "name", ""),
            mode=self.mode,
            features=self.features,
            triggered_at_run=triggered,
            stopped_at_run=stopped,
            stop_reason=reason,
            best_run=int(np.argmin([r.e_rms_um for r in records]) + 1),
            wall_time_s=time.perf_counter() - t_start,
            settings=self.get_params(),
        )
        return self.curve_

    # -- pieces ----------------------------------------------------------------------------
    def _scaler(self, X: np.ndarray) -> FeatureScaler:
        return FeatureScaler.from_data(X, self.compress)

    def _dataset(self, res: Any) -> Any:
        from piezo_opt.training.dataset import Dataset

        return Dataset.from_result(
            res,
            skip_periods=self.skip_periods,
            features=self.features,
            filter_hz=self.filter_hz,
            max_samples=self.samples_per_run,
        )

    def _initial_theta(
        self, x: np.ndarray, u: np.ndarray, n_hidden: int, rng: np.random.Generator
    ) -> np.ndarray:
        from piezo_opt.training.offline import initial_theta

        theta = initial_theta(x, u, n_hidden, self._width_bounds(), rng)
        if self.init == "zero":
            theta[5 * n_hidden :] = 0.0
        return theta

    def _make_network(self, theta: np.ndarray, scaler: FeatureScaler) -> RBFNetwork:
        base = self.network
        if base is None:
            base = RBFNetwork(
                self._n_hidden(),
                width_bounds=self._width_bounds(),
                output_bounds=self._output_bounds(),
                regularization=tuple(np.broadcast_to(np.asarray(self.lam, float), (3,))),
                compress=scaler.compress,
                seed=self.seed,
            )
        c, b, w = unpack_theta(theta, self._n_hidden())
        return RBFNetwork.from_dict(
            {
                "hyper_parameters": base.get_params(),
                "scaler": scaler.to_dict(),
                "centers": c.tolist(),
                "widths": b.tolist(),
                "weights_v": w.tolist(),
            }
        )

    def _rates(self, theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int) -> np.ndarray:
        """Learning rates per group: given, or α / L_g from the Gauss–Newton blocks."""
        if not isinstance(self.eta, str):
            return np.asarray(self.eta, dtype=float)
        from piezo_opt.training.offline import residual_jacobian_function

        key = ("jac", n_hidden)
        if key not in _CACHE:
            _CACHE[key] = ChunkedMap(residual_jacobian_function(n_hidden), chunk=500)
        jac = _CACHE[key](theta, np.column_stack([x, u]))[:, 1:]
        j = n_hidden
        rates = []
        for sl in (slice(0, 4 * j), slice(4 * j, 5 * j), slice(5 * j, 6 * j)):
            block = jac[:, sl]
            lip = float(np.linalg.eigvalsh(block.T @ block / x.shape[0])[-1])
            rates.append(self.step_fraction / lip if lip > 0 else 0.0)
        return np.array(rates)

    def _learn(
        self, theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Apply the update law to one run's samples; returns (θ, record fields)."""
        n = x.shape[0]
        lam = np.broadcast_to(np.asarray(self.lam, dtype=float), (3,))
        lam_full = per_group(lam, n_hidden) / (n if self.mode == "per-run" else 1)

        def objective(th: np.ndarray) -> float:
            # E_l of the mode divided by N: mean ½ e² plus the regulariser's share
            return _mean_loss(th, x, u, n_hidden) + 0.5 * float(np.sum(lam_full * th * th))

        loss0 = _mean_loss(theta, x, u, n_hidden)
        obj0 = objective(theta)
        eta = self._rates(theta, x, u, n_hidden)
        wb, ob = self._width_bounds(), self._output_bounds()
        status = STATUS_OK
        for _ in range(6):  # halve the rates if the loss went up
            if self.mode == "per-run":
                ev = _per_run_evaluator(n_hidden, n, wb, ob)
                ev.w[:] = np.concatenate([x.ravel(), u])
                ev.p[:] = np.concatenate([eta / n, lam])
                ev.x[:] = theta
                for _ in range(self.epochs):
                    ev()
                    status = int(ev.out[0])
                    if status != STATUS_OK:
                        break
                    ev.x[:] = ev.x_next
                new = ev.x.copy()
            else:
                runner = _per_sample_runner(n_hidden, wb, ob)
                w = np.column_stack([x, u])
                p = np.concatenate([eta, lam])
                new = theta.copy()
                for _ in range(self.epochs):
                    out, th = runner.run(new, w, p)
                    bad = np.flatnonzero(out[:, 0] != STATUS_OK)
                    status = int(out[bad[0], 0]) if bad.size else STATUS_OK
                    if bad.size:
                        break
                    new = th
            if status == STATUS_OK and objective(new) <= obj0:
                break
            eta = eta / 2
        else:
            new = theta
        loss1 = _mean_loss(new, x, u, n_hidden)
        info = {
            "epochs": int(self.epochs),
            "loss_before_v2": loss0,
            "loss_after_v2": loss1,
            "eta": tuple(float(v) for v in eta),
            "status": status,
        }
        return new, info
