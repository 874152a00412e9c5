"""Figures of the hyper-parameter sweep and node selection (cross-validated SSE, closed loop)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from piezo_opt.sweep.rows import first_row_per_case, frequency_keys, is_finite_number, ok_rows

__all__ = [
    "plot_closed_loop",
    "plot_cv_sse",
    "plot_node_selection",
]


# -- figures ---------------------------------------------------------------------------------
def _series(rows: list[dict[str, Any]], group: str, value: str) -> dict[Any, tuple[list, list]]:
    """``{group value: (n_hidden list, value list)}`` sorted by n_hidden (NaN where missing)."""
    out: dict[Any, tuple[list, list]] = {}
    for r in sorted(rows, key=lambda r: (r[group], r["n_hidden"])):
        xs, ys = out.setdefault(r[group], ([], []))
        xs.append(r["n_hidden"])
        v = r.get(value)
        ys.append(v if is_finite_number(v) else math.nan)
    return out


def _no_data(ax: Any) -> None:
    ax.text(0.5, 0.5, "no case finished", ha="center", va="center", transform=ax.transAxes)


def _log_if_positive(ax: Any) -> None:
    """Use a logarithmic y axis when the plotted values are positive and span a decade."""
    ys = np.array([y for line in ax.get_lines() for y in np.asarray(line.get_ydata(), float)])
    ys = ys[np.isfinite(ys)]
    if ys.size and ys.min() > 0 and ys.max() > 10 * ys.min():
        ax.set_yscale("log")


def plot_cv_sse(rows: Sequence[dict[str, Any]]) -> Figure:
    """Cross-validated SSE per sample (mean ± std over folds) against n_hidden, per λ.

    The full fit's training SSE per sample is dashed in the same colour. Failed cases are
    left out (gaps).
    """
    fig = Figure(figsize=(5.4, 3.6), layout="constrained")
    ax = fig.subplots()
    per_case = first_row_per_case(rows)
    if not per_case:
        _no_data(ax)
    cv = _series(per_case, "lam", "cv_sse_per_sample_v2")
    std = _series(per_case, "lam", "cv_sse_per_sample_std_v2")
    train = _series(per_case, "lam", "train_sse_per_sample_v2")
    for i, lam in enumerate(cv):
        color = f"C{i}"
        xs, ys = cv[lam]
        mean, sd = np.asarray(ys, float), np.nan_to_num(np.asarray(std[lam][1], float))
        # the lower bar stops above zero so that the axis can be logarithmic
        yerr = np.vstack([np.minimum(sd, 0.9 * mean), sd])
        ax.errorbar(xs, mean, yerr=yerr, fmt="o-", capsize=3, color=color, label=f"CV, λ = {lam:g}")
        ax.plot(*train[lam], "s--", color=color, alpha=0.6, label=f"full fit, λ = {lam:g}")
    _log_if_positive(ax)
    ax.set_xlabel("hidden nodes J")
    ax.set_ylabel("SSE per sample (V²)")
    xs = sorted({r["n_hidden"] for r in per_case})
    if xs:
        ax.set_xticks(xs)
    ax.grid(True, which="both", alpha=0.3)
    if cv:
        ax.legend(fontsize=7, ncol=2)
    ax.set_title("Cross-validated and training SSE per sample", fontsize=9)
    return fig


def plot_closed_loop(rows: Sequence[dict[str, Any]]) -> Figure:
    """Closed-loop errors against n_hidden.

    Top row: offline (OfflineRBFNN+FB) e_rms at each frequency, one line per λ. Bottom row,
    one panel per λ: final e_rms of the online learning at the highest frequency, one line
    per step fraction, and its first run (the offline network) dashed.
    """
    ok = ok_rows(rows)
    per_case = first_row_per_case(rows)
    freqs = frequency_keys(ok) or ["(none)"]
    lams = sorted({r["lam"] for r in per_case}) or [math.nan]
    ncol = max(len(freqs), len(lams))
    fig = Figure(figsize=(max(7.0, 2.6 * ncol), 5.8), layout="constrained")
    top, bottom = fig.subfigures(2, 1)
    ax_top = np.atleast_1d(top.subplots(1, len(freqs), sharex=True))
    for ax, k in zip(ax_top, freqs, strict=True):
        series = _series(per_case, "lam", f"e_rms_um_{k}")
        for i, (lam, (xs, ys)) in enumerate(series.items()):
            ax.plot(xs, ys, "o-", color=f"C{i}", label=f"λ = {lam:g}")
        if not series:
            _no_data(ax)
        _log_if_positive(ax)
        ax.set_title(f"offline, {k}", fontsize=9)
        ax.set_xlabel("hidden nodes J")
        ax.grid(True, which="both", alpha=0.3)
    ax_top[0].set_ylabel("e_rms (µm)")
    if per_case:
        ax_top[0].legend(fontsize=7)
    ax_bot = np.atleast_1d(bottom.subplots(1, len(lams), sharex=True, sharey=True))
    f_online = freqs[-1] if ok else ""
    for ax, lam in zip(ax_bot, lams, strict=True):
        sel = [r for r in ok if r["lam"] == lam]
        series = _series(sel, "step_fraction", "online_e_rms_final_um")
        for i, (alpha, (xs, ys)) in enumerate(series.items()):
            ax.plot(xs, ys, "o-", color=f"C{i + 3}", label=f"final, α = {alpha:g}")
        first = _series([r for r in first_row_per_case(sel)], "lam", "online_e_rms_first_um")
        for xs, ys in first.values():
            ax.plot(xs, ys, "k--", alpha=0.6, label="run 1 (offline network)")
        if not series:
            _no_data(ax)
        _log_if_positive(ax)
        title = "online" if math.isnan(lam) else f"online at {f_online}, λ = {lam:g}"
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("hidden nodes J")
        ax.grid(True, which="both", alpha=0.3)
    ax_bot[0].set_ylabel("e_rms (µm)")
    if ok:
        ax_bot[0].legend(fontsize=7)
    return fig


def plot_node_selection(sel: Any, title: str) -> Figure:
    """Plot validation (mean ± std over folds) and training SSE per sample against nodes.

    Parameters
    ----------
    sel : NodeSelection
        :func:`~piezo_opt.training.selection.select_hidden_nodes` output.
    title : str
        Axis title.

    Returns
    -------
    matplotlib.figure.Figure
        SSE per sample (V², log axis) against the hidden nodes, the best count marked.
    """
    fig = Figure(figsize=(5.0, 3.4), layout="constrained")
    ax = fig.subplots()
    n = [s.n_hidden for s in sel.scores]
    ax.errorbar(
        n,
        [s.val_sse_per_sample_mean for s in sel.scores],
        yerr=[s.val_sse_per_sample_std for s in sel.scores],
        fmt="o-",
        capsize=3,
        label=f"validation ({sel.k_folds}-fold mean ± std)",
    )
    ax.plot(n, [s.train_sse_per_sample_mean for s in sel.scores], "s--", label="training")
    ax.axvline(sel.best_n_hidden, color="0.5", ls=":", label=f"best: {sel.best_n_hidden} nodes")
    ax.set_yscale("log")
    ax.set_xlabel("hidden nodes J")
    ax.set_ylabel("SSE per sample (V²)")
    ax.set_xticks(n)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    return fig
