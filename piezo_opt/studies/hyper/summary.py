"""Summary of a hyper-parameter table: best settings, trends and the text table."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from piezo_opt.io import json_ready
from piezo_opt.studies.hyper.grid import lam_tag
from piezo_opt.sweep.rows import first_row_per_case, frequency_keys, is_finite_number, ok_rows

__all__ = ["HyperSummary", "format_summary", "summarise"]


@dataclass(frozen=True)
class HyperSummary:
    """Best settings and trends of a hyper-parameter table (:func:`summarise`), JSON-ready.

    Attributes
    ----------
    n_cases, n_ok, n_failed : int
        Cases of the table, finished and failed.
    failures : dict
        Case id → error of the failed cases.
    best_by_cv_sse : dict or None
        The (n_hidden, λ) of the lowest cross-validated SSE per sample (ties: fewer nodes,
        smaller λ), with its CV and closed-loop figures, and the η with the lowest final
        online e_rms at that pair; None when no case finished.
    best_by_offline_e_rms : dict or None
        The (n_hidden, λ) of the lowest geometric-mean offline e_rms over the frequencies
        (µm).
    best_by_online_e_rms : dict or None
        The (n_hidden, λ, η) of the lowest final online e_rms at the highest frequency (µm).
    cv_sse_by_n_hidden : dict
        Per λ (key :func:`~piezo_opt.studies.hyper.grid.lam_tag`) the list of
        ``[n_hidden, cv_sse_per_sample_v2, cv_sse_per_sample_std_v2]``, by n_hidden.
    online_stop_reasons : dict
        Count per stop reason of the online learning.
    wall_time_s : float or None
        Wall time of the sweep (s), set by :func:`~piezo_opt.studies.hyper.run.run_hyper`
        (None otherwise) ...
    n_resumed : int or None
        ... with the cases read back from the journal ...
    config : dict or None
        ... the sweep's configuration ...
    feedback_gains : dict or None
        ... and the loop's gains.
    """

    n_cases: int
    n_ok: int
    n_failed: int
    failures: dict[str, str]
    best_by_cv_sse: dict[str, Any] | None
    best_by_offline_e_rms: dict[str, Any] | None
    best_by_online_e_rms: dict[str, Any] | None
    cv_sse_by_n_hidden: dict[str, list[list[Any]]]
    online_stop_reasons: dict[str, int]
    wall_time_s: float | None = None
    n_resumed: int | None = None
    config: dict[str, Any] | None = None
    feedback_gains: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain data (``hyper_summary.json``); the run fields only when set."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name in _RUN_FIELDS:
            if out[name] is None:
                del out[name]
        return out


_RUN_FIELDS = ("wall_time_s", "n_resumed", "config", "feedback_gains")


def _argmin(rows: list[dict[str, Any]], key: str, keys: Sequence[str]) -> dict[str, Any] | None:
    cand = [r for r in rows if is_finite_number(r.get(key))]
    if not cand:
        return None
    best = min(cand, key=lambda r: (r[key], *(r.get(k, 0) for k in keys)))
    return best


_CASE_COLUMNS = (
    "cv_sse_per_sample_v2",
    "cv_sse_per_sample_std_v2",
    "train_sse_per_sample_v2",
    "e_rms_geomean_um",
)


#: Online columns of the ``best_by_online_e_rms`` entry.
_ONLINE_COLUMNS = (
    "online_e_rms_first_um",
    "online_e_rms_final_um",
    "online_e_rms_best_um",
    "online_best_run",
    "online_stop_reason",
)


def _case_entry(r: dict[str, Any] | None, case_cols: Sequence[str]) -> dict[str, Any] | None:
    """(n_hidden, λ) of a row with its per-case columns; None for no row."""
    if r is None:
        return None
    return {"n_hidden": r["n_hidden"], "lam": r["lam"], **{c: r.get(c) for c in case_cols}}


def _best_by_cv_sse(
    per_case: list[dict[str, Any]], ok: list[dict[str, Any]], case_cols: Sequence[str]
) -> dict[str, Any] | None:
    """Case of the lowest CV SSE per sample, with the η of its lowest final online e_rms."""
    best = _case_entry(_argmin(per_case, "cv_sse_per_sample_v2", ("n_hidden", "lam")), case_cols)
    if best is not None:
        same = [r for r in ok if (r["n_hidden"], r["lam"]) == (best["n_hidden"], best["lam"])]
        eta = _argmin(same, "online_e_rms_final_um", ("step_fraction",))
        best["step_fraction"] = None if eta is None else eta["step_fraction"]
        best["online_e_rms_final_um"] = None if eta is None else eta["online_e_rms_final_um"]
    return best


def _best_by_online_e_rms(
    ok: list[dict[str, Any]], case_cols: Sequence[str]
) -> dict[str, Any] | None:
    """(n_hidden, λ, η) of the lowest final online e_rms, with its online figures."""
    on = _argmin(ok, "online_e_rms_final_um", ("n_hidden", "lam", "step_fraction"))
    if on is None:
        return None
    return {
        **_case_entry(on, case_cols),
        "step_fraction": on["step_fraction"],
        **{k: on.get(k) for k in _ONLINE_COLUMNS},
    }


def _cv_sse_trend(per_case: list[dict[str, Any]]) -> dict[str, list[list[Any]]]:
    """Per λ tag, ``[n_hidden, CV SSE per sample, its std]`` by n_hidden."""
    trend: dict[str, list[list[Any]]] = {}
    for r in sorted(per_case, key=lambda r: (r["lam"], r["n_hidden"])):
        trend.setdefault(lam_tag(r["lam"]), []).append(
            [r["n_hidden"], r.get("cv_sse_per_sample_v2"), r.get("cv_sse_per_sample_std_v2")]
        )
    return trend


def _stop_reasons(ok: list[dict[str, Any]]) -> dict[str, int]:
    """Count of the online learning's stop reasons over the rows."""
    reasons: dict[str, int] = {}
    for r in ok:
        reason = str(r.get("online_stop_reason", ""))
        reasons[reason] = reasons.get(reason, 0) + 1
    return reasons


