"""Statistics of a robustness table: :func:`summarise`, the verdicts' :func:`confusion_matrix`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from piezo_opt.studies.robustness.bundle import NominalBundle
from piezo_opt.studies.robustness.config import (
    CONFUSION_CONTROLLERS,
    CONTROLLERS,
    LEARNING_CONTROLLERS,
    PAPER_CONTROLLER,
    RANKED_PARAMETERS,
    REJECTED_CONTROLLER,
    VERDICT_CLASSES,
    VERDICT_RISE_TOL,
    freq_key,
)

__all__ = ["ConfusionMatrix", "RobustnessSummary", "confusion_matrix", "summarise"]


@dataclass(frozen=True)
class ConfusionMatrix:
    """Predicted × measured learning verdicts ('contracts', 'diverges') of learning rows.

    Attributes
    ----------
    n : int
        Rows used.
    n_excluded : int
        Rows left out (unstable nominal loop on the unit, or no prediction).
    matrix : dict
        ``matrix[predicted][measured]``: counts.
    per_controller : dict
        ``per_controller[name]``: the same matrix per controller.
    class_fractions : dict
        Measured classes over the rows used (None for no row).
    recall : dict
        Per measured class (None when the class is empty).
    balanced_accuracy : float or None
        Mean of the recalls (None when a class is empty).
    accuracy : float or None
        Correct verdicts over the rows used (None for no row).
    """

    n: int
    n_excluded: int
    matrix: dict[str, dict[str, int]]
    per_controller: dict[str, dict[str, dict[str, int]]]
    class_fractions: dict[str, float | None]
    recall: dict[str, float | None]
    balanced_accuracy: float | None
    accuracy: float | None

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the ``confusion`` entry of ``robustness_summary.json``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class RobustnessSummary:
    """Statistics of a robustness table (:func:`summarise`), with the run's facts.

    Attributes
    ----------
    n_stages, n_failed : int
        Stages (cases) in the table and those that failed.
    failures : list of str
        ``"case_id: error"`` of the failed cases, sorted.
    controllers : dict
        ``controllers[name][f"{f:g}"]``: n, median / p95 / max of e_rms_um and e_max_um
        (µm), the nominal e_rms_um, the stage parameter with the largest |Spearman ρ|
        against e_rms, of the parameter or of its distance from the median (which catches
        errors growing both ways from the nominal), and the ρ of every ranked parameter.
    online : dict
        ``online[f"{f:g}"][name]`` per learning controller: units, units with a stable
        loop, the fraction of those that halved e_rms from run 1 by the last run
        (``halved_fraction``, the robustness target), improved, monotone, the median first /
        last e_rms (µm), predicted and measured verdict counts.
    loop : dict or None
        Units on which the nominal loop is unstable, 5th-percentile margins (dB, deg); None
        when the rows carry no loop columns.
    confusion : ConfusionMatrix or None
        Of the :data:`~piezo_opt.studies.robustness.config.CONFUSION_CONTROLLERS` rows at
        the highest online frequency; None without learning rows.
    learning_filter : dict or None
        The bundle's γ, ``Q`` cut-off (Hz) and nominal-set contraction per online frequency;
        None without a bundle or filters.
    wall_time_s : float or None
        Wall time of the sweep (s), set by
        :func:`~piezo_opt.studies.robustness.run.run_robustness` (None otherwise) ...
    n_resumed : int or None
        ... with the cases read back from the journal ...
    config : dict or None
        ... the study's settings (:meth:`RobustnessConfig.to_dict`) ...
    nominal : dict or None
        ... and the bundle's nominal-stage errors (µm).
    """

    n_stages: int
    n_failed: int
    failures: list[str]
    controllers: dict[str, dict[str, dict[str, Any]]]
    online: dict[str, dict[str, dict[str, Any]]]
    loop: dict[str, Any] | None = None
    confusion: ConfusionMatrix | None = None
    learning_filter: dict[str, dict[str, float]] | None = None
    wall_time_s: float | None = None
    n_resumed: int | None = None
    config: dict[str, Any] | None = None
    nominal: dict[str, dict[str, dict[str, float]]] | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain data (``robustness_summary.json``); entries that are None are left out."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None and f.name not in _REQUIRED:
                continue
            out[f.name] = value.to_dict() if isinstance(value, ConfusionMatrix) else value
        return out


_REQUIRED = ("n_stages", "n_failed", "failures", "controllers", "online")


def _spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman rank correlation, None where it is undefined (< 3 points or a constant)."""
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
        return None
    return float(spearmanr(x[ok], y[ok]).statistic)


