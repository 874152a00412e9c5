"""Robustness sweep wall time: 1 local worker against N, on the same units, in one run.

Run: ``python benchmarks/bench_sweep.py [--units 40] [--workers 2] [--out benchmarks/results]``.
Prints a table and writes ``bench_sweep.json``. Workload: the robustness study's default
configuration (Table III controllers designed and trained once on the nominal stage, 10
online learning runs per unit at 50 and 100 Hz) on the first ``--units`` drawn stages; the
nominal bundle is built once and shared by both runs, which go through the study's own
sweep (:func:`piezo_opt.studies.robustness.robustness_sweep`). The 1-worker run is the
reference. Checks that both tables are byte-identical. Targets (200 units): ≤ 300 s on 2
workers and a speed-up ≥ 1.8×; with fewer units the 200-unit time is projected linearly
and labelled as a projection. On a shared machine other processes take cores from the
workers: the load average is printed, and before and after the sweeps the speed-up that N
processes get on a fixed CPU-bound task (:func:`machine_speedup`), the ceiling of the
sweep's own speed-up at that time.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from piezo_opt.blas import single_threaded_blas
from piezo_opt.io import write_json
from piezo_opt.studies.robustness import RobustnessConfig, nominal_bundle, robustness_sweep

TARGET_UNITS = 200
TARGET_WALL_S = 300.0
TARGET_SPEEDUP = 1.8


def _spin(n: int) -> float:
    """A fixed CPU-bound task (pure Python arithmetic); returns its own wall time (s)."""
    t0 = time.perf_counter()
    x = 0.0
    for i in range(n):
        x = (x + i * 1e-9) * 0.999999
    return time.perf_counter() - t0


def machine_speedup(workers: int, n: int = 20_000_000) -> dict[str, float]:
    """How much ``workers`` processes gain on this machine now: the ceiling of a sweep.

    Runs the same task once alone and once in each of ``workers`` processes at the same
    time (spawned, started before the timing); ``speedup = workers · t_alone / t_together``
    is ``workers`` on idle cores and less when other processes hold some.
    """
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        list(pool.map(_spin, [1000] * workers))  # start the processes
        alone = pool.submit(_spin, n).result()
        together = max(pool.map(_spin, [n] * workers))
    return {"alone_s": alone, "together_s": together, "speedup": workers * alone / together}


def _run(bundle, config, workers: int, folder: Path) -> tuple[float, bytes, int]:
    """Run the sweep on ``workers`` local workers; return (wall s, CSV bytes, failed cases)."""
    t0 = time.perf_counter()
    result = robustness_sweep(bundle, config, folder / "journal.jsonl", workers=workers)
    wall = time.perf_counter() - t0
    return wall, result.write_csv(folder / "robustness.csv").read_bytes(), result.n_failed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--units", type=int, default=40, help="drawn stages (cases)")
    parser.add_argument("--workers", type=int, default=2, help="workers of the parallel run")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    if args.units < 1 or args.workers < 2:
        parser.error("--units must be >= 1 and --workers >= 2")

    config = RobustnessConfig(n_stages=args.units)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    with single_threaded_blas():
        bundle = nominal_bundle(config)
    bundle_s = time.perf_counter() - t0
    runs = {}
    tables = {}
    ceiling = [machine_speedup(args.workers)]
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, args.workers):
            folder = Path(tmp, f"w{workers}")
            wall, csv, failed = _run(bundle, config, workers, folder)
            runs[workers] = {
                "wall_s": wall,
                "s_per_unit": wall / args.units,
                "failed_cases": failed,
                "load_average_after": os.getloadavg()[0],
            }
            tables[workers] = csv
    ceiling.append(machine_speedup(args.workers))
    ref, par = runs[1], runs[args.workers]
    speedup = ref["wall_s"] / par["wall_s"]
    projected = par["wall_s"] * TARGET_UNITS / args.units
    identical = tables[1] == tables[args.workers]
    measured = args.units == TARGET_UNITS
    result = {
        "workload": {
            "units": args.units,
            "config": config.to_dict(),
            "nominal_bundle_s": bundle_s,
        },
        "runs": {str(k): v for k, v in runs.items()},
        "speedup": speedup,
        "machine_speedup_before_after": ceiling,
        "tables_byte_identical": identical,
        "wall_200_units_s": projected,
        "wall_200_units_measured": measured,
        "load_average_before": load_before,
        "targets": {
            "wall_s_max": TARGET_WALL_S,
            "speedup_min": TARGET_SPEEDUP,
            "wall_met": projected <= TARGET_WALL_S,
            "speedup_met": speedup >= TARGET_SPEEDUP,
        },
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    print(
        f"robustness sweep, {args.units} units (online learning: {config.online_runs} runs at "
        f"{', '.join(f'{f:g}' for f in config.online_freqs_hz)} Hz); nominal bundle "
        f"{bundle_s:.1f} s; load average before {load_before[0]:.2f} on {os.cpu_count()} CPUs"
    )
    print(f"{'workers':>8} {'wall (s)':>10} {'s/unit':>8} {'speed-up':>9} {'load after':>11}")
    for w, row in runs.items():
        print(
            f"{w:>8} {row['wall_s']:>10.1f} {row['s_per_unit']:>8.2f} "
            f"{ref['wall_s'] / row['wall_s']:>8.2f}x {row['load_average_after']:>11.2f}"
        )
    print(
        f"machine speed-up of {args.workers} processes on a fixed CPU task (the ceiling), "
        f"before / after the sweeps: {ceiling[0]['speedup']:.2f}x / {ceiling[1]['speedup']:.2f}x"
    )
    t = result["targets"]
    label = "measured" if measured else "projected from this run"
    print(
        f"{TARGET_UNITS} units on {args.workers} workers: {projected:.0f} s ({label}; target "
        f"<= {TARGET_WALL_S:.0f} s: {'met' if t['wall_met'] else 'NOT met'}); speed-up "
        f"{speedup:.2f}x (target >= {TARGET_SPEEDUP}x: "
        f"{'met' if t['speedup_met'] else 'NOT met'}); tables byte-identical: {identical}"
    )
    out = write_json(Path(args.out) / "bench_sweep.json", result, kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
