"""Closed-loop simulation speed: compiled mapaccum path vs. Python step loop.

Run: ``python benchmarks/bench_simulation.py [--repeat 7] [--out benchmarks/results]``.
Prints a table and writes ``bench_simulation.json``. Workload: 1 s at 20 kHz tracking the
100 Hz Table III sine with the designed PI + notch loop on the built-in stage.
Targets (issue 2): compiled ≥ 1,000,000 samples/s on one core and ≥ 100× the step path.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.io import write_json
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories


def _time(fn, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()

    stage = PiezoStage(seed=0)
    traj = trajectories.sine(100.0, duration_s=1.0, fs_hz=stage.fs)
    pid = design_for_stage(stage).controller()
    n = traj.n_samples
    t0 = time.perf_counter()
    simulate(stage, traj, feedback=pid)  # build + compile (cached on disk afterwards)
    build_s = time.perf_counter() - t0
    rows = {}
    for path, repeat in (("compiled", args.repeat), ("step", max(2, args.repeat // 3))):
        times = _time(lambda p=path: simulate(stage, traj, feedback=pid, path=p), repeat)
        best = min(times)
        rows[path] = {
            "best_s": best,
            "median_s": statistics.median(times),
            "samples_per_s": n / best,
            "ns_per_sample": 1e9 * best / n,
            "repeats": repeat,
        }
    ratio = rows["compiled"]["samples_per_s"] / rows["step"]["samples_per_s"]
    result = {
        "workload": {"samples": n, "fs_hz": stage.fs, "freq_hz": 100.0, "controller": "PID"},
        "first_call_build_s": build_s,
        "paths": rows,
        "speedup_compiled_over_step": ratio,
        "targets": {
            "compiled_samples_per_s_min": 1e6,
            "speedup_min": 100.0,
            "compiled_met": rows["compiled"]["samples_per_s"] >= 1e6,
            "speedup_met": ratio >= 100.0,
        },
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    print(f"closed loop, {n} samples (1 s at 20 kHz, 100 Hz sine, PI + notch)")
    print(f"{'path':<10} {'best (ms)':>10} {'median (ms)':>12} {'samples/s':>12} {'ns/sample':>10}")
    for path, row in rows.items():
        print(
            f"{path:<10} {1e3 * row['best_s']:>10.2f} {1e3 * row['median_s']:>12.2f} "
            f"{row['samples_per_s']:>12.3g} {row['ns_per_sample']:>10.0f}"
        )
    t = result["targets"]
    print(
        f"speed-up compiled/step: {ratio:.1f}x (target >= 100x: "
        f"{'met' if t['speedup_met'] else 'NOT met'}); compiled >= 1e6 samples/s: "
        f"{'met' if t['compiled_met'] else 'NOT met'}; first call incl. build {build_s:.2f} s"
    )
    out = write_json(Path(args.out) / "bench_simulation.json", result, kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