def summarise(
    rows: Sequence[dict[str, Any]], bundle: NominalBundle | None = None
) -> RobustnessSummary:
    """Statistics of a robustness table.

    Parameters
    ----------
    rows : sequence of dict
        The sweep's rows (failed cases included; they are counted, not used).
    bundle : NominalBundle, optional
        Adds the nominal-stage errors for reference, and the learning filters' reports.

    Returns
    -------
    RobustnessSummary
        Per controller and frequency the error statistics (µm) and what drives them, per
        learning controller its success rates, the confusion matrix of the verdicts, the
        nominal loop on the units (its run fields are None).
    """
    ok = [r for r in rows if r.get("status", "ok") == "ok"]
    failed = {r["case_id"] for r in rows if r.get("status") == "failed"}
    controllers: dict[str, dict[str, dict[str, Any]]] = {}
    online: dict[str, dict[str, dict[str, Any]]] = {}
    stages = list({r["case_id"]: r for r in ok}.values())
    loop = _loop_summary(stages) if stages and "loop_stable" in stages[0] else None
    freqs = sorted({float(r["freq_hz"]) for r in ok})
    names = [*CONTROLLERS, *LEARNING_CONTROLLERS, PAPER_CONTROLLER, REJECTED_CONTROLLER]
    for name in names:
        for f in freqs:
            sel = [r for r in ok if r["controller"] == name and float(r["freq_hz"]) == f]
            if not sel:
                continue
            key = freq_key(f)
            controllers.setdefault(name, {})[key] = _error_summary(sel, bundle, name, key)
            if name not in CONTROLLERS:
                online.setdefault(key, {})[name] = _online_summary(sel, bundle, key)
    learned = [r for r in ok if r["controller"] in CONFUSION_CONTROLLERS]
    confusion = None
    if learned:
        top = max(float(r["freq_hz"]) for r in learned)
        confusion = confusion_matrix([r for r in learned if float(r["freq_hz"]) == top])
    has_filters = bundle is not None and bool(bundle.filter_reports)
    return RobustnessSummary(
        n_stages=len({r.get("case_id") for r in rows}),
        n_failed=len(failed),
        failures=sorted(
            {f"{r['case_id']}: {r['error']}" for r in rows if r.get("status") == "failed"}
        ),
        controllers=controllers,
        online=online,
        loop=loop,
        confusion=confusion,
        learning_filter=dict(bundle.filter_reports) if has_filters else None,
    )


def _loop_summary(stages: list[dict]) -> dict[str, Any]:
    """Units on which the nominal loop is unstable; 5th-percentile margins (dB, deg)."""
    stable = [bool(r["loop_stable"]) for r in stages]
    gm = np.array([r["loop_gain_margin_db"] for r in stages], dtype=float)
    pm = np.array([r["loop_phase_margin_deg"] for r in stages], dtype=float)
    return {
        "unstable_stages": int(len(stable) - sum(stable)),
        "gain_margin_db_p5": float(np.nanpercentile(gm, 5)),
        "phase_margin_deg_p5": float(np.nanpercentile(pm, 5)),
    }


def _error_summary(
    sel: list[dict], bundle: NominalBundle | None, name: str, key: str
) -> dict[str, Any]:
    """Error statistics (µm) of one controller at one frequency, and what drives them."""
    e_rms = np.array([r["e_rms_um"] for r in sel], dtype=float)
    e_max = np.array([r["e_max_um"] for r in sel], dtype=float)
    params = {
        p: np.array([r[p] for r in sel], dtype=float) for p in RANKED_PARAMETERS if p in sel[0]
    }
    ranks = {p: _spearman(x, e_rms) for p, x in params.items()}
    # |x - median| catches errors that grow both ways from the nominal (a V shape)
    ranks_dev = {p: _spearman(np.abs(x - np.median(x)), e_rms) for p, x in params.items()}
    influence = {
        p: max(abs(v) for v in (ranks[p], ranks_dev[p]) if v is not None)
        for p in params
        if ranks[p] is not None or ranks_dev[p] is not None
    }
    entry = {
        "n": len(sel),
        "e_rms_um_median": float(np.median(e_rms)),
        "e_rms_um_p95": float(np.percentile(e_rms, 95)),
        "e_rms_um_max": float(np.max(e_rms)),
        "e_max_um_median": float(np.median(e_max)),
        "e_max_um_p95": float(np.percentile(e_max, 95)),
        "most_influential_parameter": max(influence, key=influence.get) if influence else None,
        "spearman_rho": ranks,
        "spearman_rho_abs_deviation": ranks_dev,
    }
    if bundle is not None:
        nominal = "OfflineRBFNN+FB" if name in CONFUSION_CONTROLLERS else name
        ref = bundle.nominal_metrics.get(nominal, {}).get(key)
        entry["nominal_e_rms_um"] = ref["e_rms_um"] if ref else None
    return entry


