"""Bode and sensitivity figures of a designed feedback loop."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import control
import matplotlib
import numpy as np
from matplotlib.figure import Figure

from piezo_opt.control.design import FeedbackDesign
from piezo_opt.control.frequency import bandwidth_from_grid, check_model, freqresp, frequency_grid
from piezo_opt.control.pid import PIDGains, controller_tf
from piezo_opt.io import save_figure

__all__ = [
    "plot_loop",
]


# --------------------------------------------------------------------------------------------
# plotting
# --------------------------------------------------------------------------------------------
#: With more models than this, only the first (nominal) gets its own colour and legend entry.
_MAX_LEGEND_MODELS = 8


def plot_loop(
    design_or_gains: FeedbackDesign | PIDGains,
    models: Sequence[control.TransferFunction | control.StateSpace]
    | control.TransferFunction
    | control.StateSpace,
    path: str | os.PathLike[str] | None = None,
    *,
    labels: Sequence[str] | None = None,
    ms_max_db: float = 6.0,
    n_freq: int = 2000,
) -> Figure:
    """Plot the Bode diagram of ``L = C·G`` and |S|, |T| for each model.

    The |T| axes mark the −3 dB level and each model's −3 dB bandwidth (dotted line and dot,
    interpolated on the plot grid); the |S| axes mark the ``ms_max_db`` limit. No pyplot state
    is used (a bare :class:`matplotlib.figure.Figure`), so it is safe with the Agg backend.

    Parameters
    ----------
    design_or_gains : FeedbackDesign or PIDGains
        Controller to plot.
    models : sequence of LTI
        Discrete plant models u [V] → y [µm] (``dt = 1/fs_hz``).
    path : str or os.PathLike or None, optional
        If given, save the figure there atomically (temporary file + ``os.replace``); the
        format follows the suffix (default PNG).
    labels : sequence of str or None, optional
        Legend labels per model (default ``model 0``, ``model 1``, ...). With more than
        eight models the first (nominal) one is drawn in colour with its label and the
        others as one grey family (its −3 dB mark only for the nominal model).
    ms_max_db : float, optional
        Sensitivity limit drawn on the |S| axes [dB] (default 6 dB).
    n_freq : int, optional
        Number of plotted frequencies.

    Returns
    -------
    matplotlib.figure.Figure
        Figure with four axes: |L| [dB], ∠L [deg], |S| [dB], |T| [dB] versus frequency [Hz].

    """
    gains = _gains_of(design_or_gains)
    if isinstance(models, (control.TransferFunction, control.StateSpace)):
        models = [models]
    models = list(models)
    if labels is None:
        labels = [f"model {i}" for i in range(len(models))]
    if len(labels) != len(models):
        raise ValueError("labels must have one entry per model")
    omega = frequency_grid(gains.fs_hz, n_freq, 1.0)
    f_hz = omega / (2.0 * np.pi)
    C = controller_tf(gains)

    fig = Figure(figsize=(11.0, 7.5), layout="constrained")
    ax = fig.subplots(2, 2, sharex=True)
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key().get("color", ["C0"])
    # a large model set: the nominal (first) model in colour, the others as one grey family
    many = len(models) > _MAX_LEGEND_MODELS
    for i, (model, label) in enumerate(zip(models, labels, strict=True)):
        check_model(model, gains.ts_s)
        if many and i > 0:
            style = {"color": "0.6", "lw": 0.6, "alpha": 0.6}
            label = f"{len(models) - 1} other models of the set" if i == 1 else "_nolegend_"
        else:
            style = {"color": colors[i % len(colors)], "lw": 1.5}
        lr = _loop_response(control.series(C, model), omega)
        _plot_model(ax, f_hz, lr, label, style, mark_bandwidth=not (many and i > 0))
    _decorate(ax, f_hz, ms_max_db)
    if path is not None:
        save_figure(fig, path)
    return fig


def _gains_of(design_or_gains: FeedbackDesign | PIDGains) -> PIDGains:
    """Return the controller of a design (or the gains themselves); TypeError otherwise."""
    if isinstance(design_or_gains, FeedbackDesign):
        gains = design_or_gains.gains
    else:
        gains = design_or_gains
    if not isinstance(gains, PIDGains):
        raise TypeError("design_or_gains must be a FeedbackDesign or PIDGains")
    return gains


def _loop_response(
    loop: control.TransferFunction | control.StateSpace, omega: np.ndarray
) -> np.ndarray:
    """Return the response of ``L = C·G`` on ``omega`` [rad/s]: one batched solve for all points.

    The same operations as python-control's per-frequency evaluation of a state-space model
    (``C (zI − A)⁻¹ B + D`` at ``z = e^{jωT}``), stacked into one call of
    :func:`numpy.linalg.solve`; transfer functions, models with fewer than two states and a
    pole on the grid (a singular ``zI − A``) go through :func:`freqresp`.
    """
    if not isinstance(loop, control.StateSpace) or loop.nstates < 2:
        return freqresp(loop, omega)
    a, b, c, d = (np.asarray(m, dtype=float) for m in (loop.A, loop.B, loop.C, loop.D))
    z = np.exp(1j * omega * loop.dt)
    n = a.shape[0]
    lhs = z[:, None, None] * np.eye(n)[None] - a[None]
    try:
        x = np.linalg.solve(lhs, np.broadcast_to(b, (z.size, n, b.shape[1])))
    except np.linalg.LinAlgError:
        return freqresp(loop, omega)
    return (c @ x + d)[:, 0, 0]


def _plot_model(
    ax: np.ndarray,
    f_hz: np.ndarray,
    lr: np.ndarray,
    label: str,
    style: dict[str, Any],
    *,
    mark_bandwidth: bool,
) -> None:
    """Draw one model's |L|, ∠L, |S|, |T| (and, if asked, its −3 dB bandwidth mark)."""
    (ax_lm, ax_s), (ax_lp, ax_t) = ax
    with np.errstate(divide="ignore", invalid="ignore"):
        s_r = 1.0 / (1.0 + lr)
        t_r = lr / (1.0 + lr)
        ax_lm.semilogx(f_hz, 20.0 * np.log10(np.abs(lr)), label=label, **style)
        ax_lp.semilogx(f_hz, np.degrees(np.unwrap(np.angle(lr))), label=label, **style)
        ax_s.semilogx(f_hz, 20.0 * np.log10(np.abs(s_r)), label=label, **style)
        ax_t.semilogx(f_hz, 20.0 * np.log10(np.abs(t_r)), label=label, **style)
    if not mark_bandwidth:
        return
    bw_hz = bandwidth_from_grid(np.abs(t_r), f_hz)
    ax_t.axvline(bw_hz, color=style["color"], ls=":", lw=1.0)
    ax_t.plot([bw_hz], [-3.0], "o", color=style["color"], ms=4)


