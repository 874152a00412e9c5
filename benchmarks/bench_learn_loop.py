"""``piezo-opt learn`` in the record → learn → play loop against the in-process learner.

Run: ``python benchmarks/bench_learn_loop.py [--runs 10] [--freqs 10,100] [--out DIR]``
(default ``benchmarks/results``). Prints e_rms per run of both and writes ``bench_learn_loop.json``.

Workload: the built-in stage at seed 0 with its designed loop, ``piezo-opt learn
--write-loop`` for the loop file (the identified models the in-process learner designs its
filter over by default, and the designed controller). At each frequency the Table III sine
(:func:`~piezo_opt.signals.trajectories.sine`, whole periods covering 0.1 s) is tracked
``--runs`` times: run 1 with feedback only; after each run the run is written as a recorded
CSV (measured y), ``piezo-opt learn`` (through :func:`piezo_opt.cli.main`, in-process) writes
the next network and feedforward table, and the next run plays the table
(:func:`~piezo_opt.learning.recorded.record_learn_play`). Beside it the in-process
:class:`~piezo_opt.learning.learner.RunToRunLearner` (target 'filtered', the same loop models,
the same defaults) runs the same number of runs. e_rms is the true position error over the
last period (µm). Target of the issue: the loop within 10 % of the in-process learner's
error after the same runs.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from piezo_opt.cli import main as cli_main
from piezo_opt.control.design import design_for_stage
from piezo_opt.io import write_json
from piezo_opt.learning import RunToRunLearner
from piezo_opt.learning.loop_file import LearningLoop
from piezo_opt.learning.recorded import record_learn_play
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories


def _freqs(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="runs per frequency (default 10)")
    parser.add_argument("--freqs", type=_freqs, default=[10.0, 100.0], help="Hz (default 10,100)")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    t0 = time.perf_counter()
    stage = PiezoStage(seed=0)
    design = design_for_stage(stage)
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        loop_file = work / "loop.json"
        if cli_main(["learn", "--write-loop", str(loop_file)]) != 0:
            raise SystemExit("piezo-opt learn --write-loop failed")
        loop = LearningLoop.load(loop_file)
        step_times: list[float] = []

        def learn(run: Path, model: Path | None, out: Path, table: Path) -> None:
            argv = ["learn", "--run", str(run), "--loop", str(loop_file), "--out", str(out)]
            argv += ["--table", str(table)] + ([] if model is None else ["--model", str(model)])
            t = time.perf_counter()
            if cli_main(argv) != 0:
                raise SystemExit(f"piezo-opt learn failed on {run}")
            step_times.append(time.perf_counter() - t)

        for f in args.freqs:
            traj = trajectories.sine(f, fs_hz=stage.fs)
            step_times.clear()
            runs = record_learn_play(
                stage, traj, design.controller(), learn, work / f"{f:g}Hz", n_runs=args.runs, seed=0
            )
            cli = [r.e_rms_um for r in runs]
            learner = RunToRunLearner(
                n_runs=args.runs,
                seed=0,
                loop_models=list(loop.plant_models),
                fresh_noise=False,  # the recorded runs reuse seed 0
            )
            curve = learner.run(stage, traj, design.controller(), seed=0)
            ref = curve.e_rms_um.tolist()
            results[f"{f:g}"] = {
                "n_periods": round(traj.duration_s / traj.period_s),
                "cli_loop_e_rms_um": cli,
                "in_process_e_rms_um": ref,
                "in_process_stop_reason": curve.stop_reason,
                "ratio_last": cli[-1] / ref[-1],
                "cli_step_wall_s_median": float(np.median(step_times)),
            }
    wall = time.perf_counter() - t0

    print("e_rms (µm) per run: piezo-opt learn loop vs in-process RunToRunLearner (seed 0)")
    for f, row in results.items():
        print(f"\n{f} Hz ({row['n_periods']} periods per run)")
        print(f"{'run':>4} {'CLI loop':>10} {'in-process':>11} {'ratio':>7}")
        pairs = zip(row["cli_loop_e_rms_um"], row["in_process_e_rms_um"], strict=True)
        for k, (a, b) in enumerate(pairs, start=1):
            print(f"{k:>4} {a:>10.4g} {b:>11.4g} {a / b:>7.4f}")
        print(f"median CLI step {row['cli_step_wall_s_median']:.2f} s")
    targets = {
        "within_10pct_after_same_runs": all(r["ratio_last"] <= 1.1 for r in results.values())
    }
    print("\ntargets: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in targets.items()))
    print(f"wall time {wall:.1f} s")
    out = Path(args.out)
    write_json(
        out / "bench_learn_loop.json",
        {
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "runs": args.runs,
            "by_frequency_hz": results,
            "targets": targets,
            "wall_time_s": wall,
        },
        kind="bench_learn_loop",
    )
    print(f"wrote {out / 'bench_learn_loop.json'}")


if __name__ == "__main__":
    main()
