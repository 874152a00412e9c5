"""Figures of online learning: learning curves and the convergence check."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from piezo_opt.plotting.tracking import controller_color

__all__ = [
    "plot_convergence",
    "plot_convergence_panels",
    "plot_learning_curve",
]


def plot_learning_curve(
    curves: dict[str, Sequence[dict[str, float]]],
    *,
    title: str,
    reference_levels: dict[str, float] | None = None,
    dashed: Sequence[str] = (),
) -> Figure:
    """Figs. 8–9: e_max and e_rms (µm) per run, one line per learner.

    Parameters
    ----------
    curves : dict
        Label → list of ``{e_max_um, e_rms_um}``, one per run.
    title : str
        Figure title.
    reference_levels : dict, optional
        Label → e_rms level (µm) drawn as a horizontal line (e.g. offline only).
    dashed : sequence of str, optional
        Labels of ``curves`` drawn dashed (e.g. the paper's learning target beside the
        filtered one in the same colour).
    """
    fig = Figure(figsize=(6.4, 3.4), layout="constrained")
    ax_max, ax_rms = fig.subplots(1, 2, sharex=True)
    for label, curve in curves.items():
        runs = np.arange(1, len(curve) + 1)
        color = controller_color(label)
        style = "o--" if label in dashed else "o-"
        ax_max.semilogy(runs, [c["e_max_um"] for c in curve], style, color=color, label=label)
        ax_rms.semilogy(runs, [c["e_rms_um"] for c in curve], style, color=color, label=label)
    for label, level in (reference_levels or {}).items():
        ax_rms.axhline(level, color=controller_color(label), ls="--", lw=1, label=label)
    ax_max.set_ylabel("e_max (µm)")
    ax_rms.set_ylabel("e_rms (µm)")
    for ax in (ax_max, ax_rms):
        ax.set_xlabel("run")
        ax.grid(True, which="both", alpha=0.3)
    ax_rms.legend(fontsize=7, loc="best")
    fig.suptitle(title)
    return fig


def plot_convergence(
    check: Any,
    measured: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
    *,
    title: str | None = None,
    ax: Any = None,
) -> Figure:
    """Predicted run-to-run contraction ρ(f) = |1 − L T| with measured e_rms ratios.

    Parameters
    ----------
    check : ConvergenceCheck or dict
        One :class:`~piezo_opt.learning.convergence.ConvergenceCheck`, or label → check (one
        line each).
    measured : sequence of float or dict, optional
        Measured ratios ``e_rms[k+1]/e_rms[k]`` (``analysis.measured_contraction``): one
        sequence for a single check, or label → sequence. They are drawn at the check's
        fundamental (lowest non-zero trajectory frequency), run k slightly to the right of
        run k − 1.
    title : str, optional
        Axis title.
    ax : matplotlib.axes.Axes, optional
        Axis to draw into (default a new figure with one axis).

    Returns
    -------
    matplotlib.figure.Figure
        The figure of the axis: ρ against frequency (Hz, log axes) with the ρ = 1 line,
        ρ at the trajectory frequencies (DC drawn at the lowest grid frequency), the coupled
        contraction factor (star, when known) and the measured ratios (squares).
    """
    checks = dict(check) if isinstance(check, Mapping) else {"": check}
    if measured is None:
        meas: dict[str, Sequence[float]] = {}
    elif isinstance(measured, Mapping):
        meas = dict(measured)
    else:
        meas = {next(iter(checks)): measured}
    unknown = set(meas) - set(checks)
    if unknown:
        raise ValueError(f"measured ratios for unknown checks: {sorted(unknown)}")
    if ax is None:
        ax = Figure(figsize=(6.4, 3.8), layout="constrained").subplots()
    floor = 1e-4
    palette = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000")
    for k, (label, chk) in enumerate(checks.items()):
        color = palette[k % len(palette)]
        name = label or chk.gain_source
        ax.loglog(chk.freqs_hz, np.maximum(chk.rho, floor), color=color, lw=1.2, label=name)
        f_t = np.asarray(chk.trajectory_freqs_hz, dtype=float)
        rho_t = np.maximum(np.asarray(chk.rho_trajectory, dtype=float), floor)
        pos = f_t > 0
        ax.plot(f_t[pos], rho_t[pos], "o", color=color, ms=4, mfc="none")
        if np.any(~pos):
            ax.plot(np.full(np.sum(~pos), chk.freqs_hz[0]), rho_t[~pos], "D", color=color, ms=4)
        if pos.any():
            f0 = float(f_t[pos].min())
            if chk.coupled_contraction is not None and np.isfinite(chk.coupled_contraction):
                ax.plot(f0, max(chk.coupled_contraction, floor), "*", color=color, ms=10)
            if label in meas:
                ratios = np.asarray(meas[label], dtype=float)
                x = f0 * 1.06 ** np.arange(1, ratios.size + 1)
                ax.plot(x, np.maximum(ratios, floor), "s", color=color, ms=4)
    ax.axhline(1.0, color="0.3", ls="--", lw=1)
    handles = [
        ax.plot([], [], "o", color="0.4", mfc="none", ms=4, label="ρ at trajectory harmonics")[0],
        ax.plot([], [], "D", color="0.4", ms=4, label="DC (at left edge)")[0],
        ax.plot([], [], "*", color="0.4", ms=10, label="coupled harmonics")[0],
        ax.plot([], [], "s", color="0.4", ms=4, label="measured e_rms ratio")[0],
    ]
    lines = [h for h in ax.get_lines() if h.get_label() and not h.get_label().startswith("_")]
    ax.legend(handles=lines[: len(checks)] + handles, fontsize=7, loc="best")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("run-to-run factor ρ = |1 − L T|")
    ax.grid(True, which="both", alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    return ax.figure


def plot_convergence_panels(
    panels: Sequence[tuple[str, Mapping[str, Any], Mapping[str, Sequence[float]]]],
) -> Figure:
    """One :func:`plot_convergence` panel per entry, stacked.

    Parameters
    ----------
    panels : sequence of (str, dict, dict)
        Per panel its title, label → check and label → measured ratios.

    Returns
    -------
    matplotlib.figure.Figure
        The panels, one above the other.
    """
    fig = Figure(figsize=(6.4, 3.6 * len(panels)), layout="constrained")
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    for (title, checks, measured), ax in zip(panels, axes, strict=True):
        plot_convergence(checks, measured, title=title, ax=ax)
    return fig