def _decorate(ax: np.ndarray, f_hz: np.ndarray, ms_max_db: float) -> None:
    """Draw the reference lines, labels, limits, grids and legends of the four axes."""
    (ax_lm, ax_s), (ax_lp, ax_t) = ax
    ax_lm.axhline(0.0, color="k", lw=0.8)
    ax_lp.axhline(-180.0, color="k", lw=0.8)
    ax_s.axhline(ms_max_db, color="r", ls="--", lw=1.0, label=f"Ms limit {ms_max_db:g} dB")
    ax_t.axhline(-3.0, color="k", ls="--", lw=1.0, label="−3 dB (bandwidth)")
    ax_lm.set(ylabel="|L| [dB]", title="Loop gain L = C·G")
    ax_lp.set(ylabel="∠L [deg]", xlabel="Frequency [Hz]")
    ax_s.set(ylabel="|S| [dB]", title="Sensitivity S = 1/(1 + L)")
    ax_t.set(ylabel="|T| [dB]", xlabel="Frequency [Hz]", title="Complementary sensitivity T")
    ax_s.set_ylim(-60.0, max(ms_max_db + 6.0, 12.0))
    ax_t.set_ylim(-60.0, 12.0)
    for a in ax.ravel():
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize="small")
        a.set_xlim(f_hz[0], f_hz[-1])
