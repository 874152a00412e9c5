"""``report.md`` of ``piezo-opt reproduce``: the loop, training, Table III, learning, figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from piezo_opt.io import atomic_write
from piezo_opt.studies.generalisation import MEMORY_ROW, markdown_generalisation
from piezo_opt.studies.reproduce.context import StudyContext
from piezo_opt.studies.reproduce.result import ReproduceResult
from piezo_opt.studies.reproduce.table3 import markdown_table3

__all__ = [
    "write_report",
]

#: Learning curves of Fig. 8 in the report: metrics key → column label.
FIG8_COLUMNS = {
    "online_100hz": "filtered, from the offline feedforward",
    "online_100hz_from_pid_only": "filtered, from PID only",
    "online_100hz_paper": "paper target, from offline",
    "online_100hz_paper_from_pid_only": "paper target, from PID only",
    "ilc_100hz": "ILC+FB",
}


def write_report(ctx: StudyContext, result: ReproduceResult, plant_name: str) -> Path:
    """Write ``report.md`` in ``result.out_dir``: the loop, training, tables and figures.

    Parameters
    ----------
    ctx : StudyContext
        The study (its loop design, loop report and offline network).
    result : ReproduceResult
        The studies' results (``to_dict()`` is what the tables show; its warnings and
        figure names).
    plant_name : str
        How the report names the plant.

    Returns
    -------
    pathlib.Path
        ``report.md``.
    """
    metrics = result.to_dict()
    lines = [
        *_loop_lines(ctx, plant_name),
        *_warning_lines(result.warnings),
        *_training_lines(ctx),
        "## Table III (metrics over the last period; true position where the plant knows it)",
        "",
        "The paper's numbers come from its own stage model, which differs from this one; they "
        "are listed for reference, not as a target.",
        "",
        markdown_table3(metrics["table3"]),
        "",
        *_learning_filter_lines(metrics),
        *_fresh_noise_lines(metrics),
        *_learning_curve_lines(
            metrics, "Online learning at the highest frequency (Fig. 8), e_rms (µm)", FIG8_COLUMNS
        ),
        *_learning_curve_lines(
            metrics, "Unknown trajectory (Fig. 9), e_rms (µm)", {"unknown_trajectory": "filtered"}
        ),
        *_generalisation_lines(metrics),
        *(["## Figures", ""] + [f"![{f}]({f})" for f in result.figures] + [""]),
    ]
    text = "\n".join(lines)
    return atomic_write(result.report_path, lambda fh: fh.write(text.encode()))


def _fresh_noise_lines(metrics: dict[str, Any]) -> list[str]:
    """ILC+FB with fresh noise every run beside the predicted floor |T|·σ (nm)."""
    fresh = metrics.get("table3_fresh_noise")
    if not fresh:
        return []
    lines = [
        "## ILC+FB with fresh noise every run (true e_rms, nm)",
        "",
        f"The Table III rows above give every learning run of a session one noise realisation "
        f"(release 0.2's protocol). Here every run draws its own sensor noise (σ = "
        f"{1e3 * fresh['noise_um']:.3g} nm) and the table after {fresh['n_runs']} runs is "
        "scored on a realisation no run saw; the floor is what sensor noise alone leaves "
        "through the loop, |T|·σ (docs/design.md §8).",
        "",
        "| f (Hz) | floor \\|T\\|·σ | noise-aware rule | × floor | fixed filter (the rows above) |",
        "|---|---:|---:|---:|---:|",
    ]
    for key, row in fresh["rows"].items():
        floor, ilc = row["floor_um"], row["harmonic_e_rms_um"]
        lines.append(
            f"| {key} | {1e3 * floor:.3g} | {1e3 * ilc:.3g} | {ilc / floor:.2f} | "
            f"{1e3 * row['filter_e_rms_um']:.3g} |"
        )
    return [*lines, ""]


def _loop_lines(ctx: StudyContext, plant_name: str) -> list[str]:
    """Title, plant, seed and the feedback loop (margins, the black-box choice)."""
    d = ctx.design
    mode = " (quick mode: reduced settings)" if ctx.quick else ""
    lines = [
        "# piezo_opt reproduce report",
        "",
        f"Plant: {plant_name}. Seed {ctx.seed}{mode}.",
        "",
        "## Feedback loop (python-control)",
        "",
        f"Structure {d.structure}: bandwidth {d.bandwidth_hz:.1f} Hz, gain margin "
        f"{d.gain_margin_db:.2f} dB, phase margin {d.phase_margin_deg:.1f} deg, peak "
        f"sensitivity {d.sensitivity_peak_db:.2f} dB; worst case over the design models: "
        f"GM {d.worst_gain_margin_db:.2f} dB, PM {d.worst_phase_margin_deg:.1f} deg, "
        f"Ms {d.worst_sensitivity_peak_db:.2f} dB.",
        "",
    ]
    if ctx.loop:
        lines += [
            f"Chosen {ctx.loop['reason']}. Bandwidth measured in closed loop on the plant: "
            f"{ctx.loop['measured_bandwidth_hz']:.3g} Hz.",
            "",
        ]
    return lines


def _warning_lines(warnings: tuple[str, ...]) -> list[str]:
    """Return the warnings section, if there are any."""
    if not warnings:
        return []
    return ["## Warnings", ""] + [f"- {w}" for w in warnings] + [""]


def _training_lines(ctx: StudyContext) -> list[str]:
    """Return the offline training section: samples, fit, capacity and memory model."""
    return [
        "## Offline training",
        "",
        f"{ctx.training.get('n_samples')} samples ({ctx.training.get('features')} features), "
        f"{ctx.network.fit_report_.summary()}.",
        "",
        *_capacity_lines(ctx.training),
        *_memory_lines(ctx.training),
    ]


def _generalisation_lines(metrics: dict[str, Any]) -> list[str]:
    """Markdown section of the generalisation study (e_rms, µm, and the targets' verdicts)."""
    gen = metrics.get("generalisation")
    if not gen:
        return []
    lines = [
        "## Generalisation: references absent from the training, at run 1, e_rms (µm)",
        "",
        "Over the last period (the last supercycle where a period is not a whole number of "
        f"samples); raster scans over the central {gen['line_fraction']:.0%} of each line. "
        "ILC+FB at run 1 is the PID by definition; after learning on the reference it shows "
        f"what learning reaches. Targets: OfflineRBFNN+FB (and {MEMORY_ROW}, the memory "
        "feedforward) ≤ IFF+FB and ≤ ½ PID.",
        "",
        markdown_generalisation(gen),
        "",
    ]
    for key, e in gen["trajectories"].items():
        sat = [
            f"{c} {v['saturated_fraction']:.1%}"
            for c, v in e["controllers"].items()
            if v and v["saturated_fraction"] > 0 and c != "ILC+FB"
        ]
        extra = (f"; ILC+FB {e['ilc_note']}" if "ilc_note" in e else "") + (
            f"; saturated: {', '.join(sat)}" if sat else ""
        )
        lines.append(f"- {key}: {e['note']}{extra}")
    lines += [f"- not run: {key}: {reason}" for key, reason in gen["skipped"].items()]
    return [*lines, ""]


def _feedback_tables_note(refined: dict[str, Any]) -> str:
    """Sentence naming the trajectories whose table is the feedback-only run's control."""
    fed = [name for name, src in refined.get("table_source", {}).items() if src == "feedback"]
    if not fed:
        return ""
    return (
        " On " + ", ".join(fed) + " no learned table tracked better than feedback only: the "
        "data there are the feedback-only run's total control."
    )


def _capacity_lines(training: dict[str, Any]) -> list[str]:
    """Markdown of the refined data and the cross-validation curve of the offline network."""
    cap = training.get("capacity")
    if not cap or "curve" not in cap:
        return []
    refined = training["refined_data"]
    last = {f: c[-1] for f, c in refined["e_rms_um_per_iteration"].items()}
    held = list(cap["held_out_groups"])
    lines = [
        f"Training data: the feedforward after {refined['n_iterations']} filtered-learning runs "
        "at each frequency (e_rms of its run "
        + ", ".join(f"{e:.3g} µm ({name})" for name, e in last.items())
        + f"). Chosen by leave-one-frequency-out cross-validation ({cap['n_samples']} samples, "
        f"{cap['cv_max_iter']} IPOPT iterations per fit; held out: "
        + ", ".join(f"{f} Hz" for f in held)
        + (
            ", the frequencies whose features lie inside the others' range"
            if cap.get("held_out_rule") == "interior"
            else ""
        )
        + f"): {training['n_hidden']} nodes, {training['compress']} scaling."
        + _feedback_tables_note(refined),
        "",
        "| J | scaling | mean held-out V² | " + " | ".join(f"held out {f} Hz" for f in held) + " |",
        "|---:|---|---:|" + "---:|" * len(held),
    ]
    for row in cap["curve"]:
        folds = row["fold_val_sse_per_sample_v2"]
        cells = " | ".join(_num(folds[str(f)]) for f in held)
        lines.append(
            f"| {row['n_hidden']} | {row['compress']} | "
            f"{_num(row['val_sse_per_sample_mean_v2'])} | {cells} |"
        )
    confirm = cap["held_out_e_rms_um"]
    lines += [
        "",
        "Run 1 with the PID on the held-out frequency, e_rms (µm): chosen "
        + ", ".join(f"{e:.3g} at {f} Hz" for f, e in confirm["chosen"].items())
        + "; 4-15-1 "
        + ", ".join(f"{e:.3g} at {f} Hz" for f, e in confirm["paper"].items())
        + ".",
        "",
    ]
    return lines


def _memory_lines(training: dict[str, Any]) -> list[str]:
    """Markdown of the memory feedforward: its tail and the selection of its residual."""
    mem = training.get("memory_network")
    if not mem or "selection" not in mem:
        return []
    sel = mem["selection"]
    names = sel["held_out_names"]
    lines = [
        f"Memory feedforward ({MEMORY_ROW}, docs/design.md §9): a linear tail of "
        f"{mem['n_tail_coefficients']} coefficients over r, v, a, jerk, ρ², ρ³ and play "
        "operators of the reference (thresholds "
        + ", ".join(f"{h:.3g}" for h in mem["thresholds_um"])
        + " µm) plus a residual network of J nodes, J chosen by the closed-loop error of "
        "each held-out frequency at run 1 with the PID (tail and residual fitted without it; "
        f"geometric mean over the folds): J = {mem['n_hidden']}"
        + (" (the tail alone)." if mem["n_hidden"] == 0 else "."),
        "",
        "| residual J | geometric mean e_rms µm | "
        + " | ".join(f"held out {f} Hz µm" for f in names)
        + " | mean held-out V² |",
        "|---:|---:|" + "---:|" * len(names) + "---:|",
    ]
    rows = sel["held_out_e_rms_um"] or [[None] * len(names)] * len(sel["candidates"])
    for j, score, folds, v2 in zip(
        sel["candidates"], sel["scores"], rows, sel["val_sse_per_sample_mean_v2"], strict=True
    ):
        cells = " | ".join(_num(e) for e in folds)
        lines.append(f"| {j} | {_num(score)} | {cells} | {_num(v2)} |")
    return [*lines, ""]


def _num(v: float | None) -> str:
    return "–" if v is None else f"{v:.3g}"


def _learning_filter_lines(metrics: dict[str, Any]) -> list[str]:
    """Markdown table of the learning filter chosen per Table III frequency."""
    filters = metrics.get("learning_filter") or {}
    if not filters:
        return []
    lines = [
        "## Learning filter (ILC+FB and OnlineRBFNN+FB; designed over the loop identified on "
        "this plant)",
        "",
        "| f (Hz) | γ | Q cut-off (Hz) | max predicted contraction |",
        "|---:|---:|---:|---:|",
    ]
    for f, m in filters.items():
        lines.append(
            f"| {f} | {m['gamma']:g} | {m['q_cutoff_hz']:.0f} | {m['max_contraction']:.3f} |"
        )
    return [*lines, ""]


def _learning_curve_lines(metrics: dict[str, Any], title: str, keys: dict[str, str]) -> list[str]:
    """Markdown table of learning curves, one column per curve (e_rms, µm)."""
    present = {k: label for k, label in keys.items() if metrics.get(k)}
    if not present:
        return []
    lines = [f"## {title}", "", "| run | " + " | ".join(present.values()) + " |"]
    lines.append("|---:|" + "---:|" * len(present))
    runs = list(metrics[next(iter(present))])
    for run in runs:
        cells = [
            f"{metrics[k][run]['e_rms_um']:.4f}" if run in metrics[k] else "–" for k in present
        ]
        lines.append(f"| {run} | " + " | ".join(cells) + " |")
    return [*lines, ""]
