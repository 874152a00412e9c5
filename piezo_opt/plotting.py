"""Publication-quality figures of tracking runs (matplotlib, Agg-safe).

Every controller keeps one colour across all figures (``CONTROLLER_COLORS``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from piezo_opt.closed_loop import TrackingResult

__all__ = [
    "CONTROLLER_COLORS",
    "controller_color",
    "plot_convergence",
    "plot_error_distributions",
    "plot_error_vs_parameter",
    "plot_errors",
    "plot_learning_curve",
    "plot_online_recovery",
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
    "OnlineRBFNN+FB": "#CC79A7",
    "Online from PID only": "#56B4E9",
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


def plot_learning_curve(
    curves: dict[str, Sequence[dict[str, float]]],
    *,
    title: str,
    reference_levels: dict[str, float] | None = None,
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
    """
    fig = Figure(figsize=(6.4, 3.4), layout="constrained")
    ax_max, ax_rms = fig.subplots(1, 2, sharex=True)
    for label, curve in curves.items():
        runs = np.arange(1, len(curve) + 1)
        color = controller_color(label)
        ax_max.semilogy(runs, [c["e_max_um"] for c in curve], "o-", color=color, label=label)
        ax_rms.semilogy(runs, [c["e_rms_um"] for c in curve], "o-", color=color, label=label)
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
        One :class:`~piezo_opt.analysis.ConvergenceCheck`, or label → check (one line each).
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


# -- robustness over stage variation ---------------------------------------------------------
def _by(rows: Sequence[Mapping[str, Any]], controller: str, freq_hz: float) -> list:
    return [r for r in rows if r["controller"] == controller and float(r["freq_hz"]) == freq_hz]


def plot_error_distributions(
    rows: Sequence[Mapping[str, Any]],
    nominal: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
) -> Figure:
    """Distribution of e_rms (µm) over perturbed stages: one panel per frequency.

    Parameters
    ----------
    rows : sequence of dict
        Robustness rows (``controller``, ``freq_hz``, ``e_rms_um``), successful cases only.
    nominal : dict, optional
        ``nominal[controller][f"{f:g}"]["e_rms_um"]`` on the nominal stage, drawn as a
        marker.
    """
    freqs = sorted({float(r["freq_hz"]) for r in rows})
    names = list(dict.fromkeys(r["controller"] for r in rows))
    fig = Figure(figsize=(2.6 * len(freqs) + 0.6, 3.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(freqs), sharey=True))
    for ax, f in zip(axes, freqs, strict=True):
        data, labels, colors = [], [], []
        for name in names:
            sel = _by(rows, name, f)
            if sel:
                data.append([r["e_rms_um"] for r in sel])
                labels.append(name)
                colors.append(controller_color(name))
        box = ax.boxplot(
            data, whis=(5, 95), showfliers=True, patch_artist=True, flierprops={"markersize": 2}
        )
        for patch, color in zip(box["boxes"], colors, strict=True):
            patch.set_facecolor(color)
            patch.set_alpha(0.5)
        for k, name in enumerate(labels, start=1):
            ref = (nominal or {}).get(name.replace("Online", "Offline"), {}).get(f"{f:g}")
            if ref is not None:
                ax.plot(k, ref["e_rms_um"], "k_", ms=14, mew=2)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=60, ha="right", fontsize=7)
        ax.set_yscale("log")
        ax.set_title(f"{f:g} Hz (n = {len(data[0]) if data else 0})", fontsize=9)
        ax.grid(True, which="both", axis="y", alpha=0.3)
    axes[0].set_ylabel("e_rms over stages (µm)\nbox 25–75 %, whiskers 5–95 %, — nominal")
    return fig


def plot_error_vs_parameter(
    rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], freq_hz: float | None = None
) -> Figure:
    """e_rms (µm) against the stage parameter that matters most, one panel per controller.

    Parameters
    ----------
    rows : sequence of dict
        Robustness rows with the drawn stage parameters.
    summary : dict
        :func:`piezo_opt.robustness.summarise` output (names the parameter per controller).
    freq_hz : float, optional
        Frequency shown (Hz); default the highest.
    """
    f = max(float(r["freq_hz"]) for r in rows) if freq_hz is None else float(freq_hz)
    names = [n for n in summary["controllers"] if f"{f:g}" in summary["controllers"][n]]
    fig = Figure(figsize=(3.0 * len(names) + 0.4, 3.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(names)))
    for ax, name in zip(axes, names, strict=True):
        entry = summary["controllers"][name][f"{f:g}"]
        param = entry["most_influential_parameter"]
        sel = _by(rows, name, f)
        if param is None or not sel:
            ax.set_title(f"{name}: no varying parameter", fontsize=8)
            continue
        ax.semilogy(
            [r[param] for r in sel],
            [r["e_rms_um"] for r in sel],
            "o",
            ms=3,
            color=controller_color(name),
            alpha=0.7,
        )
        ax.set_xlabel(param, fontsize=8)
        rho = entry["spearman_rho"].get(param)
        rho_dev = entry.get("spearman_rho_abs_deviation", {}).get(param)
        if rho_dev is not None and (rho is None or abs(rho_dev) > abs(rho)):
            label = f"Spearman ρ {rho_dev:+.2f} vs |x − median|"
        else:
            label = f"Spearman ρ {rho:+.2f}"
        ax.set_title(f"{name} ({label})", fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel(f"e_rms at {f:g} Hz (µm)")
    return fig


def plot_online_recovery(
    rows: Sequence[Mapping[str, Any]],
    nominal: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
) -> Figure:
    """Per-unit online learning: e_rms (µm) of the first against the last run.

    Points below the diagonal improved; the dashed line is the nominal network's error on
    the nominal stage. One panel per learning frequency.

    Parameters
    ----------
    rows : sequence of dict
        Robustness rows; the ``OnlineRBFNN+FB`` ones are used.
    nominal : dict, optional
        Nominal-stage errors (``nominal["OfflineRBFNN+FB"][f"{f:g}"]["e_rms_um"]``).
    """
    online = [r for r in rows if r["controller"] == "OnlineRBFNN+FB"]
    freqs = sorted({float(r["freq_hz"]) for r in online})
    fig = Figure(figsize=(3.0 * len(freqs) + 0.4, 3.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(freqs)))
    for ax, f in zip(axes, freqs, strict=True):
        sel = _by(online, "OnlineRBFNN+FB", f)
        first = np.array([r["e_rms_first_um"] for r in sel])
        last = np.array([r["e_rms_um"] for r in sel])
        ax.loglog(first, last, "o", ms=3, color=controller_color("OnlineRBFNN+FB"), alpha=0.7)
        lim = [min(first.min(), last.min()) * 0.8, max(first.max(), last.max()) * 1.25]
        ax.plot(lim, lim, "k-", lw=0.8)
        ref = (nominal or {}).get("OfflineRBFNN+FB", {}).get(f"{f:g}")
        if ref is not None:
            ax.axhline(ref["e_rms_um"], color="k", ls="--", lw=0.8)
        ax.set_xlabel("e_rms, first run (µm)")
        ax.set_title(f"{f:g} Hz: {np.mean(last < first):.0%} improved", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("e_rms, last run (µm)")
    return fig
