"""The robustness summary as Markdown: :func:`markdown_summary`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from piezo_opt.studies.robustness.config import VERDICT_CLASSES, freq_key
from piezo_opt.studies.robustness.summary import ConfusionMatrix, RobustnessSummary

__all__ = ["markdown_summary"]


def markdown_summary(
    summary: RobustnessSummary | Mapping[str, Any], freqs_hz: Sequence[float] | None = None
) -> str:
    """Return the summary as Markdown: e_rms per controller and frequency, learning, confusion.

    Median and 95th-percentile e_rms (µm) per controller and frequency; with online
    learning, per online frequency the learning filter and the fraction of stable-loop units
    on which each learner halved e_rms from run 1; and the confusion matrix of the
    predicted against the measured verdicts with its balanced accuracy and class fractions.

    Parameters
    ----------
    summary : RobustnessSummary or mapping
        :func:`~piezo_opt.studies.robustness.summary.summarise` output, or its plain form
        (e.g. ``robustness_summary.json`` read back).
    freqs_hz : sequence of float, optional
        Columns of the e_rms table (Hz); default every frequency of the summary.
    """
    if isinstance(summary, RobustnessSummary):
        summary = summary.to_dict()
    freqs = (
        [freq_key(f) for f in freqs_hz]
        if freqs_hz
        else sorted({f for c in summary["controllers"].values() for f in c}, key=float)
    )
    lines = [
        "| controller | " + " | ".join(f"{f} Hz median / p95 (µm)" for f in freqs) + " |",
        "|---|" + "---|" * len(freqs),
    ]
    for name, per_f in summary["controllers"].items():
        cells = []
        for f in freqs:
            e = per_f.get(f)
            cells.append(
                "–" if e is None else f"{e['e_rms_um_median']:.3g} / {e['e_rms_um_p95']:.3g}"
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if summary.get("online"):
        lines += ["", *_markdown_online(summary)]
    if summary.get("confusion"):
        lines += ["", *_markdown_confusion(summary["confusion"])]
    return "\n".join(lines)


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100.0 * x:.1f} %"


def _markdown_online(summary: dict) -> list[str]:
    """Per online frequency: the filter and each learner's success rate."""
    lines = [
        "| f (Hz) | filter γ, Q cut-off | learner | stable-loop units | halved e_rms "
        "| monotone | median e_rms run 1 → last (µm) |",
        "|---|---|---|---|---|---|---|",
    ]
    filters = summary.get("learning_filter", {})
    for key in sorted(summary["online"], key=float):
        flt = filters.get(key)
        fcell = "–" if flt is None else f"{flt['gamma']:g}, {flt['q_cutoff_hz']:.0f} Hz"
        for name, s in summary["online"][key].items():
            lines.append(
                f"| {key} | {fcell} | {name} | {s['n_stable_loop']} / {s['n']} "
                f"| {_pct(s['halved_fraction'])} | {_pct(s['monotone_fraction'])} "
                f"| {s['e_rms_first_um_median']:.3g} → {s['e_rms_final_um_median']:.3g} |"
            )
    return lines


def _markdown_confusion(c: ConfusionMatrix | Mapping[str, Any]) -> list[str]:
    """Return the confusion matrix, its balanced accuracy and class fractions as lines."""
    if isinstance(c, ConfusionMatrix):
        c = c.to_dict()
    m = c["matrix"]
    lines = [
        f"Confusion matrix ({c['n']} cases, {c['n_excluded']} excluded): predicted × measured",
        "",
        "| predicted \\ measured | contracts | diverges |",
        "|---|---|---|",
    ]
    for p in VERDICT_CLASSES:
        lines.append(f"| {p} | {m[p]['contracts']} | {m[p]['diverges']} |")
    fr = c["class_fractions"]
    lines += [
        "",
        f"balanced accuracy {_pct(c['balanced_accuracy'])}, accuracy {_pct(c['accuracy'])}; "
        f"measured classes: contracts {_pct(fr['contracts'])}, diverges {_pct(fr['diverges'])}",
    ]
    for name, mm in c["per_controller"].items():
        cells = ", ".join(f"{p}→{q} {mm[p][q]}" for p in VERDICT_CLASSES for q in VERDICT_CLASSES)
        lines.append(f"- {name}: {cells}")
    return lines
