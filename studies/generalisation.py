"""Generalisation: every controller at run 1 on references the offline network never saw.

A thin script over :func:`piezo_opt.studies.reproduce.generalisation_study`: prepares the study
context of ``piezo-opt reproduce`` (loop, baselines, offline network trained on the Table III
sines) on the built-in stage, runs PID, IFF+FB, OfflineRBFNN+FB and ILC+FB at run 1 and ILC+FB
after ``--runs`` runs on the unseen references of
:func:`~piezo_opt.studies.generalisation.unseen_trajectories` (sines at 3, 30 and 70 Hz, the
half-amplitude sine at three offsets, the 4th-order polynomial profile, raster scans at 10 and
50 Hz lines), prints the table and writes ``generalisation.json`` to ``--out``. Run:
``python studies/generalisation.py [--quick] [--runs 10] [--seed 0] [--out DIR]`` (default
``results/generalisation``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from piezo_opt.io import write_json
from piezo_opt.progress import timestamped
from piezo_opt.studies.generalisation import format_generalisation
from piezo_opt.studies.reproduce import generalisation_study, prepare

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="quick context, three references")
    parser.add_argument("--runs", type=int, default=None, help="ILC runs (default 10; quick 4)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/generalisation")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")
    args = parser.parse_args()
    progress = timestamped(quiet=args.quiet)
    ctx = prepare(seed=args.seed, quick=args.quick, progress=progress)
    metrics = generalisation_study(ctx, n_runs=args.runs, progress=progress).to_dict()
    print(format_generalisation(metrics))
    path = write_json(
        Path(args.out) / "generalisation.json",
        {"seed": args.seed, "quick": args.quick, "training": ctx.training, **metrics},
        kind="generalisation",
    )
    print(f"wrote {path}")