def summarise(rows: Sequence[dict[str, Any]]) -> HyperSummary:
    """Best settings and trends of a hyper-parameter table; failed rows are left out.

    Parameters
    ----------
    rows : sequence of dict
        Rows of :func:`~piezo_opt.studies.hyper.run.run_hyper` (``SweepResult.rows`` or
        :func:`~piezo_opt.sweep.results.read_sweep_csv` output).

    Returns
    -------
    HyperSummary
        JSON-ready (NaN as None); a best entry is None when no case finished.
    """
    rows = list(rows)
    cases = {r["case_id"] for r in rows}
    failed = {r["case_id"]: r.get("error", "") for r in rows if r.get("status") == "failed"}
    ok = ok_rows(rows)
    per_case = first_row_per_case(rows)
    case_cols = [*_CASE_COLUMNS, *(f"e_rms_um_{k}" for k in frequency_keys(ok))]
    best_cv = _best_by_cv_sse(per_case, ok, case_cols)
    best_off = _case_entry(_argmin(per_case, "e_rms_geomean_um", ("n_hidden", "lam")), case_cols)
    best_on = _best_by_online_e_rms(ok, case_cols)
    trend = _cv_sse_trend(per_case)
    reasons = _stop_reasons(ok)
    plain = json_ready(
        {
            "n_cases": len(cases),
            "n_ok": len(cases) - len(failed),
            "n_failed": len(failed),
            "failures": failed,
            "best_by_cv_sse": best_cv,
            "best_by_offline_e_rms": best_off,
            "best_by_online_e_rms": best_on,
            "cv_sse_by_n_hidden": trend,
            "online_stop_reasons": reasons,
        }
    )
    return HyperSummary(**plain)


def _fmt(value: Any, spec: str) -> str:
    return format(value, spec) if is_finite_number(value) else "–"


def format_summary(
    rows: Sequence[dict[str, Any]], summary: HyperSummary | Mapping[str, Any] | None = None
) -> str:
    """Format the table as text, one line per (n_hidden, λ), then the best settings.

    Parameters
    ----------
    rows : sequence of dict
        Rows of :func:`~piezo_opt.studies.hyper.run.run_hyper`.
    summary : HyperSummary or mapping, optional
        :func:`summarise` of the rows (computed if not given), or its plain form (e.g.
        ``hyper_summary.json`` read back).

    Returns
    -------
    str
        CV SSE per sample ± std and training SSE per sample (V²), offline e_rms per
        frequency (µm), final online e_rms per η (µm); failed cases with their error.
    """
    summary = summarise(rows) if summary is None else summary
    if isinstance(summary, HyperSummary):
        summary = summary.to_dict()
    ok = ok_rows(rows)
    freqs = frequency_keys(ok)
    etas = sorted({r["step_fraction"] for r in ok if "step_fraction" in r})
    head = (
        f"{'J':>3} {'lambda':>8} {'CV SSE/N (V²)':>14} {'± std':>9} {'train (V²)':>10} "
        + " ".join(f"{'e_rms ' + k:>12}" for k in freqs)
        + " "
        + " ".join(f"{'online a=' + format(a, 'g'):>13}" for a in etas)
    )
    lines = [head + "   (e_rms in µm: offline per frequency, final online per step fraction)"]
    failed = {r["case_id"]: r for r in rows if r.get("status") == "failed"}
    order = sorted(
        {(r["n_hidden"], r["lam"], r["case_id"]) for r in rows if "n_hidden" in r},
        key=lambda t: (t[0], t[1]),
    )
    for j, lam, cid in order:
        if cid in failed:
            lines.append(f"{j:>3} {lam:>8.2g} failed: {failed[cid].get('error', '')}")
            continue
        crows = [r for r in ok if r["case_id"] == cid]
        if not crows:
            continue
        r = crows[0]
        online = {c["step_fraction"]: c.get("online_e_rms_final_um") for c in crows}
        lines.append(
            f"{j:>3} {lam:>8.2g} {_fmt(r.get('cv_sse_per_sample_v2'), '14.4g')} "
            f"{_fmt(r.get('cv_sse_per_sample_std_v2'), '9.2g')} "
            f"{_fmt(r.get('train_sse_per_sample_v2'), '10.4g')} "
            + " ".join(_fmt(r.get(f"e_rms_um_{k}"), "12.4g") for k in freqs)
            + " "
            + " ".join(_fmt(online.get(a), "13.4g") for a in etas)
        )

    def best(label: str, entry: dict[str, Any] | None, metric: str, unit: str) -> str:
        if entry is None:
            return f"{label}: none (no case finished)"
        eta = entry.get("step_fraction")
        eta_text = "" if eta is None else f", step fraction {eta:g}"
        return (
            f"{label}: J = {entry['n_hidden']}, lambda = {entry['lam']:g}{eta_text} "
            f"({metric} {_fmt(entry.get(metric), '.4g')} {unit})"
        )

    lines += [
        best("best by CV SSE", summary["best_by_cv_sse"], "cv_sse_per_sample_v2", "V²"),
        best(
            "best by offline e_rms (geometric mean over frequencies)",
            summary["best_by_offline_e_rms"],
            "e_rms_geomean_um",
            "µm",
        ),
        best(
            "best by final online e_rms",
            summary["best_by_online_e_rms"],
            "online_e_rms_final_um",
            "µm",
        ),
    ]
    return "\n".join(lines)
