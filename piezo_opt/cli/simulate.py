"""``piezo-opt simulate``: PID-only tracking of a Table III sine on the built-in stage."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from piezo_opt.cli.argtypes import positive_float
from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage, stage_model_set
from piezo_opt.io import save_figure, write_json
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.loop import plot_loop
from piezo_opt.plotting.tracking import plot_tracking
from piezo_opt.progress import task
from piezo_opt.signals import trajectories

__all__ = [
    "CONTROLLERS",
    "register",
]

#: Controllers ``--controller`` accepts.
CONTROLLERS = ("pid",)


def _run(args: argparse.Namespace) -> int:
    """Design the loop, track the sine, write metrics and figures and print a summary."""
    out = Path(args.out)
    stage = PiezoStage(seed=args.seed)
    traj = trajectories.sine(args.freq, n_periods=args.periods, fs_hz=stage.fs)
    with task("designing the feedback loop (python-control)", quiet=args.quiet):
        design = design_for_stage(stage)
    with task(f"simulating {traj.duration_s:.3g} s at {args.freq:g} Hz", quiet=args.quiet):
        res = simulate(stage, traj, feedback=design.controller(), seed=args.seed)
    metrics = {
        "controller": args.controller,
        "freq_hz": args.freq,
        "e_max_um": res.e_max_um,
        "e_rms_um": res.e_rms_um,
        "e_max_measured_um": res.e_max_measured_um,
        "e_rms_measured_um": res.e_rms_measured_um,
        "bandwidth_hz": design.bandwidth_hz,
        "gain_margin_db": design.gain_margin_db,
        "phase_margin_deg": design.phase_margin_deg,
        "sensitivity_peak_db": design.sensitivity_peak_db,
        "n_saturated": res.n_saturated,
        "seed": args.seed,
        "feedback": design.to_dict(),
    }
    with task(f"writing {out}", quiet=args.quiet):
        write_json(out / "metrics.json", metrics, kind="simulate_metrics")
        fig = plot_tracking(
            [("PID", res)], title=f"PID only, r = 50 − 40 cos(2π·{args.freq:g} Hz·t) µm"
        )
        save_figure(fig, out / "tracking.png")
        models = stage_model_set(stage)
        plot_loop(design, list(models.values()), labels=list(models), path=out / "loop.png")
    print(
        f"{args.controller} at {args.freq:g} Hz: e_max = {res.e_max_um:.4g} µm, "
        f"e_rms = {res.e_rms_um:.4g} µm; bandwidth {design.bandwidth_hz:.1f} Hz, "
        f"GM {design.gain_margin_db:.1f} dB, PM {design.phase_margin_deg:.1f} deg; "
        f"{res.n_saturated} saturated samples"
    )
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``simulate`` subcommand to ``parser.add_subparsers()`` and return its parser."""
    p = subparsers.add_parser("simulate", help="track a sine on the built-in stage")
    p.add_argument(
        "--freq", type=positive_float, default=10.0, help="sine frequency in Hz (default 10)"
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="pid",
        help="controller (default pid: feedback only)",
    )
    p.add_argument(
        "--periods",
        type=int,
        default=None,
        help="number of periods (default: at least 2 and 0.1 s)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--out", default="results/simulate", help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=_run)
    return p
