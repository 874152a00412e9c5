"""Publication-quality figures of tracking runs (matplotlib, Agg-safe).

Every controller keeps one colour across all figures (``CONTROLLER_COLORS``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from piezo_opt.closed_loop import TrackingResult

__all__ = [
    "CONTROLLER_COLORS",
    "controller_color",
    "plot_errors",
    "plot_tracking",
    "plot_tracking_grid",
]


#: Colour of each controller in every figure (colour-blind-safe Okabe–Ito palette).
CONTROLLER_COLORS: dict[str, str] = {
    "reference": "#000000",
    "PID": "#0072B2",
    "IFF": "#E69F00",
    "IFF+FB": "#009E73",
    "OfflineRBFNN+FB": "#D55E00",
    "OfflineRBFNN(4-15-1)+FB": "#F0A070",
    "OfflineMemoryFF+FB": "#882255",
    "ILC+FB": "#555555",
    "OnlineRBFNN+FB": "#CC79A7",
    "Online from PID only": "#56B4E9",
    "OnlineRBFNN+FB, paper target": "#CC79A7",
    "Online from PID only, paper target": "#56B4E9",
}


_FALLBACK = ("#999999", "#882255", "#44AA99")


def controller_color(name: str) -> str:
    """Return the figure colour of a controller (a stable fallback for unknown names)."""
    if name in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[name]
    return _FALLBACK[sum(map(ord, name)) % len(_FALLBACK)]


def plot_tracking(
    results: TrackingResult | Sequence[tuple[str, TrackingResult]],
    *,
    title: str | None = None,
    last_period_only: bool = True,
) -> Figure:
    """Plot reference and position (top) and tracking error (bottom) against time.

    Parameters
    ----------
    results : TrackingResult or sequence of (label, TrackingResult)
        One run, or labelled runs of the same trajectory (one colour per controller).
    title : str, optional
        Figure title.
    last_period_only : bool, default True
        Show only the metric window (the last period of a periodic reference).

    Returns
    -------
    matplotlib.figure.Figure
        Two stacked axes: position (µm) and error (µm) against time (ms).
    """
    if isinstance(results, TrackingResult):
        results = [("PID", results)]
    fig = Figure(figsize=(6.4, 4.8), layout="constrained")
    ax_y, ax_e = fig.subplots(2, 1, sharex=True)
    first = results[0][1]
    mask = first.window if last_period_only else np.ones(first.t.size, dtype=bool)
    t_ms = 1e3 * first.t[mask]
    ax_y.plot(
        t_ms,
        first.r[mask],
        color=controller_color("reference"),
        lw=1.2,
        ls="--",
        label="reference r",
    )
    for label, res in results:
        y = res.y_true if res.y_true is not None else res.y
        color = controller_color(label)
        ax_y.plot(t_ms, y[mask], color=color, lw=1.0, label=label)
        ax_e.plot(
            t_ms,
            res.e[mask],
            color=color,
            lw=1.0,
            label=f"{label}: e_max {res.e_max_um:.3g} µm, e_rms {res.e_rms_um:.3g} µm",
        )
    ax_y.set_ylabel("position (µm)")
    ax_e.set_ylabel("error r − y (µm)")
    ax_e.set_xlabel("time (ms)")
    ax_y.legend(loc="best", fontsize=8)
    ax_e.legend(loc="best", fontsize=8)
    for ax in (ax_y, ax_e):
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    return fig


def plot_tracking_grid(results: dict[str, dict[str, TrackingResult]]) -> Figure:
    """Fig. 3: reference and position over the last period, one panel per frequency.

    Parameters
    ----------
    results : dict
        ``results[controller][freq]`` = TrackingResult (as from ``reproduce.table3``).

    Returns
    -------
    matplotlib.figure.Figure
        One axis per frequency: position (µm) against time (ms).
    """
    freqs = list(next(iter(results.values())))
    n = len(freqs)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(7.0, 2.6 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, f in zip(axes, freqs, strict=False):
        first = next(iter(results.values()))[f]
        mask = first.window
        t_ms = 1e3 * (first.t[mask] - first.t[mask][0])
        ax.plot(
            t_ms,
            first.r[mask],
            color=controller_color("reference"),
            ls="--",
            lw=1.2,
            label="reference",
        )
        for name, runs in results.items():
            res = runs[f]
            y = res.y_true if res.y_true is not None else res.y
            ax.plot(t_ms, y[mask], color=controller_color(name), lw=0.9, label=name)
        ax.set_title(f"{f} Hz")
        ax.set_xlabel("time in period (ms)")
        ax.set_ylabel("position (µm)")
        ax.grid(True, alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7, loc="best")
    return fig


def plot_errors(results: dict[str, TrackingResult], *, title: str) -> Figure:
    """Figs. 4–7: tracking error of every controller over the last period, one axis.

    Parameters
    ----------
    results : dict
        ``results[controller]`` = TrackingResult for one trajectory.
    title : str
        Figure title.
    """
    fig = Figure(figsize=(6.4, 3.4), layout="constrained")
    ax = fig.subplots()
    for name, res in results.items():
        mask = res.window
        t_ms = 1e3 * (res.t[mask] - res.t[mask][0])
        ax.plot(
            t_ms,
            res.e[mask],
            color=controller_color(name),
            lw=0.9,
            label=f"{name} (e_rms {res.e_rms_um:.3g} µm)",
        )
    ax.set_xlabel("time in period (ms)")
    ax.set_ylabel("error r − y (µm)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return fig
