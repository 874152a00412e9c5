"""The update law applied to a run's samples: compiled evaluators and the descent of one run.

The run-to-run learner (:class:`~piezo_opt.learning.learner.RunToRunLearner`) learns from a
run through :func:`learn_samples`, which applies the law of :mod:`~piezo_opt.learning.law`
``epochs`` times with compiled objects built once per node count and bounds and kept in the
process-wide cache (:func:`~piezo_opt.compiled.memoize`): :func:`per_run_descent` (the
per-run law epoch after epoch, the run's sums formed in a compiled loop),
:func:`per_sample_runner` (the per-sample law streamed over a run) and :func:`run_jacobian`
(the residual Jacobian of the 'auto' learning rates).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.compiled import ChunkedMap, ChunkedRunner, StepEvaluator, memoize
from piezo_opt.learning.law import (
    STATUS_OK,
    auto_rates,
    run_update_parts,
    update_law,
)
from piezo_opt.rbf.core import N_FEATURES, per_group, rbf_forward, unpack_theta
from piezo_opt.training.problem import residual_jacobian_function

__all__ = [
    "RATE_HALVINGS",
    "PerRunDescent",
    "learn_samples",
    "mean_loss",
    "per_run_descent",
    "per_sample_runner",
    "run_jacobian",
]

#: Halvings of the learning rates in one learning run before it keeps the θ it started from.
RATE_HALVINGS = 6


class PerRunDescent:
    """The per-run law applied epoch after epoch, compiled.

    Each epoch sums the sample term over the run in a compiled loop (the sum is the loop's
    state: no per-sample gradients are stored, and one object serves every run length) and
    then takes the step on the sums; the halves are those of
    :func:`~piezo_opt.learning.law.run_update_parts`, the sums formed in sample order from 0
    as :func:`~piezo_opt.learning.law.run_update_law` forms them, so θ comes out bit for bit
    the same. Build it with :func:`per_run_descent` (cached).

    Parameters
    ----------
    n_hidden : int
        Hidden nodes J.
    width_bounds : (float, float)
        Projection interval [b_min, b_max] of the widths (scaled-feature units).
    """

    def __init__(self, n_hidden: int, width_bounds: Sequence[float]) -> None:
        term, step = run_update_parts(n_hidden, width_bounds=width_bounds)
        j = n_hidden
        acc = ca.SX.sym("x", 6 * j + 2)
        w = ca.SX.sym("w", N_FEATURES + 1)
        theta = ca.SX.sym("p", 6 * j)
        grad, u_n, bad_in, bad_out = term(theta, w[:N_FEATURES], w[N_FEATURES])
        accumulate = ca.Function(
            f"rbf_run_sum_{j}",
            [acc, w, theta],
            [acc + ca.vertcat(grad, bad_in, bad_out), u_n],
            ["x", "w", "p"],
            ["x_next", "out"],
        )
        th = ca.SX.sym("x", 6 * j)
        sums = ca.SX.sym("w", 6 * j + 2)
        rates = ca.SX.sym("p", 6)
        th_next, status = step(th, sums[: 6 * j], rates[:3], rates[3:], sums[6 * j :])
        self._sum = ChunkedRunner(accumulate, chunk=500)
        self._step = StepEvaluator(
            ca.Function(
                f"rbf_run_descent_{j}",
                [th, sums, rates],
                [th_next, status],
                ["x", "w", "p"],
                ["x_next", "out"],
            )
        )
        self._zeros = np.zeros(6 * j + 2)

    def __call__(
        self, theta: np.ndarray, x: np.ndarray, u: np.ndarray, p: np.ndarray, epochs: int
    ) -> tuple[np.ndarray, int]:
        """Apply up to ``epochs`` steps from ``theta`` on the samples (x (N, 4), u (N,), V).

        ``p`` = [η (3) for the summed gradient, λ (3)]. Stops at the first step whose status
        is not :data:`~piezo_opt.learning.law.STATUS_OK`; returns (θ before that step, or
        after the last, and the last status).
        """
        w = np.ascontiguousarray(np.column_stack([x, u]), dtype=float)
        ev = self._step
        ev.p[:] = p
        ev.x[:] = theta
        status = STATUS_OK
        for _ in range(epochs):
            _, ev.w[:] = self._sum.run(self._zeros, w, ev.x)
            ev()
            status = int(ev.out[0])
            if status != STATUS_OK:
                break
            ev.x[:] = ev.x_next
        return ev.x.copy(), status


def per_run_descent(n_hidden: int, width_bounds: Sequence[float]) -> PerRunDescent:
    """Return the compiled per-run law of J nodes (built once per J and bounds, cached)."""
    key = ("run-descent", n_hidden, tuple(width_bounds))
    return memoize("learning", key, lambda: PerRunDescent(n_hidden, tuple(width_bounds)))


def per_sample_runner(
    n_hidden: int, width_bounds: Sequence[float], output_bounds: Sequence[float]
) -> ChunkedRunner:
    """Return the compiled per-sample law streamed over a run (cached per J and bounds).

    A :class:`~piezo_opt.compiled.ChunkedRunner` of
    :func:`~piezo_opt.learning.law.update_law`: its state is θ, each sample's input
    ``w = [x (4), U (V)]`` and its parameters ``p = [η (3), λ (3)]``; each sample's output
    is ``[status, U_n (V)]``.
    """

    def build() -> ChunkedRunner:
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
        return ChunkedRunner(step, chunk=500)

    return memoize(
        "learning", ("sample", n_hidden, tuple(width_bounds), tuple(output_bounds)), build
    )


def run_jacobian(n_hidden: int) -> ChunkedMap:
    """Return the compiled residual Jacobian over a run's samples (cached per J).

    A :class:`~piezo_opt.compiled.ChunkedMap` of
    :func:`~piezo_opt.training.problem.residual_jacobian_function`, called as
    ``(theta, [x, U]) -> [residual, ∂residual/∂θ]`` per sample: what
    :func:`~piezo_opt.learning.law.auto_rates`
    takes (without the first column).
    """
    return memoize(
        "learning",
        ("jac", n_hidden),
        lambda: ChunkedMap(residual_jacobian_function(n_hidden), chunk=500),
    )


def mean_loss(theta: np.ndarray, x: np.ndarray, u: np.ndarray, n_hidden: int) -> float:
    """Return the mean ½ (U − U_n)² over the samples (V²), NaN or inf where the fit is."""
    c, b, w = unpack_theta(theta, n_hidden)
    with np.errstate(all="ignore"):
        e = u - rbf_forward(x, c, b, w)
        return float(0.5 * np.mean(e * e))


def _rates(
    eta: str | Sequence[float],
    step_fraction: float,
    theta: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    n_hidden: int,
) -> np.ndarray:
    """Learning rates per group: given, or α / L_g from the Gauss–Newton blocks."""
    if not isinstance(eta, str):
        return np.asarray(eta, dtype=float)
    jac = run_jacobian(n_hidden)(theta, np.column_stack([x, u]))[:, 1:]
    return auto_rates(jac, n_hidden, step_fraction)


def _apply_law(
    theta: np.ndarray,
    w: tuple[np.ndarray, np.ndarray],
    eta: np.ndarray,
    lam: np.ndarray,
    *,
    mode: str,
    epochs: int,
    bounds: tuple[Sequence[float], Sequence[float]],
) -> tuple[np.ndarray, int]:
    """Apply the mode's law ``epochs`` times from θ; return (θ, status of the last step)."""
    x, u = w
    n_hidden = theta.size // 6
    width_bounds, output_bounds = bounds
    if mode == "per-run":
        descent = per_run_descent(n_hidden, width_bounds)
        return descent(theta, x, u, np.concatenate([eta / x.shape[0], lam]), epochs)
    runner = per_sample_runner(n_hidden, width_bounds, output_bounds)
    xu = np.column_stack([x, u])
    p = np.concatenate([eta, lam])
    new, status = theta.copy(), STATUS_OK
    for _ in range(epochs):
        out, th = runner.run(new, xu, p)
        bad = np.flatnonzero(out[:, 0] != STATUS_OK)
        status = int(out[bad[0], 0]) if bad.size else STATUS_OK
        if bad.size:
            break
        new = th
    return new, status


