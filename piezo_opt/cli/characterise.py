"""``piezo-opt characterise``: measure the built-in stage and its PID loop."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from piezo_opt.cli.argtypes import frequency_list
from piezo_opt.io import write_json
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.studies.characterise import characterise_stage

__all__ = [
    "register",
]


def _run(args: argparse.Namespace) -> int:
    """Characterise the stage, write ``characterise.json`` and print a summary."""
    out = Path(args.out)
    result = characterise_stage(args.freqs, seed=args.seed, quiet=args.quiet)
    write_json(out / "characterise.json", result.to_dict(), kind="stage_characterisation")
    design = result.design
    print(
        f"stroke: {result.stroke_um['0.1']:.2f} µm at 0.1 Hz, "
        f"{result.stroke_um['1']:.2f} µm at 1 Hz"
    )
    print(
        "loop width: "
        + ", ".join(f"{w:.1f} % at {f} Hz" for f, w in result.loop_width_percent.items())
    )
    print(
        f"creep: {result.creep_percent_per_decade:.2f} % per decade (0.1 s to 10 s); "
        f"resonance {result.resonance_hz:.0f} Hz"
    )
    print(
        f"PID ({design.structure}): "
        f"bandwidth {design.bandwidth_hz:.1f} Hz, GM {design.gain_margin_db:.2f} dB, "
        f"PM {design.phase_margin_deg:.1f} deg, Ms {design.sensitivity_peak_db:.2f} dB "
        f"(worst over the model set: GM {design.worst_gain_margin_db:.2f} dB, "
        f"PM {design.worst_phase_margin_deg:.1f} deg, Ms {design.worst_sensitivity_peak_db:.2f} dB)"
    )
    print(f"{'freq (Hz)':>10} {'e_max (µm)':>12} {'e_rms (µm)':>12}")
    for f, m in result.pid_only.items():
        print(f"{f:>10} {m['e_max_um']:>12.4g} {m['e_rms_um']:>12.4g}")
    print(f"wrote {out / 'characterise.json'}")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``characterise`` subcommand to ``parser.add_subparsers()`` and return its parser."""
    p = subparsers.add_parser("characterise", help="measure the built-in stage and its PID loop")
    p.add_argument(
        "--freqs",
        type=frequency_list,
        default=list(TABLE3_FREQS_HZ),
        help="comma-separated frequencies in Hz (default 1,10,50,100)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--out", default="results/characterise", help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=_run)
    return p
