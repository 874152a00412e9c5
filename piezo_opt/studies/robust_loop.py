"""Comparison of robust loop structures for the built-in stage over the unit variation.

Each structure of :data:`~piezo_opt.control.structures.ROBUST_STRUCTURES` is designed over
:func:`~piezo_opt.control.robust.variation_model_set` and evaluated on drawn units
(:func:`~piezo_opt.control.robust.evaluate_units`) and in saturated full-stroke steps on a
sample of units (:func:`saturated_step_check`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.robust import evaluate_units, variation_model_set
from piezo_opt.control.structures import ROBUST_STRUCTURES, RobustDesign, design_robust
from piezo_opt.io import write_json
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plant.variation import StageVariation, draw_stage
from piezo_opt.signals.trajectories import from_samples

__all__ = [
    "StepCheck",
    "StructureComparison",
    "compare_structures",
    "format_table",
    "saturated_step_check",
    "step_reference",
]


@dataclass(frozen=True)
class StepCheck:
    """Full-stroke steps on drawn units (:func:`saturated_step_check`).

    Attributes
    ----------
    n_units : int
        Units stepped.
    n_limit_cycles : int
        Units whose tail RMS exceeds the threshold.
    worst_tail_rms_nm : float
        Largest tail RMS over the units (nm; NaN for no unit).
    threshold_nm : float
        Limit-cycle threshold (nm): the factor × the sensor noise σ.
    tail_rms_nm : list of float
        Per unit, the largest tail RMS over the three levels (nm).
    """

    n_units: int
    n_limit_cycles: int
    worst_tail_rms_nm: float
    threshold_nm: float
    tail_rms_nm: list[float]

    def to_dict(self) -> dict[str, Any]:
        """Plain data."""
        return {
            "n_units": self.n_units,
            "n_limit_cycles": self.n_limit_cycles,
            "worst_tail_rms_nm": self.worst_tail_rms_nm,
            "threshold_nm": self.threshold_nm,
            "tail_rms_nm": self.tail_rms_nm,
        }


@dataclass(frozen=True)
class StructureComparison:
    """Every robust structure designed, evaluated and step-tested (:func:`compare_structures`).

    Attributes
    ----------
    rows : list of dict
        One row per structure: the nominal and over-units figures (Hz, dB, deg, nm), the
        design time (s), the design (plain data) and, with steps, the limit-cycle count.
    n_models : int
        Models of the variation model set the structures are designed over.
    n_units : int
        Drawn units of the evaluation.
    seed : int
        Seed of the draws.
    """

    rows: list[dict[str, Any]]
    n_models: int
    n_units: int
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """Plain data (``robust_loop.json`` holds it with NaN as None)."""
        return {
            "rows": self.rows,
            "n_models": self.n_models,
            "n_units": self.n_units,
            "seed": self.seed,
        }


def step_reference(
    fs_hz: float, *, low_um: float = 5.0, high_um: float = 95.0, hold_s: float = 0.06
):
    """Return the reference ``low → high → low`` µm, each level held ``hold_s`` s."""
    n = round(hold_s * fs_hz)
    r = np.concatenate([np.full(n, low_um), np.full(n, high_um), np.full(n, low_um)])
    return from_samples(np.arange(r.size) / fs_hz, r, fs_hz=fs_hz, name="full-stroke steps")


def saturated_step_check(
    design: RobustDesign,
    variation: StageVariation | None = None,
    *,
    n_units: int = 20,
    seed: int = 0,
    tail_s: float = 0.02,
    factor: float = 10.0,
) -> StepCheck:
    """Run full-stroke steps (5 → 95 → 5 µm) on drawn units and detect limit cycles.

    A unit limit-cycles when, in the last ``tail_s`` s of any level, the true error's
    oscillation (RMS after removing a linear trend) exceeds ``factor`` × the sensor noise σ.

    Returns
    -------
    StepCheck
        Units stepped, limit cycles, the worst and per-unit tail RMS (nm), the threshold.
    """
    variation = StageVariation() if variation is None else variation
    nominal = StageParams()
    traj = step_reference(nominal.fs_hz)
    n_level = traj.n_samples // 3
    n_tail = round(tail_s * nominal.fs_hz)
    threshold_nm = factor * nominal.sensor_noise_um * 1e3
    tails = []
    for i in range(int(n_units)):
        params, _ = draw_stage(variation, nominal, seed, i)
        res = simulate(PiezoStage(params), traj, feedback=design.controller())
        worst = 0.0
        for level in range(3):
            seg = res.e[(level + 1) * n_level - n_tail : (level + 1) * n_level]
            t = np.arange(seg.size)
            resid = seg - np.polyval(np.polyfit(t, seg, 1), t)
            worst = max(worst, float(np.sqrt(np.mean(resid**2))) * 1e3)
        tails.append(worst)
    tails_arr = np.array(tails)
    return StepCheck(
        n_units=int(n_units),
        n_limit_cycles=int(np.sum(tails_arr > threshold_nm)),
        worst_tail_rms_nm=float(tails_arr.max()) if tails else math.nan,
        threshold_nm=threshold_nm,
        tail_rms_nm=tails_arr.tolist(),
    )


def compare_structures(
    structures: Sequence[str] = ROBUST_STRUCTURES,
    *,
    n_units: int = 200,
    n_step_units: int = 20,
    seed: int = 0,
    out: str | Path | None = None,
) -> StructureComparison:
    """Design, evaluate and step-test every structure; optionally write ``robust_loop.json``.

    Returns
    -------
    StructureComparison
        One row per structure with the nominal and over-units figures (Hz, dB, deg, nm).
    """
    models = list(variation_model_set().values())
    fs = StageParams().fs_hz
    rows = []
    for name in structures:
        design = design_robust(name, models, fs)
        ev = evaluate_units(design.transfer_function(), n_units=n_units, seed=seed)
        summ = ev.summary()
        nom = ev.nominal
        row = {
            "structure": name,
            "bandwidth_hz": nom.bandwidth_hz,
            "gain_margin_db": nom.gain_margin_db,
            "phase_margin_deg": nom.phase_margin_deg,
            "sensitivity_peak_db": nom.sensitivity_peak_db,
            "noise_nm_rms": nom.noise_nm_rms,
            "mode_damping": nom.mode_damping,
            "design_time_s": design.design_time_s,
            **summ,
            "design": design.to_dict(),
        }
        if n_step_units > 0:
            steps = saturated_step_check(design, n_units=n_step_units, seed=seed)
            row["n_limit_cycles"] = steps.n_limit_cycles
            row["n_step_units"] = steps.n_units
            row["worst_tail_rms_nm"] = steps.worst_tail_rms_nm
        rows.append(row)
    result = StructureComparison(rows, len(models), n_units, seed)
    if out is not None:
        path = Path(out)
        path.mkdir(parents=True, exist_ok=True)
        write_json(path / "robust_loop.json", _finite(result.to_dict()), kind="robust_loop")
    return result


def _finite(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def format_table(result: StructureComparison) -> str:
    """Markdown table of :func:`compare_structures` rows."""
    head = (
        "| structure | BW Hz | GM dB | PM ° | Ms dB | noise nm | stable | margins met | "
        "GM p05/worst dB | PM p05/worst ° | Ms worst dB | ζ worst | limit cycles | t s |"
    )
    lines = [head, "|" + "---|" * 14]
    for r in result.rows:
        lc = f"{r.get('n_limit_cycles', '-')}/{r.get('n_step_units', '-')}"
        lines.append(
            f"| {r['structure']} | {r['bandwidth_hz']:.1f} | {r['gain_margin_db']:.1f} | "
            f"{r['phase_margin_deg']:.1f} | {r['sensitivity_peak_db']:.2f} | "
            f"{r['noise_nm_rms']:.2f} | {r['n_stable']}/{r['n_units']} | "
            f"{r['n_margins_met']}/{r['n_units']} | {r['gain_margin_db_p05']:.1f}/"
            f"{r['gain_margin_db_worst']:.1f} | {r['phase_margin_deg_p05']:.1f}/"
            f"{r['phase_margin_deg_worst']:.1f} | {r['sensitivity_peak_db_worst']:.2f} | "
            f"{r['mode_damping_worst']:.3f} | {lc} | {r['design_time_s']:.1f} |"
        )
    return "\n".join(lines)
