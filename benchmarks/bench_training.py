"""Offline training speed: converged fits against a long reference solve and gradient descent.

Run: ``python benchmarks/bench_training.py [--quick] [--gd-budget-s 120] [--out
benchmarks/results]``; ``--reference`` (re)computes the long reference solves and stores them
in ``benchmarks/bench_training_reference.json`` (the main run reads them). Prints tables and
writes ``bench_training.json``.

Workload: the default training set, closed-loop runs of the built-in stage (seed 0) with the
designed loop tracking the Table III sines at 1, 10, 50, 100 Hz (about 5,000 steady-state
samples each, whole periods; 18,800 in all), networks of J = 15 and J = 60 nodes,
λ = 1e-6, seed 0.

Measured, in one run:

* reference (stored, ``--reference``): the full-space IPOPT solve (``method='full'``, the
  path of version 0.2.0) from the default initialisation, 5,000 iterations at J = 15 and
  ``--reference-iter-60`` (default 1,000; ~1 s per iteration) at J = 60; the target is an
  SSE within 1e-3 relative of its SSE, ``SSE ≤ (1 + 1e-3) SSE_ref``;
* before: the full-space fit, the default (500 iterations; at J = 60
  ``--before-iter-60``, default 100);
* varpro: the variable-projection fit by IPOPT (``method='varpro'``, with continuation;
  opt-in: it extrapolates worse on the built-in stage, docs/design.md §7);
* after: the same reduced problem by Levenberg–Marquardt (``method='lm'``, with
  continuation; opt-in);
  for each, its wall time, status, SSE, and the time at which it first reached the target
  (from its iteration history on the full set: 2f = SSE + λ‖θ‖² ≥ SSE, so the time is an
  upper bound; the final SSE is exact);
* gradient descent (fixed step, default η) for a wall-time budget at J = 15; its final SSE
  is the GD target, and the ratio is GD's time over the wall time (initialisation included)
  of the shortest fit of that path whose SSE is at most the target (iteration limit 1, 2,
  4, … per solve);
* the closed-loop e_max / e_rms (µm, true position, last period; noise seed 1) of the J = 15
  networks of every path (RBF+FB) next to PID only.

Targets: converged (SSE within 1e-3 relative of the reference) in ≤ 10 s at J = 15 and
≤ 30 s at J = 60; ≥ 100× faster than gradient descent to GD's SSE.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.io import read_json, write_json
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories
from piezo_opt.training.dataset import dataset_from_runs, training_runs
from piezo_opt.training.gradient_descent import DEFAULT_LEARNING_RATES, fit_gradient_descent
from piezo_opt.training.solve import FitError

FREQS_HZ = TABLE3_FREQS_HZ
NODES = (15, 60)
REL_TOL = 1e-3
TARGET_S = {15: 10.0, 60: 30.0}
SPEEDUP_MIN = 100.0
REFERENCE = Path(__file__).with_name("bench_training_reference.json")
_REFERENCE_KIND = "benchmark-reference"


def _fingerprint(X: np.ndarray, U: np.ndarray) -> str:
    """SHA-256 of the training set's bytes (the reference belongs to one data set)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(X, dtype=float).tobytes())
    h.update(np.ascontiguousarray(U, dtype=float).tobytes())
    return h.hexdigest()


def _fit(X: np.ndarray, U: np.ndarray, **params: Any) -> dict[str, Any]:
    """Fit with IPOPT, recording (iteration, 2·objective, wall time, on the full set)."""
    net = RBFNetwork(**params)
    hist: list[tuple[int, float, float, bool]] = []
    full = [params.get("method", "full") == "full" or X.shape[0] <= 2 * 3000]

    def log(message: str) -> None:
        if message.startswith("continuation:"):
            full[0] = True

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        net.fit(
            X,
            U,
            progress=lambda k, f: hist.append((k, 2.0 * f, time.perf_counter() - t0, full[0])),
            log=log,
        )
        report, error = net.fit_report_, None
    except FitError as exc:
        report, error, net = exc.report, str(exc), None
    return {
        "net": net,
        "report": report,
        "error": error,
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
        "history": [(k, b, t) for k, b, t, on_full in hist if on_full],
    }


