"""Learning that converges: Table III after 10 runs, the 100 Hz curve, shifted modes, Fig. 9.

Run: ``python benchmarks/bench_learning.py [--runs 10] [--out benchmarks/results]``.
Prints tables and writes ``bench_learning.json``.

Workload: the built-in stage at seed 0 with its default loop and the offline network of
``piezo-opt reproduce`` (:func:`piezo_opt.studies.reproduce.prepare`, full settings). At each
Table III frequency (the sine of :func:`~piezo_opt.signals.trajectories.sine`, whole periods
covering 0.1 s) every learner runs ``--runs`` runs and the table gives the run after them:
ILC+FB (:class:`~piezo_opt.learning.ilc.PeriodicILC`), OnlineRBFNN+FB with the filtered target
from the memory feedforward's tail (as in ``reproduce``) and with the paper's target
(Algorithm 2), beside PID, IFF+FB, OfflineRBFNN+FB and OfflineMemoryFF+FB (the memory
feedforward, docs/design.md §9). Then the 100 Hz curves (5 periods) on the nominal stage and
on stages whose mode is 10 % below and above the nominal, with the learning filter identified
on each stage (the default: ``identified_loop_models``) and, to show why it is per unit, with
the filter identified on the nominal stage; and the unknown trajectory (4th-order polynomial,
period 0.02 s). Targets of issue "learning that converges": Online ≤ IFF+FB at every
frequency; 100 Hz ≤ 0.20 µm within 10 runs, each run ≤ 1.02 × the previous (stretch
0.10 µm, also at ±10 %); unknown trajectory ≤ 0.5 µm; the offline network (refined data,
capacity by cross-validation) ≤ IFF+FB at 1, 10 and 50 Hz, with the paper's 4-15-1 on the
same data as its own row; and the memory feedforward ≤ IFF+FB at every frequency.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.io import write_json
from piezo_opt.learning.ilc import PeriodicILC, filter_for_trajectory, identified_loop_models
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories
from piezo_opt.studies.reproduce import (
    MEMORY_ROW,
    PAPER_NETWORK_ROW,
    learning_filter,
    online_learning,
    prepare,
)


def _table3(ctx, runs: int) -> dict:
    """e_rms (µm) per controller and frequency after ``runs`` learning runs."""
    out: dict[str, dict[str, float]] = {}
    for f in TABLE3_FREQS_HZ:
        traj = trajectories.sine(f, fs_hz=ctx.plant.fs)
        filt, rep = learning_filter(ctx, traj)
        row = {
            "PID": simulate(ctx.plant, traj, None, ctx.pid(), seed=0).e_rms_um,
            "IFF+FB": simulate(
                ctx.plant, traj, ctx.baselines.iff_fb.feedforward(traj), ctx.pid(), seed=0
            ).e_rms_um,
            "OfflineRBFNN+FB": simulate(ctx.plant, traj, ctx.network, ctx.pid(), seed=0).e_rms_um,
            PAPER_NETWORK_ROW: simulate(
                ctx.plant, traj, ctx.paper_network, ctx.pid(), seed=0
            ).e_rms_um,
            MEMORY_ROW: simulate(ctx.plant, traj, ctx.memory_network, ctx.pid(), seed=0).e_rms_um,
        }
        ilc = PeriodicILC(runs, learning_filter=filt)
        ilc.run(ctx.plant, traj, ctx.pid(), seed=0)
        row["ILC+FB"] = simulate(ctx.plant, traj, ilc.feedforward_, ctx.pid(), seed=0).e_rms_um
        for name, target in (("OnlineRBFNN+FB", "filtered"), ("Online, paper target", "paper")):
            _, learner = online_learning(
                ctx, traj, n_runs=runs, target=target, learning_filter=filt
            )
            res = simulate(ctx.plant, traj, learner.feedforward_, ctx.pid(), seed=0)
            row[name] = res.e_rms_um
        row["gamma"], row["q_cutoff_hz"] = filt.gamma, filt.q_cutoff_hz
        row["max_contraction"] = rep["max_contraction"]
        out[f"{f:g}"] = row
    return out


def _curves_100hz(ctx, runs: int) -> dict:
    """100 Hz learning curves (5 periods) on the nominal stage and with the mode ±10 %."""
    sine = trajectories.sine(100.0, n_periods=5, fs_hz=ctx.plant.fs)
    filt, _ = learning_filter(ctx, sine)
    out = {}
    for label, scale in (("nominal", 1.0), ("mode -10 %", 0.9), ("mode +10 %", 1.1)):
        params = dataclasses.replace(
            ctx.plant.params, mode_freq_hz=ctx.plant.params.mode_freq_hz * scale
        )
        stage = PiezoStage(params=params, seed=0)
        own, _ = filter_for_trajectory(sine, identified_loop_models(stage, seed=0), ctx.pid())
        shifted = dataclasses.replace(ctx, plant=stage)
        curves = {}
        for name, f in (("own filter", own), ("nominal filter", filt)):
            ilc = PeriodicILC(runs, learning_filter=f)
            curves[f"ILC+FB, {name}"] = ilc.run(stage, sine, ctx.pid(), seed=0).e_rms_um
            if name == "own filter":
                curve, _ = online_learning(shifted, sine, n_runs=runs, learning_filter=f)
                curves[f"OnlineRBFNN+FB, {name}"] = curve.e_rms_um
        out[label] = {k: [float(v) for v in c] for k, c in curves.items()}
    return out


def _unknown(ctx, runs: int, trigger_um: float) -> dict:
    poly = trajectories.polynomial(period_s=0.02, n_periods=5, fs_hz=ctx.plant.fs)
    curve, _ = online_learning(ctx, poly, n_runs=runs, trigger_um=trigger_um)
    ilc = PeriodicILC(runs, loop_models=ctx.models)
    return {
        "trigger_um": trigger_um,
        "OnlineRBFNN+FB": [float(v) for v in curve.e_rms_um],
        "ILC+FB": [float(v) for v in ilc.run(ctx.plant, poly, ctx.pid(), seed=0).e_rms_um],
    }


def _max_ratio(curve: list[float]) -> float:
    e = np.asarray(curve)
    return float(np.max(e[1:] / e[:-1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="learning runs (default 10)")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    t0 = time.perf_counter()
    ctx = prepare(seed=0)
    prepare_s = time.perf_counter() - t0
    table = _table3(ctx, args.runs)
    curves = _curves_100hz(ctx, args.runs)
    unknown = _unknown(ctx, args.runs, 2.0 * table["100"]["OnlineRBFNN+FB"])
    wall = time.perf_counter() - t0

    names = [
        "PID",
        "IFF+FB",
        "OfflineRBFNN+FB",
        PAPER_NETWORK_ROW,
        MEMORY_ROW,
        "ILC+FB",
        "OnlineRBFNN+FB",
        "Online, paper target",
    ]
    print(f"Table III e_rms (µm) after {args.runs} runs (built-in stage, seed 0)")
    print(f"{'f (Hz)':>7} " + " ".join(f"{n:>20}" for n in names) + f" {'γ':>5} {'Q (Hz)':>7}")
    for f, row in table.items():
        cells = " ".join(f"{row[n]:>20.4g}" for n in names)
        print(f"{f:>7} {cells} {row['gamma']:>5g} {row['q_cutoff_hz']:>7.0f}")
    print("\n100 Hz e_rms (µm) per run; max ratio run/previous")
    for label, per in curves.items():
        for name, c in per.items():
            vals = " ".join(f"{v:.3g}" for v in c)
            print(f"{label:>11} {name:>30}: {vals}   max ratio {_max_ratio(c):.3f}")
    print(f"\nunknown trajectory (trigger {unknown['trigger_um']:.3g} µm)")
    for name in ("OnlineRBFNN+FB", "ILC+FB"):
        print(f"{name:>15}: " + " ".join(f"{v:.3g}" for v in unknown[name]))
    offline_le_iff = {
        f: table[f]["OfflineRBFNN+FB"] <= table[f]["IFF+FB"] for f in ("1", "10", "50")
    }
    print(
        f"\noffline network: {ctx.network.n_hidden} nodes, {ctx.network.compress} scaling "
        f"(chosen by cross-validation); memory feedforward: residual J = "
        f"{ctx.memory_network.n_hidden} (online learning starts from its tail); "
        f"prepare {prepare_s:.1f} s"
    )
    online_le_iff = all(r["OnlineRBFNN+FB"] <= r["IFF+FB"] for r in table.values())
    nominal = curves["nominal"]["OnlineRBFNN+FB, own filter"]
    targets = {
        "offline_le_iff_fb_1_10_50hz": all(offline_le_iff.values()),
        "memory_le_iff_fb_all_freqs": all(r[MEMORY_ROW] <= r["IFF+FB"] for r in table.values()),
        "online_le_iff_fb_all_freqs": online_le_iff,
        "online_100hz_le_0p20_um": min(nominal) <= 0.20,
        "online_100hz_monotone_1p02": _max_ratio(nominal) <= 1.02,
        "online_100hz_shifted_le_0p20_um": all(
            min(curves[k]["OnlineRBFNN+FB, own filter"]) <= 0.20
            for k in ("mode -10 %", "mode +10 %")
        ),
        "unknown_trajectory_le_0p5_um": unknown["OnlineRBFNN+FB"][-1] <= 0.5,
    }
    print("\ntargets: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in targets.items()))
    print(f"wall time {wall:.1f} s")
    out = Path(args.out)
    write_json(
        out / "bench_learning.json",
        {
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "runs": args.runs,
            "table3_e_rms_um": table,
            "curves_100hz_e_rms_um": curves,
            "unknown_trajectory_e_rms_um": unknown,
            "targets": targets,
            "offline_network": {
                "n_hidden": ctx.network.n_hidden,
                "compress": ctx.network.compress,
                "capacity": ctx.training["capacity"],
            },
            "memory_network": ctx.training["memory_network"],
            "prepare_wall_time_s": prepare_s,
            "wall_time_s": wall,
        },
        kind="bench_learning",
    )
    print(f"wrote {out / 'bench_learning.json'}")


if __name__ == "__main__":
    main()
