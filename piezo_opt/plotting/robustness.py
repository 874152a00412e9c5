"""Figures of the robustness study.

Error distributions per controller, error against a stage parameter and online recovery.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from piezo_opt.plotting.tracking import controller_color

__all__ = [
    "plot_error_distributions",
    "plot_error_vs_parameter",
    "plot_online_recovery",
]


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
        :func:`piezo_opt.studies.robustness.summarise` output (names the parameter per controller).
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