def _first_below(hist: list[tuple[int, float, float]], target: float) -> float | None:
    """Time of the first iterate whose SSE bound 2f is at most ``target``."""
    for _, bound, t in hist:
        if bound <= target:
            return t
    return None


def _time_to(run: dict[str, Any], target: float) -> float | None:
    """Time at which the fit reached SSE ≤ target: from its history, else its end if its
    final SSE is below (the history bound 2f includes λ‖θ‖²)."""
    t = _first_below(run["history"], target)
    if t is None and run["report"].sse <= target:
        t = run["wall_s"]
    return t


def _confirm_time(
    X: np.ndarray, U: np.ndarray, target: float, **params: Any
) -> dict[str, Any] | None:
    """Shortest fit (iteration limit 1, 2, 4, …, 256 per solve) whose SSE is ≤ ``target``.

    Returns its iteration limit, SSE and wall time (initialisation included), or None.
    """
    k = 1
    while k <= 256:
        net = RBFNetwork(**params, max_iter=k)
        t0 = time.perf_counter()
        try:
            rep = net.fit(X, U).fit_report_
        except FitError as exc:
            rep = exc.report
        wall = time.perf_counter() - t0
        if rep.sse <= target:
            return {"max_iter": k, "iterations": rep.iterations, "sse_v2": rep.sse, "wall_s": wall}
        k *= 2
    return None


def _closed_loop(stage: PiezoStage, pid: Any, nets: dict[str, RBFNetwork | None]) -> dict[str, Any]:
    """e_max / e_rms (µm) per Table III sine: PID only, then each network + the PID."""
    rows: dict[str, Any] = {}
    for f in FREQS_HZ:
        traj = trajectories.sine(f, fs_hz=stage.fs)
        row = {}
        for label, ff in (("PID", None), *nets.items()):
            if label != "PID" and ff is None:
                continue
            res = simulate(stage, traj, ff, pid, seed=1)
            row[label] = {"e_max_um": res.e_max_um, "e_rms_um": res.e_rms_um}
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


def _default_set() -> tuple[np.ndarray, np.ndarray, PiezoStage, Any, float]:
    stage = PiezoStage(seed=0)
    pid = design_for_stage(stage).controller()
    t0 = time.perf_counter()
    data = dataset_from_runs(training_runs(stage, pid, freqs_hz=FREQS_HZ))
    return data.X, data.U, stage, pid, time.perf_counter() - t0


