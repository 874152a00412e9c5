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
    rows: Sequence[Mapping[str, Any]], summary: Any, freq_hz: float | None = None
) -> Figure:
    """e_rms (µm) against the stage parameter that matters most, one panel per controller.

    Parameters
    ----------
    rows : sequence of dict
        Robustness rows with the drawn stage parameters.
    summary : RobustnessSummary or mapping
        :func:`piezo_opt.studies.robustness.summarise` output or its plain form (names the
        parameter per controller).
    freq_hz : float, optional
        Frequency shown (Hz); default the highest.
    """
    f = max(float(r["freq_hz"]) for r in rows) if freq_hz is None else float(freq_hz)
    controllers = summary["controllers"] if isinstance(summary, Mapping) else summary.controllers
    names = [n for n in controllers if f"{f:g}" in controllers[n]]
    fig = Figure(figsize=(3.0 * len(names) + 0.4, 3.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(names)))
    for ax, name in zip(axes, names, strict=True):
        entry = controllers[name][f"{f:g}"]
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
    """Per-unit learning: e_rms (µm) of the first against the last run, per learner.

    Every row with a first-run error (``e_rms_first_um``: the learners) is a point; points
    below the diagonal improved, below the dotted line (half the first run) halved. The
    dashed line is the nominal network's error on the nominal stage. One panel per
    learning frequency; the legend gives the fraction that halved per learner.

    Parameters
    ----------
    rows : sequence of dict
        Robustness rows; those with ``e_rms_first_um`` are used.
    nominal : dict, optional
        Nominal-stage errors (``nominal["OfflineRBFNN+FB"][f"{f:g}"]["e_rms_um"]``).
    """
    online = [r for r in rows if _finite(r.get("e_rms_first_um"))]
    freqs = sorted({float(r["freq_hz"]) for r in online})
    names = list(dict.fromkeys(r["controller"] for r in online))
    markers = dict(zip(names, "osD^v<>", strict=False))
    fig = Figure(figsize=(3.4 * len(freqs) + 0.4, 3.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(freqs)))
    for ax, f in zip(axes, freqs, strict=True):
        lo, hi = np.inf, 0.0
        for name in names:
            sel = _by(online, name, f)
            if not sel:
                continue
            first = np.array([r["e_rms_first_um"] for r in sel])
            last = np.array([r["e_rms_um"] for r in sel])
            lo, hi = min(lo, first.min(), last.min()), max(hi, first.max(), last.max())
            ax.loglog(
                first,
                last,
                markers.get(name, "o"),
                ms=3,
                mfc="none" if "Online" in name and name != "OnlineRBFNN+FB" else None,
                color=controller_color(name),
                alpha=0.7,
                label=f"{name}: {np.mean(last <= 0.5 * first):.0%} halved",
            )
        lim = [lo * 0.8, hi * 1.25]
        ax.plot(lim, lim, "k-", lw=0.8)
        ax.plot(lim, [0.5 * v for v in lim], "k:", lw=0.8)
        ref = (nominal or {}).get("OfflineRBFNN+FB", {}).get(f"{f:g}")
        if ref is not None:
            ax.axhline(ref["e_rms_um"], color="k", ls="--", lw=0.8)
        ax.set_xlabel("e_rms, first run (µm)")
        ax.set_title(f"{f:g} Hz", fontsize=9)
        ax.legend(fontsize=6, loc="upper left")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("e_rms, last run (µm)")
    return fig


def _finite(value: Any) -> bool:
    try:
        return bool(np.isfinite(float(value)))
    except (TypeError, ValueError):
        return False