def learn_samples(
    theta: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    *,
    mode: str,
    epochs: int,
    eta: str | Sequence[float],
    step_fraction: float,
    lam: Sequence[float],
    width_bounds: Sequence[float],
    output_bounds: Sequence[float],
) -> tuple[np.ndarray, dict[str, Any]]:
    """Apply the update law to one run's samples, halving the rates if the objective rose.

    The law of ``mode`` is applied ``epochs`` times from θ; if it fails (a status not
    :data:`~piezo_opt.learning.law.STATUS_OK`) or the objective (mean ½ e² plus the
    regulariser's share of E_l / N) went up, the rates are halved and it starts again from
    θ, at most :data:`RATE_HALVINGS` times; after that θ is kept.

    Parameters
    ----------
    theta : numpy.ndarray, shape (6J,)
        Parameters θ = [C row-major, b, w] to start from.
    x : numpy.ndarray, shape (N, 4)
        Scaled features of the run's samples, in time order.
    u : numpy.ndarray, shape (N,)
        Target control of each sample (V).
    mode : {'per-run', 'per-sample'}
        The per-run law (the rates act on the mean gradient) or the per-sample law streamed
        over the samples (the rates act per sample).
    epochs : int
        Steps (per-run) or passes (per-sample).
    eta : 'auto' or (float, float, float)
        Learning rates (C, b, w); 'auto': ``step_fraction / L_g`` per group
        (:func:`~piezo_opt.learning.law.auto_rates` on :func:`run_jacobian`).
    step_fraction : float
        α of the 'auto' rates.
    lam : (float, float, float)
        λ of eq. 15 per group (C, b, w).
    width_bounds : (float, float)
        [b_min, b_max] (scaled-feature units).
    output_bounds : (float, float)
        Saturation of U_n (V) of the per-sample law.

    Returns
    -------
    theta : numpy.ndarray
        The learned θ (the start θ when every try failed).
    info : dict
        ``epochs``, ``loss_before_v2``, ``loss_after_v2`` (V², mean ½ e²), ``eta`` (the
        rates of the last try) and ``status``.
    """
    n_hidden = theta.size // 6
    lam = np.asarray(lam, dtype=float)
    lam_full = per_group(lam, n_hidden) / (x.shape[0] if mode == "per-run" else 1)

    def regulariser(th: np.ndarray) -> float:
        # the regulariser's share of E_l of the mode divided by N (E_l / N = mean ½ e² + it)
        return 0.5 * float(np.sum(lam_full * th * th))

    loss0 = mean_loss(theta, x, u, n_hidden)
    obj0 = loss0 + regulariser(theta)
    rates = _rates(eta, step_fraction, theta, x, u, n_hidden)
    status = STATUS_OK
    for _ in range(RATE_HALVINGS):
        new, status = _apply_law(
            theta,
            (x, u),
            rates,
            lam,
            mode=mode,
            epochs=epochs,
            bounds=(width_bounds, output_bounds),
        )
        if status == STATUS_OK:
            loss1 = mean_loss(new, x, u, n_hidden)
            if loss1 + regulariser(new) <= obj0:
                break
        rates = rates / 2
    else:
        new, loss1 = theta, loss0
    info = {
        "epochs": int(epochs),
        "loss_before_v2": loss0,
        "loss_after_v2": loss1,
        "eta": tuple(float(v) for v in rates),
        "status": status,
    }
    return new, info