def _online_summary(sel: list[dict], bundle: NominalBundle | None, key: str) -> dict:
    """Success rates of one learning controller at one frequency (over stable-loop units)."""
    first = np.array([r["e_rms_first_um"] for r in sel], dtype=float)
    final = np.array([r["e_rms_um"] for r in sel], dtype=float)
    stable = [r for r in sel if r.get("loop_stable", True)]
    predicted = [r["predicted_verdict"] for r in sel]
    measured = [r["measured_verdict"] for r in sel]
    summary: dict[str, Any] = {
        "n": len(sel),
        "n_stable_loop": len(stable),
        "halved_fraction": (
            float(np.mean([bool(r["halved"]) for r in stable])) if stable else None
        ),
        "improved_fraction": float(np.mean(final < first)),
        "monotone_fraction": float(
            np.mean([r["max_run_ratio"] <= 1.0 + VERDICT_RISE_TOL for r in sel])
        ),
        "e_rms_first_um_median": float(np.median(first)),
        "e_rms_final_um_median": float(np.median(final)),
        "verdict_agreement": float(
            np.mean([p == m for p, m in zip(predicted, measured, strict=True)])
        ),
        "first_ratio_abs_error_median": _median_abs_diff(sel),
        "first_ratio_sign_agreement": _sign_agreement(sel),
        "predicted": {v: predicted.count(v) for v in sorted(set(predicted))},
        "measured": {v: measured.count(v) for v in sorted(set(measured))},
    }
    ref = None if bundle is None else bundle.nominal_metrics["OfflineRBFNN+FB"].get(key)
    if ref is not None:
        summary["nominal_offline_e_rms_um"] = ref["e_rms_um"]
        summary["recovered_fraction"] = float(np.mean(final <= 1.1 * ref["e_rms_um"]))
    return summary


def confusion_matrix(rows: Sequence[dict[str, Any]]) -> ConfusionMatrix:
    """Predicted × measured learning verdicts of learning rows, with balanced accuracy.

    Rows on a unit whose nominal loop is unstable (``loop_stable`` False) or without a
    prediction (``predicted_verdict`` not 'contracts' / 'diverges') are left out and
    counted.

    Parameters
    ----------
    rows : sequence of dict
        Learning rows (``controller``, ``predicted_verdict``, ``measured_verdict``,
        optionally ``loop_stable``).

    Returns
    -------
    ConfusionMatrix
        Counts over the rows used, per controller, recalls, balanced accuracy, accuracy.

    Raises
    ------
    ValueError
        For a measured verdict that is not 'contracts' or 'diverges'.
    """
    used, excluded = [], 0
    for r in rows:
        if r["measured_verdict"] not in VERDICT_CLASSES:
            raise ValueError(
                f"measured_verdict must be one of {VERDICT_CLASSES}, got {r['measured_verdict']!r}"
            )
        if r.get("loop_stable", True) and r["predicted_verdict"] in VERDICT_CLASSES:
            used.append(r)
        else:
            excluded += 1

    def matrix(sel: list[dict]) -> dict[str, dict[str, int]]:
        return {
            p: {
                m: sum(r["predicted_verdict"] == p and r["measured_verdict"] == m for r in sel)
                for m in VERDICT_CLASSES
            }
            for p in VERDICT_CLASSES
        }

    total = matrix(used)
    n = len(used)
    per_class = {m: sum(total[p][m] for p in VERDICT_CLASSES) for m in VERDICT_CLASSES}
    recall = {m: (total[m][m] / per_class[m] if per_class[m] else None) for m in VERDICT_CLASSES}
    names = list(dict.fromkeys(r["controller"] for r in used))
    return ConfusionMatrix(
        n=n,
        n_excluded=excluded,
        matrix=total,
        per_controller={c: matrix([r for r in used if r["controller"] == c]) for c in names},
        class_fractions={m: (per_class[m] / n if n else None) for m in VERDICT_CLASSES},
        recall=recall,
        balanced_accuracy=(
            None if None in recall.values() else float(np.mean(list(recall.values())))
        ),
        accuracy=(sum(total[m][m] for m in VERDICT_CLASSES) / n) if n else None,
    )


def _median_abs_diff(sel: list[dict]) -> float | None:
    """Median |predicted − measured| first-run error ratio over the predicted units."""
    d = np.array([r["predicted_first_ratio"] - r["measured_first_ratio"] for r in sel], float)
    d = d[np.isfinite(d)]
    return float(np.median(np.abs(d))) if d.size else None


def _sign_agreement(sel: list[dict]) -> float | None:
    """Fraction of predicted units where predicted and measured first ratios agree on < 1."""
    p = np.array([r["predicted_first_ratio"] for r in sel], float)
    m = np.array([r["measured_first_ratio"] for r in sel], float)
    ok = np.isfinite(p) & np.isfinite(m)
    return float(np.mean((p[ok] < 1) == (m[ok] < 1))) if ok.any() else None
