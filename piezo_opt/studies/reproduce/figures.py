"""The figures of ``piezo-opt reproduce``: Table III tracking and errors (Figs. 3–7), Figs. 8–9."""

from __future__ import annotations

from pathlib import Path

from piezo_opt.closed_loop import TrackingResult
from piezo_opt.io import save_figure
from piezo_opt.plotting.learning import plot_learning_curve
from piezo_opt.plotting.tracking import plot_errors, plot_tracking, plot_tracking_grid
from piezo_opt.studies.generalisation import MEMORY_ROW
from piezo_opt.studies.reproduce.online import OnlineStudies, curve_metrics

__all__ = [
    "online_figures",
    "table3_figures",
]


def table3_figures(out: Path, results: dict[str, dict[str, TrackingResult]]) -> list[str]:
    """Write Fig. 3 (tracking) and one error figure per frequency; return their file names."""
    names = ["fig3_tracking.png"]
    save_figure(plot_tracking_grid(results), out / names[0])
    freqs = list(next(iter(results.values())))
    for i, f in enumerate(freqs):
        name = f"fig{4 + i}_error_{f}hz.png"
        per = {c: runs[f] for c, runs in results.items()}
        save_figure(plot_errors(per, title=f"Tracking error at {f} Hz"), out / name)
        names.append(name)
    return names


def _offline_levels(network: TrackingResult, memory: TrackingResult | None) -> dict[str, float]:
    """Return the reference levels (e_rms, µm) of the offline feedforwards in a figure."""
    levels = {"OfflineRBFNN+FB": network.e_rms_um}
    if memory is not None:
        levels[MEMORY_ROW] = memory.e_rms_um
    return levels


def online_figures(out: Path, online: OnlineStudies) -> list[str]:
    """Write Figs. 8 and 9; return their file names."""
    curves = {key: curve_metrics(c) for key, c in online.curves.items()}
    names = [
        "fig8_online_learning.png",
        "fig9_unknown_trajectory.png",
        "fig9_unknown_trajectory_tracking.png",
    ]
    paper = ("OnlineRBFNN+FB, paper target", "Online from PID only, paper target")
    save_figure(
        plot_learning_curve(
            {
                "OnlineRBFNN+FB": curves["online_100hz"].values(),
                "Online from PID only": curves["online_100hz_from_pid_only"].values(),
                paper[0]: curves["online_100hz_paper"].values(),
                paper[1]: curves["online_100hz_paper_from_pid_only"].values(),
                "ILC+FB": curves["ilc_100hz"].values(),
            },
            title=f"Online learning at {online.freq_hz:g} Hz (solid: filtered target)",
            reference_levels=_offline_levels(online.offline_sine, online.memory_sine),
            dashed=paper,
        ),
        out / names[0],
    )
    save_figure(
        plot_learning_curve(
            {"OnlineRBFNN+FB": curve_metrics(online.unknown_trajectory).values()},
            title="Unknown trajectory (4th-order polynomial profile)",
            reference_levels=_offline_levels(online.offline_poly, online.memory_poly),
        ),
        out / names[1],
    )
    runs = [("OfflineRBFNN+FB", online.offline_poly)]
    if online.memory_poly is not None:
        runs.append((MEMORY_ROW, online.memory_poly))
    save_figure(
        plot_tracking(
            [*runs, ("OnlineRBFNN+FB", online.final_poly)],
            title="Unknown trajectory: offline feedforward vs. after online learning",
        ),
        out / names[2],
    )
    return names
