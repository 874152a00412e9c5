"""Capacity of the offline network: the cross-validation curve over node count and scaling.

Run: ``python benchmarks/bench_capacity.py [--features reference|output|both]
[--samples 500] [--max-iter 100] [--closed-loop] [--out benchmarks/results]``.
Prints the curve and writes ``bench_capacity.json``.

Workload: the built-in stage at seed 0 with its default loop and the learning filter
identified on it. The training data are those of ``piezo-opt reproduce``
(:func:`~piezo_opt.learning.refined.refined_training_data`: 10 filtered-learning runs on
each Table III sine, whole periods covering 0.1 s, then the converged feedforward against
the features). Each fold of the cross-validation holds out one frequency
(:func:`~piezo_opt.training.selection.select_capacity`) on an even spread of ``--samples``
samples per frequency, ``--max-iter`` IPOPT iterations per fit, over 7, 10, 15, 20, 30, 45
and 60 nodes and the asinh and linear scalings: the validation SSE per sample (V²) per
held-out frequency, the choice on every fold and on the interior folds only (the frequencies
whose features lie inside the others' range, :func:`~piezo_opt.training.folds.interior_groups`:
the rule of ``reproduce``). Then, for the best candidate of each scaling and for the paper's
4-15-1, the networks of the folds are run once with the PID on the frequency they did not
see (e_rms, µm). With ``--closed-loop`` every asinh candidate is also fitted to the full data
(2,000 samples per frequency, 150 iterations, as ``reproduce``) and run on the four Table III
sines (e_rms, µm), beside IFF+FB.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from piezo_opt.baselines.identification import identify_baselines
from piezo_opt.closed_loop import simulate
from piezo_opt.control.loop_design import design_for_plant
from piezo_opt.io import write_json
from piezo_opt.learning.ilc import identified_loop_models
from piezo_opt.learning.refined import held_out_tracking, refined_training_data
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.studies.reproduce import reference_sine
from piezo_opt.training.folds import interior_groups
from piezo_opt.training.selection import CAPACITY_CANDIDATES, select_capacity


def _curve(plant, pid, trajs, data, names, args) -> dict:
    """CV curve, the choice and the held-out closed-loop errors on one feature source."""
    cv = data.per_group(args.samples)
    t0 = time.perf_counter()
    cap = select_capacity(
        cv.X,
        cv.U,
        groups=[names[g] for g in cv.groups],
        candidates=CAPACITY_CANDIDATES,
        compressions=("asinh", "linear"),
        max_iter=args.max_iter,
    )
    cv_s = time.perf_counter() - t0
    held = [str(h) for h in cap.selections[0].held_out_groups]
    print(f"\n{data.features} features: validation SSE per sample (V²), one frequency held out")
    print(f"{'J':>4} {'scaling':>8} {'mean':>9} " + " ".join(f"{h + ' Hz':>9}" for h in held))
    for row in cap.curve():
        folds = row["fold_val_sse_per_sample_v2"]
        cells = " ".join(f"{folds[h]:>9.4g}" for h in held)
        mean = row["val_sse_per_sample_mean_v2"]
        print(f"{row['n_hidden']:>4} {row['compress']:>8} {mean:>9.4g} {cells}")
    print(f"chosen on every fold: {cap.best_n_hidden} nodes, {cap.best_compress}; CV {cv_s:.1f} s")
    interior = [str(g) for g in interior_groups(data.X, [names[g] for g in data.groups])]
    means = {
        (row["n_hidden"], row["compress"]): sum(
            row["fold_val_sse_per_sample_v2"][h] for h in interior
        )
        / len(interior)
        for row in cap.curve()
    }
    inner = min(means, key=lambda k: (means[k], k[0]))
    print(
        f"chosen on the interior folds ({', '.join(interior)} Hz, as reproduce): "
        f"{inner[0]} nodes, {inner[1]} (mean {means[inner]:.4g} V²)"
    )
    checks = {
        f"{cap.best_n_hidden}, {cap.best_compress}": (cap.best_n_hidden, cap.best_compress),
        f"{inner[0]}, {inner[1]}": inner,
    }
    for sel in cap.selections:
        checks[f"{sel.best_n_hidden}, {sel.compress}"] = (sel.best_n_hidden, sel.compress)
    checks["15, asinh (paper)"] = (15, "asinh")
    confirm = {}
    print("run 1 with the PID on the held-out frequency, e_rms (µm)")
    for label, (j, comp) in checks.items():
        e = held_out_tracking(
            plant, cv, trajs, pid, n_hidden=j, compress=comp, max_iter=args.max_iter
        )
        confirm[label] = dict(zip(names, e, strict=True))
        print(f"{label:>20}: " + " ".join(f"{v:.4g} ({f} Hz)" for f, v in confirm[label].items()))
    return {
        "capacity": cap.to_dict(),
        "interior_folds": interior,
        "chosen_on_interior_folds": {"n_hidden": inner[0], "compress": inner[1]},
        "cv_wall_time_s": cv_s,
        "held_out_e_rms_um": confirm,
    }


def _closed_loop(plant, pid, trajs, data, names, baselines) -> dict:
    """Table III e_rms (µm) of every asinh candidate fitted to the full data."""
    out = {
        "IFF+FB": {
            f: simulate(plant, t, baselines.iff_fb.feedforward(t), pid, seed=0).e_rms_um
            for f, t in zip(names, trajs, strict=True)
        }
    }
    print(f"\n{data.features} features, full data: Table III e_rms (µm)")
    print(f"{'':>10} " + " ".join(f"{f + ' Hz':>9}" for f in names) + f" {'fit (s)':>8}")
    print(f"{'IFF+FB':>10} " + " ".join(f"{v:>9.4g}" for v in out["IFF+FB"].values()))
    for j in CAPACITY_CANDIDATES:
        net = RBFNetwork(j, max_iter=150).fit(data.X, data.U)
        row = {
            f: simulate(plant, t, net, pid, seed=0).e_rms_um
            for f, t in zip(names, trajs, strict=True)
        }
        out[f"J={j}"] = {**row, "fit_s": net.fit_report_.wall_time_s}
        cells = " ".join(f"{v:>9.4g}" for v in row.values())
        print(f"{'J=' + str(j):>10} {cells} {net.fit_report_.wall_time_s:>8.1f}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", choices=("reference", "output", "both"), default="reference")
    parser.add_argument("--samples", type=int, default=500, help="CV samples per frequency")
    parser.add_argument("--max-iter", type=int, default=100, help="IPOPT iterations per CV fit")
    parser.add_argument("--closed-loop", action="store_true", help="Table III of each size")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    t0 = time.perf_counter()
    plant = PiezoStage(seed=0)
    design, _ = design_for_plant(plant, seed=0)
    pid = design.controller()
    models = identified_loop_models(plant, seed=0)
    names = [f"{f:g}" for f in TABLE3_FREQS_HZ]
    trajs = [reference_sine(plant, f, n_periods=table3_periods(f)) for f in TABLE3_FREQS_HZ]
    baselines = identify_baselines(plant, seed=0, feedback=pid) if args.closed_loop else None
    sources = ("reference", "output") if args.features == "both" else (args.features,)
    results = {}
    for feat in sources:
        refined = refined_training_data(
            plant, trajs, pid, models, features=feat, samples_per_trajectory=2000, seed=0
        )
        results[feat] = {
            "refined_data": refined.to_dict(),
            **_curve(plant, pid, trajs, refined.dataset, names, args),
        }
        if args.closed_loop:
            results[feat]["table3_e_rms_um"] = _closed_loop(
                plant, pid, trajs, refined.dataset, names, baselines
            )
    wall = time.perf_counter() - t0
    print(f"\nwall time {wall:.1f} s")
    out = Path(args.out)
    write_json(
        out / "bench_capacity.json",
        {
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "cv_samples_per_freq": args.samples,
            "cv_max_iter": args.max_iter,
            "results": results,
            "wall_time_s": wall,
        },
        kind="bench_capacity",
    )
    print(f"wrote {out / 'bench_capacity.json'}")


if __name__ == "__main__":
    main()