def _reference(X: np.ndarray, U: np.ndarray, iters: dict[int, int]) -> dict[str, Any]:
    """Long full-space solves (method='full'), one per J, stored as the reference."""
    out: dict[str, Any] = {"fingerprint": _fingerprint(X, U), "n_samples": int(X.shape[0])}
    for j in NODES:
        print(f"reference J = {j}: full-space IPOPT, {iters[j]} iterations …", flush=True)
        run = _fit(X, U, n_hidden=j, method="full", max_iter=iters[j], seed=0)
        rep = run["report"]
        print(f"  {rep.summary()}", flush=True)
        out[str(j)] = {
            "method": "full",
            "max_iter": iters[j],
            "report": rep.to_dict(),
            "theta": None if run["net"] is None else run["net"].theta_.tolist(),
            "wall_s": run["wall_s"],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", action="store_true", help="recompute the reference")
    parser.add_argument("--reference-iter-15", type=int, default=5000)
    parser.add_argument("--reference-iter-60", type=int, default=1000)
    parser.add_argument("--before-iter-60", type=int, default=100)
    parser.add_argument(
        "--quick", action="store_true", help="J = 15 only, 10 s of gradient descent"
    )
    parser.add_argument("--gd-budget-s", type=float, default=None, help="default 120 (quick 10)")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    load0 = os.getloadavg()

    X, U, stage, pid, data_s = _default_set()
    print(f"default training set: {X.shape[0]} samples ({data_s:.2f} s to simulate)")
    if args.reference:
        ref = _reference(X, U, {15: args.reference_iter_15, 60: args.reference_iter_60})
        print(f"wrote {write_json(REFERENCE, _clean(ref), kind=_REFERENCE_KIND)}")
        return
    ref = read_json(REFERENCE, _REFERENCE_KIND, what="the training benchmark's reference")
    if ref["fingerprint"] != _fingerprint(X, U):
        raise SystemExit(f"{REFERENCE} belongs to another training set: run with --reference")

    budget = args.gd_budget_s or (10.0 if args.quick else 120.0)
    nodes = (15,) if args.quick else NODES
    gd_net = fit_gradient_descent(RBFNetwork(), X, U, max_iter=10**9, time_budget_s=budget)
    gd_rep = gd_net.fit_report_
    print(f"gradient descent: {gd_rep.summary()}")

    rows = []
    nets: dict[str, Any] = {}
    for j in nodes:
        r = ref[str(j)]["report"]
        target = (1.0 + REL_TOL) * r["sse"]
        before_iter = 500 if j == 15 else args.before_iter_60
        paths = {"before": "full", "varpro": "varpro", "after": "lm"}
        runs = {
            "before": _fit(X, U, n_hidden=j, method="full", max_iter=before_iter, seed=0),
            "varpro": _fit(X, U, n_hidden=j, method="varpro", seed=0),
            "after": _fit(X, U, n_hidden=j, method="lm", seed=0),
        }
        if j == 15:
            nets = {f"{m}+FB": runs[label]["net"] for label, m in paths.items()}
        for label, run in runs.items():
            rep = run["report"]
            error = f" [{run['error']}]" if run["error"] else ""
            print(f"J = {j} {label}: {rep.summary()}{error}")
            t_ref = _time_to(run, target)
            conf = None
            if j == 15:
                conf = _confirm_time(X, U, gd_rep.sse, n_hidden=j, seed=0, method=paths[label])
            t_gd = None if conf is None else conf["wall_s"]
            rows.append(
                {
                    "n_hidden": j,
                    "path": label,
                    "method": rep.method,
                    "status": rep.status,
                    "converged": rep.converged,
                    "iterations": rep.iterations,
                    "fit_wall_s": run["wall_s"],
                    "fit_cpu_s": run["cpu_s"],
                    "sse_v2": rep.sse,
                    "reference_sse_v2": r["sse"],
                    "sse_rel_to_reference": rep.sse / r["sse"] - 1.0,
                    "time_to_reference_s": t_ref,
                    "reference_met": t_ref is not None and t_ref <= TARGET_S[j],
                    "time_to_gd_sse_s": t_gd,
                    "gd_sse_confirmed_by": conf,
                    "speedup_vs_gd": None if t_gd is None else gd_rep.wall_time_s / t_gd,
                }
            )

    loop = _closed_loop(stage, pid, nets)

    print()
    print(
        f"gradient descent (η = {DEFAULT_LEARNING_RATES}, fixed step), J = 15, budget "
        f"{budget:g} s: {gd_rep.iterations} iterations, SSE {gd_rep.sse:.4g} V², "
        f"{gd_rep.wall_time_s:.1f} s"
    )
    print(
        "reference: "
        + "; ".join(
            f"J = {j}: full-space IPOPT {ref[str(j)]['report']['iterations']} iterations "
            f"({ref[str(j)]['report']['status']}), SSE {ref[str(j)]['report']['sse']:.6g} V²"
            for j in nodes
        )
    )
    head = (
        f"{'J':>3} {'path':<7} {'method':<12} {'status':<28} {'iters':>6} {'fit (s)':>8} "
        f"{'SSE (V²)':>10} {'vs ref':>9} {'t→ref (s)':>10} {'target':>8} {'t→GD (s)':>9} "
        f"{'× GD':>7}"
    )
    print(head)
    for r in rows:
        limit = TARGET_S[r["n_hidden"]]
        met = "met" if r["reference_met"] else "NOT met"
        print(
            f"{r['n_hidden']:>3} {r['path']:<7} {r['method']:<12} {r['status']:<28} "
            f"{r['iterations']:>6} {r['fit_wall_s']:>8.1f} {r['sse_v2']:>10.5g} "
            f"{r['sse_rel_to_reference']:>+9.2e} {_fmt(r['time_to_reference_s'], '.1f'):>10} "
            f"{met + f' ≤{limit:g}':>8} {_fmt(r['time_to_gd_sse_s'], '.2f'):>9} "
            f"{_fmt(r['speedup_vs_gd'], '.1f'):>7}"
        )
    after15 = next(r for r in rows if r["n_hidden"] == 15 and r["path"] == "after")
    speed_met = bool(after15["speedup_vs_gd"] and after15["speedup_vs_gd"] >= SPEEDUP_MIN)
    print(
        f"target ≥ {SPEEDUP_MIN:g}× faster than GD to GD's SSE (J = 15, after): "
        f"{'met' if speed_met else 'NOT met'} ({_fmt(after15['speedup_vs_gd'], '.1f')}×)"
    )
    for r in rows:
        if r["path"] != "after":
            continue
        ref_s = ref[str(r["n_hidden"])]["wall_s"]
        t = r["time_to_reference_s"]
        ratio = "" if t is None else f", {ref_s / t:.0f}× faster"
        print(
            f"J = {r['n_hidden']}: after reached the reference SSE in {_fmt(t, '.1f')} s; the "
            f"stored reference solve took {ref_s:.0f} s{ratio}"
        )
    for r in rows:
        if r["path"] == "after" and r["sse_rel_to_reference"] > REL_TOL:
            print(
                f"J = {r['n_hidden']}: the reference solve found a lower SSE than the fast path "
                f"({r['reference_sse_v2']:.6g} vs {r['sse_v2']:.6g} V²)"
            )
        elif r["path"] == "after" and r["sse_rel_to_reference"] < -REL_TOL:
            print(
                f"J = {r['n_hidden']}: the fast path found a lower SSE than the reference solve "
                f"({r['sse_v2']:.6g} vs {r['reference_sse_v2']:.6g} V²)"
            )
    print()
    print("closed loop (J = 15 networks), e_max / e_rms (µm), true position, last period:")
    for f, row in loop.items():
        cells = "   ".join(
            f"{lab} {v['e_max_um']:.4g} / {v['e_rms_um']:.4g}" for lab, v in row.items()
        )
        print(f"{f:>6} Hz: {cells}")

    result = {
        "workload": {
            "samples": int(X.shape[0]),
            "freqs_hz": list(FREQS_HZ),
            "n_hidden": list(nodes),
            "regularization": 1e-6,
            "seed": 0,
            "quick": args.quick,
            "fingerprint": ref["fingerprint"],
        },
        "reference": {j: {k: v for k, v in ref[str(j)].items() if k != "theta"} for j in nodes},
        "gradient_descent": {
            "learning_rates": list(DEFAULT_LEARNING_RATES),
            "budget_s": budget,
            "report": gd_rep.to_dict(),
        },
        "fits": rows,
        "closed_loop": loop,
        "targets": {
            "rel_tol": REL_TOL,
            "time_s": {str(j): TARGET_S[j] for j in nodes},
            "speedup_min": SPEEDUP_MIN,
            "reference_met": {
                str(r["n_hidden"]): r["reference_met"] for r in rows if r["path"] == "after"
            },
            "speedup_met": speed_met,
        },
        "machine": {
            "cpu_count": os.cpu_count(),
            "load_average_at_start": list(load0),
            "load_average_at_end": list(os.getloadavg()),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    print(f"load average {load0[0]:.2f} → {os.getloadavg()[0]:.2f}")
    name = "bench_training_quick.json" if args.quick else "bench_training.json"
    out = write_json(Path(args.out) / name, _clean(result), kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
