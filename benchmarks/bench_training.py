"""Offline training speed: IPOPT (bounded NLP) against the paper's gradient descent.

Run: ``python benchmarks/bench_training.py [--quick] [--gd-budget-s 120] [--out
benchmarks/results]``. Prints tables and writes ``bench_training.json``.

Workload: the default training set, closed-loop runs of the built-in stage with the designed
PI + notch tracking the Table III sines at 1, 10, 50, 100 Hz (5,000 steady-state samples
each, 20,000 in all), a 15-node network, λ = 1e-6, from the same initialisation.

Measured:

* gradient descent (fixed step, default η) for a wall-time budget; its final SSE is the
  target;
* IPOPT with the 'least-squares' (default), 'gauss-newton' and 'limited-memory' Hessians:
  the time to reach the target SSE and the SSE reached within the same budget. IPOPT's
  iteration callback reports the objective f = ½ SSE + ½ λ‖θ‖², so 2f ≥ SSE; the first
  iteration k with 2f ≤ target is found and confirmed by a separate fit stopped after k
  iterations, whose wall time (initialisation included, as for gradient descent) is the
  time to target;
* the closed-loop e_max / e_rms (µm, true position, last period; noise seed 1, the training
  runs used seed 0) of OfflineRBFNN+FB (the IPOPT network, trained once on all four
  frequencies, as feedforward with the PID) next to PID only, and of the gradient-descent
  network for comparison.

Targets (issue 3): IPOPT reaches gradient descent's final SSE ≥ 20× faster, and fits the
default set in ≤ 30 s on a 2-core machine.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.io import write_json
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.rbf.network import RBFNetwork
from piezo_opt.signals import trajectories
from piezo_opt.training.dataset import dataset_from_runs, training_runs
from piezo_opt.training.gradient_descent import DEFAULT_LEARNING_RATES, fit_gradient_descent
from piezo_opt.training.solve import FitError

FREQS_HZ = TABLE3_FREQS_HZ


def _ipopt(X: np.ndarray, U: np.ndarray, hessian: str, max_iter: int) -> dict[str, Any]:
    """Fit with IPOPT recording (iteration, 2·objective, wall time)."""
    net = RBFNetwork(hessian=hessian, max_iter=max_iter)
    hist: list[tuple[int, float, float]] = []
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        net.fit(X, U, progress=lambda k, f: hist.append((k, 2.0 * f, time.perf_counter() - t0)))
        report, error = net.fit_report_, None
    except FitError as exc:
        report, error, net = exc.report, str(exc), None
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "net": net,
        "report": report,
        "error": error,
        "wall_s": wall,
        "cpu_s": cpu,
        "history": hist,
    }


def _first_below(hist: list[tuple[int, float, float]], target: float) -> tuple[int, float] | None:
    """First (iteration, time) whose SSE bound 2f is at most ``target``."""
    for k, bound, t in hist:
        if bound <= target:
            return k, t
    return None


def _bound_at(hist: list[tuple[int, float, float]], time_s: float) -> float:
    vals = [bound for _, bound, t in hist if t <= time_s]
    return min(vals) if vals else math.inf


def _confirm(X: np.ndarray, U: np.ndarray, hessian: str, k: int) -> dict[str, Any]:
    """Fit stopped after ``k`` iterations: exact SSE and wall time."""
    net = RBFNetwork(hessian=hessian, max_iter=max(1, k))
    t0 = time.perf_counter()
    try:
        net.fit(X, U)
        rep = net.fit_report_
    except FitError as exc:
        rep = exc.report
    return {"iterations": k, "sse_v2": rep.sse, "wall_s": time.perf_counter() - t0}


def _closed_loop(stage: PiezoStage, pid: Any, nets: dict[str, Any]) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    for f in FREQS_HZ:
        traj = trajectories.sine(f, fs_hz=stage.fs)
        row = {}
        for label, ff in {"PID": None, **nets}.items():
            if label != "PID" and ff is None:
                continue
            res = simulate(stage, traj, ff, pid, seed=1)
            row[label] = {
                "e_max_um": res.e_max_um,
                "e_rms_um": res.e_rms_um,
                "n_saturated": int(res.n_saturated),
            }
        rows[f"{f:g}"] = row
    return rows


def _clean(v: Any) -> Any:
    """Replace non-finite floats by None, recursively (JSON has no inf)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def _fmt(v: float | None, spec: str = ".3g") -> str:
    return "—" if v is None or not math.isfinite(v) else format(v, spec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="least-squares Hessian only, 100 IPOPT iterations, 10 s of gradient descent",
    )
    parser.add_argument("--gd-budget-s", type=float, default=None, help="default 120 (quick 10)")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    budget = args.gd_budget_s or (10.0 if args.quick else 120.0)
    hessians = (
        ("least-squares",) if args.quick else ("least-squares", "gauss-newton", "limited-memory")
    )
    max_iter = 100 if args.quick else 500
    load0 = os.getloadavg()

    stage = PiezoStage(seed=0)
    pid = design_for_stage(stage).controller()
    t0 = time.perf_counter()
    data = dataset_from_runs(training_runs(stage, pid, freqs_hz=FREQS_HZ))
    data_s = time.perf_counter() - t0
    X, U = data.X, data.U
    print(f"default training set: {data.n_samples} samples ({data_s:.2f} s to simulate)")

    gd_net = fit_gradient_descent(RBFNetwork(), X, U, max_iter=10**9, time_budget_s=budget)
    gd_rep, gd_hist = gd_net.fit_report_, gd_net.fit_history_
    target = gd_rep.sse
    print(f"gradient descent: {gd_rep.summary()}")

    ipopt: dict[str, dict[str, Any]] = {}
    for h in hessians:
        run = _ipopt(X, U, h, max_iter)
        hit = _first_below(run["history"], target)
        run["confirm"] = None if hit is None else _confirm(X, U, h, hit[0])
        run["hit"] = hit
        ipopt[h] = run
        rep = run["report"]
        print(f"IPOPT: {rep.summary()}" + (f" [{run['error']}]" if run["error"] else ""))

    rows = []
    for h, run in ipopt.items():
        rep, conf = run["report"], run["confirm"]
        t_hit = None if conf is None else conf["wall_s"]
        done_in_budget = run["wall_s"] <= budget
        sse_budget = rep.sse if done_in_budget else _bound_at(run["history"], budget)
        rows.append(
            {
                "solver": "ipopt",
                "hessian": h,
                "iterations": rep.iterations,
                "status": rep.status,
                "fit_wall_s": run["wall_s"],
                "fit_cpu_s": run["cpu_s"],
                "ms_per_iteration": 1e3 * run["wall_s"] / max(rep.iterations, 1),
                "final_sse_v2": rep.sse,
                "time_to_target_s": t_hit,
                "iterations_to_target": None if conf is None else conf["iterations"],
                "sse_at_target_iter_v2": None if conf is None else conf["sse_v2"],
                "speedup_vs_gd": None if t_hit is None else gd_rep.wall_time_s / t_hit,
                "sse_within_gd_budget_v2": sse_budget,
                "sse_within_gd_budget_is_bound": not done_in_budget,
                "gd_sse_at_ipopt_fit_time_v2": gd_hist.sse_at(run["wall_s"]),
            }
        )

    # SSE levels gradient descent reaches at fractions of its budget, and IPOPT's times.
    ref = ipopt["least-squares"]
    checkpoints = []
    for frac in (0.125, 0.25, 0.5, 1.0):
        t_gd = frac * budget
        level = gd_hist.sse_at(t_gd)
        hit = _first_below(ref["history"], level)
        checkpoints.append(
            {
                "gd_time_s": t_gd,
                "gd_sse_v2": level,
                "ipopt_time_s_upper": None if hit is None else hit[1],
                "ratio": None if hit is None else t_gd / hit[1],
            }
        )

    # default fit: time to come within 10 % / 1 % of its final SSE (objective bound)
    final = ref["report"].sse
    near = {}
    for pct in (10, 1):
        hit = _first_below(ref["history"], final * (1 + pct / 100))
        near[f"within_{pct}pct_s"] = None if hit is None else hit[1]

    nets = {"OfflineRBFNN+FB": ref["net"], "OfflineRBFNN+FB (GD)": gd_net}
    loop = _closed_loop(stage, pid, nets)

    print()
    print(f"gradient descent (η = {DEFAULT_LEARNING_RATES}, fixed step), budget {budget:g} s:")
    print(
        f"  {gd_rep.iterations} iterations, SSE {gd_hist.sse[0]:.4g} → {target:.4g} V², "
        f"{gd_rep.wall_time_s:.1f} s"
    )
    head = (
        f"{'solver':<26} {'fit (s)':>8} {'cpu (s)':>8} {'ms/iter':>8} {'iters':>6} "
        f"{'final SSE':>10} {'t→GD SSE (s)':>13} "
        f"{'ratio':>7} {'SSE in GD budget':>17} {'GD SSE at fit time':>19}"
    )
    print(head)
    print(
        f"{'gradient descent':<26} {gd_rep.wall_time_s:>8.1f} {'—':>8} "
        f"{1e3 * gd_rep.wall_time_s / max(gd_rep.iterations, 1):>8.2f} {gd_rep.iterations:>6} "
        f"{target:>10.4g} {gd_rep.wall_time_s:>13.1f} {1.0:>7.1f} {target:>17.4g} {'—':>19}"
    )
    for r in rows:
        bound = "≤" if r["sse_within_gd_budget_is_bound"] else ""
        print(
            f"{'IPOPT ' + r['hessian']:<26} {r['fit_wall_s']:>8.1f} {r['fit_cpu_s']:>8.1f} "
            f"{r['ms_per_iteration']:>8.1f} {r['iterations']:>6} "
            f"{r['final_sse_v2']:>10.4g} {_fmt(r['time_to_target_s'], '.2f'):>13} "
            f"{_fmt(r['speedup_vs_gd'], '.1f'):>7} "
            f"{bound + _fmt(r['sse_within_gd_budget_v2'], '.4g'):>17} "
            f"{_fmt(r['gd_sse_at_ipopt_fit_time_v2'], '.4g'):>19}"
        )
    print("SSE that gradient descent reaches after t, and when IPOPT (least-squares) gets there:")
    for c in checkpoints:
        print(
            f"  GD {c['gd_time_s']:6.1f} s: SSE {c['gd_sse_v2']:8.4g} V²; IPOPT ≤ "
            f"{_fmt(c['ipopt_time_s_upper'], '.2f')} s (ratio {_fmt(c['ratio'], '.1f')})"
        )
    print(
        f"default IPOPT fit: {ref['wall_s']:.1f} s ({ref['cpu_s']:.1f} s CPU) for "
        f"{ref['report'].iterations} iterations ({ref['report'].status}); "
        f"within 10 % of its final SSE after "
        f"{_fmt(near['within_10pct_s'], '.1f')} s, within 1 % after "
        f"{_fmt(near['within_1pct_s'], '.1f')} s"
    )
    print()
    labels = ["PID", *nets]
    print("closed loop, e_max / e_rms (µm), true position, last period:")
    print(f"{'freq (Hz)':>9} " + " ".join(f"{lab:>28}" for lab in labels))
    for f, row in loop.items():
        cells = [
            f"{row[lab]['e_max_um']:.4g} / {row[lab]['e_rms_um']:.4g}" if lab in row else "—"
            for lab in labels
        ]
        print(f"{f:>9} " + " ".join(f"{c:>28}" for c in cells))

    ls = rows[0]
    result = {
        "workload": {
            "samples": data.n_samples,
            "freqs_hz": list(FREQS_HZ),
            "n_hidden": 15,
            "regularization": 1e-6,
            "quick": args.quick,
        },
        "gradient_descent": {
            "learning_rates": list(DEFAULT_LEARNING_RATES),
            "budget_s": budget,
            "report": gd_rep.to_dict(),
            "history": {k: v[::10] for k, v in gd_hist.to_dict().items()},
        },
        "ipopt": rows,
        "ipopt_histories": {
            h: [{"iteration": k, "sse_bound_v2": b, "wall_s": t} for k, b, t in run["history"]]
            for h, run in ipopt.items()
        },
        "checkpoints_least_squares": checkpoints,
        "default_fit": {"wall_s": ref["wall_s"], "cpu_s": ref["cpu_s"], **near},
        "closed_loop": loop,
        "targets": {
            "speedup_min": 20.0,
            "fit_time_max_s": 30.0,
            "speedup_met": bool(ls["speedup_vs_gd"] and ls["speedup_vs_gd"] >= 20.0),
            "fit_time_met": ref["wall_s"] <= 30.0,
        },
        "machine": {
            "cpu_count": os.cpu_count(),
            "load_average_at_start": list(load0),
            "load_average_at_end": list(os.getloadavg()),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    t = result["targets"]
    print(
        f"\ntargets: IPOPT ≥ 20× faster to GD's SSE: {'met' if t['speedup_met'] else 'NOT met'} "
        f"({_fmt(ls['speedup_vs_gd'], '.1f')}×); default fit ≤ 30 s: "
        f"{'met' if t['fit_time_met'] else 'NOT met'} ({ref['wall_s']:.1f} s); "
        f"load average {load0[0]:.2f} → {os.getloadavg()[0]:.2f}"
    )
    name = "bench_training_quick.json" if args.quick else "bench_training.json"
    out = write_json(Path(args.out) / name, _clean(result), kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
