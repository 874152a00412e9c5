"""Loop design of the built-in stage: design time, bandwidth, robustness over the unit variation.

Run: ``python benchmarks/bench_loop_design.py [--units 200] [--out benchmarks/results]``.
Prints a table and writes ``bench_loop_design.json``.

Workload: the default design of :func:`piezo_opt.control.design.design_for_stage` (robust over
the ``StageVariation`` model set) and, as the reference measured in the same run, 0.1's
near-inversion PI + notch (``robust=False``). Each is evaluated on ``--units`` drawn units
(``draw_stage(StageVariation(), StageParams(), seed=0, i)``), from each unit's own discrete
model (ZOH, amplifier lag, one sample of delay) at its smallest and largest hysteresis slope
(a unit's figure is the worse of the two), and in full-stroke steps 5 → 95 → 5 µm on the same
units (a limit cycle: the detrended true error in the last 20 ms of a level above 10 σ of the
sensor noise). Targets of the default: 200/200 stable, GM ≥ 6 dB and PM ≥ 30° on ≥ 95 %, no
limit cycle, nominal bandwidth ≥ 150 Hz, design ≤ 5 s.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from piezo_opt.control.design import design_for_stage
from piezo_opt.control.pid import controller_tf
from piezo_opt.control.robust import evaluate_units
from piezo_opt.io import write_json
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.studies.robust_loop import saturated_step_check


def _measure(robust: bool, n_units: int) -> dict:
    stage = PiezoStage(seed=0)
    t0 = time.perf_counter()
    design = design_for_stage(stage, robust=robust)
    design_s = time.perf_counter() - t0
    units = evaluate_units(controller_tf(design.gains), n_units=n_units, seed=0)
    steps = saturated_step_check(design, n_units=n_units, seed=0)
    return {
        "structure": design.structure,
        "design_s": design_s,
        "bandwidth_hz": design.bandwidth_hz,
        "gain_margin_db": design.gain_margin_db,
        "phase_margin_deg": design.phase_margin_deg,
        "sensitivity_peak_db": design.sensitivity_peak_db,
        "noise_nm_rms": units.nominal.noise_nm_rms,
        "units": units.summary(),
        "steps": {k: v for k, v in steps.to_dict().items() if k != "tail_rms_nm"},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--units", type=int, default=200, help="drawn units (default 200)")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    rows = {
        "default (robust)": _measure(True, args.units),
        "0.1 notch": _measure(False, args.units),
    }
    print(
        f"{'design':>17} {'structure':>17} {'BW Hz':>7} {'GM dB':>6} {'PM °':>6} "
        f"{'noise nm':>8} {'stable':>8} {'margins':>8} {'GM p05':>7} {'PM p05':>7} "
        f"{'lim.cyc.':>8} {'design s':>8}"
    )
    for name, r in rows.items():
        u, s = r["units"], r["steps"]
        print(
            f"{name:>17} {r['structure']:>17} {r['bandwidth_hz']:7.1f} "
            f"{r['gain_margin_db']:6.1f} {r['phase_margin_deg']:6.1f} {r['noise_nm_rms']:8.3f} "
            f"{u['n_stable']:>4}/{u['n_units']:<3} {u['n_margins_met']:>4}/{u['n_units']:<3} "
            f"{u['gain_margin_db_p05']:7.2f} {u['phase_margin_deg_p05']:7.2f} "
            f"{s['n_limit_cycles']:>4}/{s['n_units']:<3} {r['design_s']:8.2f}"
        )
    result = {
        "workload": {
            "units": args.units,
            "seed": 0,
            "variation": "StageVariation() defaults",
            "steps_um": [5.0, 95.0, 5.0],
        },
        "results": rows,
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    out = write_json(Path(args.out) / "bench_loop_design.json", result, kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
