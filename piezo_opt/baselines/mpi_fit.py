"""Identification of an invertible MPI model from measured input and output.

Identification (:func:`identify_mpi`) uses the fact that the *inverse* dead zones make the
error linear in all weights: with output thresholds ``h_j`` (µm) chosen from the data range,
``Σ_i a_i z_i[u] + c = (y − h_0) + Σ_{j≥1} β_j max(y − h_j, 0)``; the play weights ``a`` (µm/V),
the constant ``c`` (µm, absorbs any output offset) and the inverse dead-zone weights ``β`` are
one bounded linear least-squares problem (``scipy.optimize.lsq_linear``, BVLS; ``β_0 = 1``
fixes the scale) once the variables are the partial sums, on which the invertibility
conditions are simple bounds. The forward model follows from the closed-form inverse of the
dead zones and is returned in the canonical scaling ``Σ w_i = 1``, ``ws_0 = 1``
(:meth:`~piezo_opt.baselines.mpi.MPIModel.normalized`).

The model itself and its inverse are in :mod:`piezo_opt.baselines.mpi`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import signal
from scipy.optimize import lsq_linear

from piezo_opt.baselines.mpi import (
    DEFAULT_N_DZ,
    DEFAULT_N_PLAY,
    MPIModel,
    default_play_thresholds,
    wiped_out_index,
)
from piezo_opt.plant.hysteresis import play_update

__all__ = ["MPIFit", "identify_mpi", "predict_delayed"]


@dataclass(frozen=True, eq=False)
class MPIFit:
    """Result of :func:`identify_mpi`.

    Attributes
    ----------
    model : MPIModel
        Identified model in canonical form (``Σ w = 1``, ``ws_0 = 1``).
    fit_rmse_um : float
        RMS of ``y − model output`` over the fitted samples (µm).
    equation_rmse_um : float
        RMS residual of the linear least-squares problem (µm, in the inverse domain).
    n_samples, n_fit_samples : int
        Samples given and samples fitted (after the delay and the initial transient).
    first_fit_sample : int
        Index of the first fitted sample of ``y``.
    delay_samples : int
        Samples between an input and its effect in y that the fit assumed.
    output_thresholds_um : numpy.ndarray
        Output-side dead-zone thresholds h_j used in the fit (µm).
    active_constraints : int
        Number of invertibility bounds active at the solution.

    """

    model: MPIModel
    fit_rmse_um: float
    equation_rmse_um: float
    n_samples: int
    n_fit_samples: int
    first_fit_sample: int
    delay_samples: int
    output_thresholds_um: np.ndarray
    active_constraints: int

    def predict(self, u_v: np.ndarray) -> np.ndarray:
        """Model prediction of y for input u with the fit's delay and initial state (µm).

        The play state starts relaxed
        (:meth:`~piezo_opt.baselines.mpi.MPIModel.relaxed_state`); the first
        ``delay_samples`` outputs repeat the first prediction.
        """
        return predict_delayed(self.model, u_v, self.delay_samples)

    def report(self) -> dict[str, Any]:
        """Identification report as plain JSON-ready data."""
        return {
            "model": self.model.to_dict(),
            "fit_rmse_um": self.fit_rmse_um,
            "equation_rmse_um": self.equation_rmse_um,
            "n_samples": self.n_samples,
            "n_fit_samples": self.n_fit_samples,
            "first_fit_sample": self.first_fit_sample,
            "delay_samples": self.delay_samples,
            "output_thresholds_um": [float(v) for v in self.output_thresholds_um],
            "active_invertibility_bounds": self.active_constraints,
            "invertibility": self.model.invertibility_margins(),
        }


def predict_delayed(model: MPIModel, u_v: np.ndarray, delay_samples: int = 1) -> np.ndarray:
    """Predict measured positions ``y[k] = model(u)[k − delay]`` (µm) from the relaxed state.

    Parameters
    ----------
    model : MPIModel
        The hysteresis model.
    u_v : numpy.ndarray
        Applied input (V).
    delay_samples : int, default 1
        Samples between an input and its effect in y (1 for runs recorded by
        :func:`piezo_opt.closed_loop.simulate`).

    Returns
    -------
    numpy.ndarray
        Predicted positions (µm), same length as ``u_v``.

    """
    u = np.asarray(u_v, dtype=float)
    x = model.forward(u)
    if delay_samples <= 0:
        return x
    return np.concatenate([np.full(delay_samples, x[0]), x[:-delay_samples]])[: u.size]


def identify_mpi(
    u_v: Any,
    y_um: Any,
    *,
    n_play: int = DEFAULT_N_PLAY,
    n_dz: int = DEFAULT_N_DZ,
    thresholds_v: Any = None,
    output_thresholds_um: Any = None,
    delay_samples: int = 1,
    skip_transient: bool = True,
    min_partial_sum: float = 1e-3,
    lowpass_hz: float | None = None,
    fs_hz: float | None = None,
) -> MPIFit:
    """Identify an invertible MPI model from measured input and output.

    Thresholds come from the data range
    (:func:`~piezo_opt.baselines.mpi.default_play_thresholds`; output thresholds
    ``h_j = min y + j (max y − min y) / n_dz``), the weights from one bounded
    linear least-squares problem in the inverse dead-zone domain (see the module notes),
    with the invertibility conditions imposed as bounds on the partial sums (each
    ``≥ min_partial_sum`` times its natural scale). Any output offset is absorbed.

    Parameters
    ----------
    u_v : array_like, shape (N,)
        Applied input (V).
    y_um : array_like, shape (N,)
        Measured position (µm), noisy.
    n_play : int, default 7
        Play operators (with the linear one) when ``thresholds_v`` is not given.
    n_dz : int, default 3
        Dead zones (with the linear one) when ``output_thresholds_um`` is not given.
    thresholds_v : array_like, optional
        Play thresholds (V), ``r_0 = 0``, increasing.
    output_thresholds_um : array_like, optional
        Output-side dead-zone thresholds h_j (µm), increasing; h_0 is only a reference.
    delay_samples : int, default 1
        Samples between an input and its effect in y: y[k + delay] is paired with u[k].
        1 for runs recorded by :func:`piezo_opt.closed_loop.simulate` (and CSV files from
        :class:`~piezo_opt.io.RecordedRun`), where y[k] is the position before u[k] acts.
    skip_transient : bool, default True
        Fit only samples after the unknown initial play state is wiped out
        (:func:`~piezo_opt.baselines.mpi.wiped_out_index`); all samples if that never
        happens. The play state starts relaxed (a descent to 0 V, ``z_i = r_i``: a stage
        after reset or switched off) either way.
    min_partial_sum : float, default 1e-3
        Relative lower bound on the partial sums (invertibility margin).
    lowpass_hz : float, optional
        Filter both sides of the (linear) fit equation with a zero-phase 4th-order
        Butterworth low-pass at this frequency (Hz) before solving, so that dynamics in a
        record (a resonance excited by broadband content) do not bias the static model.
        Needs ``fs_hz``. Default: no filtering.
    fs_hz : float, optional
        Sample rate (Hz), needed with ``lowpass_hz``.

    Returns
    -------
    MPIFit
        The canonical model, fit RMSE (µm) and the fit details.

    Raises
    ------
    ValueError
        On mis-shaped or non-finite data, a constant input, an output falling with the
        input, too few samples, or non-increasing thresholds.

    """
    u, y, delay = _check_records(u_v, y_um, delay_samples)
    r = _play_thresholds(u, n_play, thresholds_v)
    # pair u[k] with y[k + delay]
    u_fit = u[: u.size - delay]
    y_fit = y[delay:]
    start = _first_fit_sample(u_fit, r, skip_transient)
    _check_rising(u_fit, y_fit)
    z = _play_regressors(u_fit, r)[start:]
    yf = y_fit[start:]
    n_par = r.size + n_dz + 1
    if yf.size < 2 * n_par:
        raise ValueError(f"too few samples to fit: {yf.size} for {n_par} parameters")
    h = _output_thresholds(yf, n_dz, output_thresholds_um)
    a_mat, b = _fit_equation(z, yf, h)
    a_eq, b_eq = _lowpass_equation(a_mat, b, lowpass_hz, fs_hz)
    slope = float(np.ptp(yf) / max(np.ptp(u_fit), 1e-12))
    coef, active = _solve_partial_sums(a_eq, b_eq, r.size, h.size, slope, min_partial_sum)
    n = r.size
    a = coef[:n]
    c = float(coef[n])
    beta = np.concatenate([[1.0], coef[n + 1 :]])
    eq_rmse = float(np.sqrt(np.mean((a_mat @ coef - b) ** 2)))
    model = _model_from_equation(r, a, c, h, beta)
    x_pred = model.forward(u_fit)
    fit_rmse = float(np.sqrt(np.mean((x_pred[start:] - yf) ** 2)))
    return MPIFit(
        model=model,
        fit_rmse_um=fit_rmse,
        equation_rmse_um=eq_rmse,
        n_samples=int(u.size),
        n_fit_samples=int(yf.size),
        first_fit_sample=int(start + delay),
        delay_samples=delay,
        output_thresholds_um=h,
        active_constraints=active,
    )


def _check_records(u_v: Any, y_um: Any, delay_samples: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Return input (V), output (µm) and delay checked: 1-D, equal length, finite."""
    u = np.asarray(u_v, dtype=float)
    y = np.asarray(y_um, dtype=float)
    if u.ndim != 1 or y.shape != u.shape:
        raise ValueError(f"u and y must be 1-D of equal length, got {u.shape} and {y.shape}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("u and y must be finite")
    delay = int(delay_samples)
    if delay < 0 or delay >= u.size:
        raise ValueError(f"delay_samples must be in [0, {u.size}), got {delay_samples}")
    return u, y, delay


def _play_thresholds(u: np.ndarray, n_play: int, thresholds_v: Any) -> np.ndarray:
    """Play thresholds (V): given, or ``default_play_thresholds`` of the input range."""
    r = (
        default_play_thresholds(u, n_play)
        if thresholds_v is None
        else np.asarray(thresholds_v, dtype=float)
    )
    if r[0] != 0.0 or np.any(np.diff(r) <= 0):
        raise ValueError(f"thresholds_v must start at 0 V and increase strictly, got {r}")
    return r


def _first_fit_sample(u_fit: np.ndarray, r: np.ndarray, skip_transient: bool) -> int:
    """First fitted sample: after the initial play state is wiped out, if enough remain."""
    if skip_transient:
        idx = wiped_out_index(u_fit, float(r[-1]))
        if idx is not None and u_fit.size - idx >= max(10 * (r.size + 4), u_fit.size // 5):
            return idx
    return 0


def _check_rising(u_fit: np.ndarray, y_fit: np.ndarray) -> None:
    """Refuse a constant record or an output falling with the input."""
    if np.ptp(u_fit) == 0 or np.ptp(y_fit) == 0:
        raise ValueError("u or y is constant: no hysteresis can be identified")
    if np.corrcoef(u_fit, y_fit)[0, 1] <= 0:
        raise ValueError(
            "y does not increase with u (negative correlation): an MPI model needs a "
            "rising input-output map; check the sign of the sensor or of u"
        )


def _output_thresholds(yf: np.ndarray, n_dz: int, output_thresholds_um: Any) -> np.ndarray:
    """Output-side dead-zone thresholds h_j (µm): given, or ``n_dz`` even steps over y."""
    if output_thresholds_um is None:
        y_lo, y_hi = float(np.min(yf)), float(np.max(yf))
        if not y_hi > y_lo:
            raise ValueError("the output y is constant: no hysteresis can be identified")
        return y_lo + np.arange(n_dz) * (y_hi - y_lo) / n_dz
    h = np.asarray(output_thresholds_um, dtype=float)
    if h.ndim != 1 or h.size == 0 or np.any(np.diff(h) <= 0):
        raise ValueError(f"output_thresholds_um must increase strictly, got {h}")
    return h


def _fit_equation(z: np.ndarray, yf: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear fit equation ``Σ a_i z_i + c − Σ_{j≥1} β_j φ_j = y − h_0``, φ_j = max(y − h_j, 0).

    Returns the matrix (columns z, 1, −φ) and the right-hand side (µm).
    """
    phi = np.maximum(yf[:, None] - h[None, 1:], 0.0)
    a_mat = np.hstack([z, np.ones((yf.size, 1)), -phi])
    return a_mat, yf - h[0]


def _lowpass_equation(
    a_mat: np.ndarray, b: np.ndarray, lowpass_hz: float | None, fs_hz: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Both sides of the fit equation, zero-phase low-passed at ``lowpass_hz`` if given."""
    if lowpass_hz is None:
        return a_mat, b
    if fs_hz is None or not 0 < lowpass_hz < fs_hz / 2:
        raise ValueError(f"lowpass_hz = {lowpass_hz} needs fs_hz and must lie in (0, fs/2)")
    sos = signal.butter(4, lowpass_hz, fs=fs_hz, output="sos")
    return signal.sosfiltfilt(sos, a_mat, axis=0), signal.sosfiltfilt(sos, b)


def _partial_sum_map(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear map ``[a, c, β] = T x + t0`` from the partial-sum variables of the fit.

    x holds the play partial sums s (n), the offset c and the inverse dead-zone partial
    sums B_1.. (m − 1), with B_0 = 1.
    """
    t_mat = np.zeros((n + 1 + m - 1, n + 1 + m - 1))
    t0 = np.zeros(n + 1 + m - 1)
    for i in range(n):
        t_mat[i, i] = 1.0
        if i > 0:
            t_mat[i, i - 1] = -1.0
    t_mat[n, n] = 1.0
    for j in range(1, m):
        col = n + j
        t_mat[col, col] = 1.0
        if j > 1:
            t_mat[col, col - 1] = -1.0
        else:
            t0[col] = -1.0
    return t_mat, t0


def _solve_partial_sums(
    a_eq: np.ndarray, b_eq: np.ndarray, n: int, m: int, slope: float, min_partial_sum: float
) -> tuple[np.ndarray, int]:
    """Solve the fit for the partial sums under the invertibility bounds (BVLS).

    The play partial sums are bounded below by ``min_partial_sum · slope`` (µm/V), the
    inverse dead-zone ones by ``min_partial_sum``; columns are scaled to unit norm.

    Returns
    -------
    coef : numpy.ndarray
        ``[a, c, β_1..]``: play weights, offset and inverse dead-zone weights.
    active : int
        Number of bounds active at the solution.
    """
    t_mat, t0 = _partial_sum_map(n, m)
    a_x = a_eq @ t_mat
    b_x = b_eq - a_eq @ t0
    lower = np.concatenate(
        [
            np.full(n, min_partial_sum * slope),
            [-np.inf],
            np.full(m - 1, min_partial_sum),
        ]
    )
    scale = np.linalg.norm(a_x, axis=0)
    scale[scale == 0] = 1.0
    sol = lsq_linear(
        a_x / scale,
        b_x,
        bounds=(lower * scale, np.full(lower.size, np.inf)),
        method="bvls",
        tol=1e-14,
    )
    x = sol.x / scale
    active = int(np.sum(np.isclose(x, lower, rtol=1e-9, atol=0) & np.isfinite(lower)))
    return t_mat @ x + t0, active


def _play_regressors(u: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Play outputs for every sample from the relaxed state ``z = r`` (V), shape (N, n)."""
    z = r.copy()
    out = np.empty((u.size, r.size))
    for k, uk in enumerate(u.tolist()):
        z = play_update(z, uk, r)
        out[k] = z
    return out


def _model_from_equation(
    r: np.ndarray, a: np.ndarray, c: float, h: np.ndarray, beta: np.ndarray
) -> MPIModel:
    """Canonical forward model from ``Σ a_i z_i + c = (y − h_0) + Σ β_j max(y − h_j, 0)``."""
    s = float(a.sum())
    bsum = np.cumsum(beta)
    # kinks of the inverse dead zones in q = Σ a z + c (µm): δ_j = S'(h_j)
    delta = np.array([np.dot(beta[:j], h[j] - h[:j]) for j in range(h.size)])
    ws = np.empty_like(beta)
    ws[0] = 1.0 / beta[0]
    ws[1:] = -beta[1:] / (bsum[1:] * bsum[:-1])
    return MPIModel(
        thresholds_v=r,
        weights=a / s,
        dz_thresholds_v=(delta - c) / s,
        dz_weights=ws / ws[0],
        gain_um=s * ws[0],
        offset_um=float(h[0]),
    )
