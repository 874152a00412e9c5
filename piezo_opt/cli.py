"""Command-line interface: ``piezo-opt <command>``.

Commands
--------
simulate
    Track the Table III sine r = 50 − 40 cos(2π f t) µm on the built-in stage with a
    controller and write ``metrics.json`` and figures.
design-pid
    Design the feedback loop for the built-in stage and write its report and Bode plot.
train
    Train the RBF network offline (IPOPT) from recorded CSV runs.
codegen
    Export the online update law and the feedforward as C code for an embedded controller.
identify
    Identify an MPI or Hammerstein model from a recorded CSV (model-based baselines).
reproduce
    Run the paper's studies (Table III, Figs. 3–9) on the built-in stage or any Plant and
    write ``report.md``, ``metrics.json`` and figures.
sweep
    Design studies at scale: ``sweep robustness`` (controllers on N perturbed stages) and
    ``sweep hyper`` (hidden nodes × λ × η), on local processes or a Dask cluster.
characterise
    Measure the built-in stage (stroke, hysteresis, creep, resonance), design its feedback
    loop and tabulate PID-only tracking errors; writes ``characterise.json``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from piezo_opt import trajectories
from piezo_opt.argtypes import frequency_list, positive_float
from piezo_opt.baselines.cli import register_identify
from piezo_opt.characterise import (
    creep_per_decade,
    frequency_response,
    hysteresis_loop,
    resonance_hz,
)
from piezo_opt.closed_loop import simulate
from piezo_opt.codegen import register_codegen
from piezo_opt.feedback import design_for_stage, plot_loop
from piezo_opt.io import save_figure, write_json
from piezo_opt.plotting import plot_tracking
from piezo_opt.progress import task, timestamped
from piezo_opt.stage import PiezoStage
from piezo_opt.sweep_cli import register_sweep
from piezo_opt.training.cli import register_train

__all__ = ["main"]

CONTROLLERS = ("pid",)


def _cmd_simulate(args: argparse.Namespace) -> int:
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
        models = stage.design_models()
        plot_loop(design, list(models.values()), labels=list(models), path=out / "loop.png")
    print(
        f"{args.controller} at {args.freq:g} Hz: e_max = {res.e_max_um:.4g} µm, "
        f"e_rms = {res.e_rms_um:.4g} µm; bandwidth {design.bandwidth_hz:.1f} Hz, "
        f"GM {design.gain_margin_db:.1f} dB, PM {design.phase_margin_deg:.1f} deg; "
        f"{res.n_saturated} saturated samples"
    )
    return 0


def _cmd_design_pid(args: argparse.Namespace) -> int:
    out = Path(args.out)
    stage = PiezoStage()
    with task("designing the feedback loop (python-control)", quiet=args.quiet):
        design = design_for_stage(stage)
    write_json(out / "feedback.json", design.to_dict(), kind="feedback_design")
    models = stage.design_models()
    plot_loop(design, list(models.values()), labels=list(models), path=out / "loop.png")
    print(
        f"bandwidth {design.bandwidth_hz:.1f} Hz, GM {design.gain_margin_db:.1f} dB, "
        f"PM {design.phase_margin_deg:.1f} deg, Ms {design.sensitivity_peak_db:.2f} dB"
    )
    return 0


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


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from piezo_opt.reproduce import load_plant, run_reproduce

    plant = load_plant(args.plant) if args.plant else None
    progress = timestamped(quiet=args.quiet)
    metrics = run_reproduce(
        args.out,
        plant=plant,
        plant_name=args.plant or "built-in PiezoStage",
        freqs_hz=args.freqs,
        seed=args.seed,
        quick=args.quick,
        progress=progress,
    )
    table = metrics["table3"]
    print(f"{'controller':<18}" + "".join(f"{f + ' Hz':>20}" for f in next(iter(table.values()))))
    for name, per in table.items():
        cells = "".join(f"{m['e_max_um']:>9.4f} /{m['e_rms_um']:>8.4f}" for m in per.values())
        print(f"{name:<18}{cells}")
    print(f"(e_max / e_rms in µm) wrote {Path(args.out) / 'report.md'} and metrics.json")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Return the ``piezo-opt`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="piezo-opt",
        description="Model-free RBF feedforward design for piezoelectric stages.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="track a sine on the built-in stage")
    sim.add_argument(
        "--freq", type=positive_float, default=10.0, help="sine frequency in Hz (default 10)"
    )
    sim.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="pid",
        help="controller (default pid: feedback only)",
    )
    sim.add_argument(
        "--periods",
        type=int,
        default=None,
        help="number of periods (default: at least 2 and 0.1 s)",
    )
    sim.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    sim.add_argument("--out", default="results/simulate", help="output folder")
    sim.add_argument("--quiet", action="store_true", help="no progress messages")
    sim.set_defaults(func=_cmd_simulate)

    pid = sub.add_parser("design-pid", help="design the feedback loop of the built-in stage")
    pid.add_argument("--out", default="results/design-pid", help="output folder")
    pid.add_argument("--quiet", action="store_true", help="no progress messages")
    pid.set_defaults(func=_cmd_design_pid)

    cha = sub.add_parser("characterise", help="measure the built-in stage and its PID loop")
    cha.add_argument(
        "--freqs",
        type=frequency_list,
        default=[1.0, 10.0, 50.0, 100.0],
        help="comma-separated frequencies in Hz (default 1,10,50,100)",
    )
    cha.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    cha.add_argument("--out", default="results/characterise", help="output folder")
    cha.add_argument("--quiet", action="store_true", help="no progress messages")
    cha.set_defaults(func=_cmd_characterise)

    register_identify(sub)
    register_train(sub)
    register_codegen(sub)

    rep = sub.add_parser("reproduce", help="run the paper's studies (Table III, Figs. 3-9)")
    rep.add_argument(
        "--quick", action="store_true", help="reduced settings for a smoke run (under a minute)"
    )
    rep.add_argument("--out", default="results/reproduce", help="output folder")
    rep.add_argument(
        "--plant",
        default=None,
        help="a Plant as module:attr (instance, class or zero-argument factory)",
    )
    rep.add_argument(
        "--freqs",
        type=frequency_list,
        default=[1.0, 10.0, 50.0, 100.0],
        help="Table III frequencies in Hz (default 1,10,50,100)",
    )
    rep.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    rep.add_argument("--quiet", action="store_true", help="no progress messages")
    rep.set_defaults(func=_cmd_reproduce)
    register_sweep(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, RuntimeError, OSError, ImportError) as exc:
        print(f"piezo-opt {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
