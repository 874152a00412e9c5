"""``piezo-opt reproduce``: the paper's studies (Table III, Figs. 3–9)."""

from __future__ import annotations

import argparse
from pathlib import Path

from piezo_opt.progress import timestamped


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from piezo_opt.studies.reproduce import load_plant, run_reproduce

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
