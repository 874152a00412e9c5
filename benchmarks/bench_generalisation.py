"""Generalisation: the offline feedforwards at run 1 on references absent from their training.

Run: ``python benchmarks/bench_generalisation.py [--runs 10] [--out benchmarks/results]``.
Prints the two tables and the targets met / NOT met, writes ``bench_generalisation.json``.

Workload: the built-in stage at seed 0 with the loop, baselines and offline network of
``piezo-opt reproduce`` (:func:`piezo_opt.studies.reproduce.prepare`, full settings: trained
on the Table III sines at 1, 10, 50 and 100 Hz). On each reference of
:func:`~piezo_opt.studies.generalisation.unseen_trajectories` (sines at 3, 30 and 70 Hz over
10–90 µm, scored over their supercycles of 3, 3 and 7 periods; the 50 Hz sine at half the
amplitude over 10–50, 30–70 and 50–90 µm; the 4th-order polynomial of period 0.02 s; raster
scans at 10 and 50 Hz lines, scored on the central 80 % of each line) PID, IFF+FB,
OfflineRBFNN+FB and OfflineMemoryFF+FB (the memory feedforward) run once, ILC+FB at run 1 is
the PID, and ILC+FB after ``--runs`` runs on the reference shows what learning on it reaches.
e_rms over the last period (µm). The memory feedforward's basis was chosen while looking at
that set, so a second set, :func:`~piezo_opt.studies.generalisation.check_trajectories`
(sines at 5, 20, 80 Hz; the 20 Hz sine at ×0.75 amplitude, offsets −25/0/+25 %; the 10 Hz sine
at ×0.25; the polynomial of period 0.05 s; a raster at 25 Hz lines), fixed before anything was
measured on it, is the honest check.

Targets: on every unseen reference the offline feedforward's e_rms ≤ IFF+FB's and ≤ 0.5 × PID's.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from piezo_opt.io import write_json
from piezo_opt.studies.generalisation import format_generalisation
from piezo_opt.studies.reproduce import generalisation_study, prepare


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="ILC runs (default 10)")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    t0 = time.perf_counter()
    ctx = prepare(seed=0)
    t_prepare = time.perf_counter() - t0
    metrics = generalisation_study(ctx, n_runs=args.runs).to_dict()
    check = generalisation_study(ctx, n_runs=args.runs, check=True).to_dict()
    wall = time.perf_counter() - t0
    print("Generalisation, e_rms (µm), built-in stage, seed 0")
    print(format_generalisation(metrics))
    print("\nCheck set (fixed before anything was measured on it), e_rms (µm)")
    print(format_generalisation(check))
    print(f"network: {ctx.network.fit_report_.summary()}")
    mem = ctx.training.get("memory_network") or {}
    if mem:
        print(
            f"memory feedforward: {mem['n_tail_coefficients']} tail coefficients, residual "
            f"network J = {mem['n_hidden']} (chosen by held-out closed-loop error)"
        )
    print(f"wall time {wall:.1f} s (prepare {t_prepare:.1f} s)")
    out = Path(args.out)
    write_json(
        out / "bench_generalisation.json",
        {
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "training": ctx.training,
            **metrics,
            "check": check,
            "wall_time_s": wall,
            "prepare_s": t_prepare,
        },
        kind="bench_generalisation",
    )
    print(f"wrote {out / 'bench_generalisation.json'}")


if __name__ == "__main__":
    main()
