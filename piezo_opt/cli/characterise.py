"""``piezo-opt characterise``: measure the built-in stage and its PID loop."""

from __future__ import annotations

import argparse
from pathlib import Path

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.control.identification import frequency_response, resonance_hz
from piezo_opt.io import write_json
from piezo_opt.plant.characterise import creep_per_decade, hysteresis_loop
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.progress import task
from piezo_opt.signals import trajectories


def _cmd_characterise(args: argparse.Namespace) -> int:
    out = Path(args.out)
    stage = PiezoStage(seed=args.seed)
    report: dict = {"seed": args.seed}
    with task("quasi-static stroke (0.1 Hz, 1 Hz)", quiet=args.quiet):
        report["stroke_um"] = {
            f"{f:g}": hysteresis_loop(stage, f, n_periods=2).stroke_um for f in (0.1, 1.0)
        }
    with task("hysteresis loop width", quiet=args.quiet):
        report["loop_width_percent"] = {
            f"{f:g}": 100.0 * hysteresis_loop(stage, f).loop_width for f in args.freqs
        }
    with task("creep and small-signal resonance", quiet=args.quiet):
        report["creep_percent_per_decade"] = 100.0 * creep_per_decade(stage)
        f_hz, resp = frequency_response(stage, f_min_hz=500.0, f_max_hz=4000.0)
        report["resonance_hz"] = resonance_hz(f_hz, resp)
    with task("designing the feedback loop (python-control)", quiet=args.quiet):
        design = design_for_stage(stage)
    report["feedback"] = design.to_dict()
    pid_only = {}
    with task(f"PID-only tracking at {len(args.freqs)} frequencies", quiet=args.quiet):
        for f in args.freqs:
            res = simulate(
                stage, trajectories.sine(f, fs_hz=stage.fs), feedback=design.controller()
            )
            pid_only[f"{f:g}"] = {
                "e_max_um": res.e_max_um,
                "e_rms_um": res.e_rms_um,
                "n_saturated": res.n_saturated,
            }
    report["pid_only"] = pid_only
    write_json(out / "characterise.json", report, kind="stage_characterisation")
    print(
        f"stroke: {report['stroke_um']['0.1']:.2f} µm at 0.1 Hz, "
        f"{report['stroke_um']['1']:.2f} µm at 1 Hz"
    )
    print(
        "loop width: "
        + ", ".join(f"{w:.1f} % at {f} Hz" for f, w in report["loop_width_percent"].items())
    )
    print(
        f"creep: {report['creep_percent_per_decade']:.2f} % per decade (0.1 s to 10 s); "
        f"resonance {report['resonance_hz']:.0f} Hz"
    )
    print(
        f"PID ({design.structure}): "
        f"bandwidth {design.bandwidth_hz:.1f} Hz, GM {design.gain_margin_db:.2f} dB, "
        f"PM {design.phase_margin_deg:.1f} deg, Ms {design.sensitivity_peak_db:.2f} dB "
        f"(worst over the model set: GM {design.worst_gain_margin_db:.2f} dB, "
        f"PM {design.worst_phase_margin_deg:.1f} deg, Ms {design.worst_sensitivity_peak_db:.2f} dB)"
    )
    print(f"{'freq (Hz)':>10} {'e_max (µm)':>12} {'e_rms (µm)':>12}")
    for f, m in pid_only.items():
        print(f"{f:>10} {m['e_max_um']:>12.4g} {m['e_rms_um']:>12.4g}")
    print(f"wrote {out / 'characterise.json'}")
    return 0
