"""Converged, ridge-regularised offline training against ``reproduce``'s early-stopped fits.

Run: ``python benchmarks/bench_converged_training.py [--lambdas 1e-10 1e-8 ...]
[--candidates 7 10 15 20 30 45] [--final 15 20 30] [--max-iter 2000] [--out benchmarks/results]``.
Prints the table and writes ``bench_converged_training.json``.

Workload: the built-in stage at seed 0 with the loop, baselines, refined training data and
networks of ``piezo-opt reproduce`` (:func:`piezo_opt.studies.reproduce.prepare`, full
settings, one worker). Its networks are the early-stopped ones: the full-space IPOPT solve
stopped at ``max_iter`` = 150 iterations (``Maximum_Iterations_Exceeded``), J chosen by the
leave-one-frequency-out cross-validation of 60-iteration fits.

Against them, converged fits of the regularised objective ½ SSE + ½ Σ_g λ_g ‖θ_g‖²
(Levenberg–Marquardt over the centres and widths with the weights solved exactly,
``method='lm'``, up to ``--max-iter`` iterations) with a ridge on the weights given *per
sample*: λ_w = λ̃ · N for a fit to N samples, so that a cross-validation fit (750 samples) and
the final fit (8,000) weigh the ridge the same against the mean squared error; λ_C = λ_b =
1e-6 (the default). For every λ̃ and J the same cross-validation as ``reproduce``'s
(:func:`~piezo_opt.training.selection.select_capacity`: 250 samples per frequency, the
interior frequencies 1, 10 and 50 Hz held out one at a time) gives the held-out V² and the
convergence of its fold fits; for J in ``--final`` the network fitted to all the data is run
with the PID on the four Table III sines and on the 18 references absent from the training
(:func:`~piezo_opt.studies.generalisation.unseen_trajectories` and
:func:`~piezo_opt.studies.generalisation.check_trajectories`), e_rms (µm) over the scored
window, no learning on them. The geometric mean over the 18 and the count of references where
a network beats the early-stopped chosen one summarise the comparison. The (J, λ̃) of the
lowest held-out V² is the cross-validation's choice; it is fitted again to a tight settle test
(:data:`REFERENCE_SETTLE`, ``--max-iter`` × 10 iterations), the reference solve of the same
objective: the relative gap of the default stop to it, the time its objective took to come
within 1e-3 of its end, and its network's e_rms. About 11 minutes on one core at load 2–4
(the default grid; ``--lambdas``, ``--candidates`` and ``--final`` shrink it). Results are
discussed in docs/design.md §8.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from piezo_opt.closed_loop import simulate
from piezo_opt.io import write_json
from piezo_opt.metrics import geometric_mean
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import TABLE3_FREQS_HZ, table3_periods
from piezo_opt.studies.generalisation import check_trajectories, unseen_trajectories
from piezo_opt.studies.reproduce import prepare, settled_periods, table3_reference
from piezo_opt.training.folds import interior_groups
from piezo_opt.training.methods import LevenbergMarquardt
from piezo_opt.training.selection import select_capacity

LAMBDAS = (1e-10, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
CANDIDATES = (7, 10, 15, 20, 30, 45)
FINAL = (15, 20, 30)
LAMBDA_CB = 1e-6

#: Settle test of the reference solve: (window, relative decrease) of
#: :class:`piezo_opt.training.methods.LevenbergMarquardt` instead of its default (25, 1e-4).
REFERENCE_SETTLE = (25, 1e-9)


def references(ctx: Any) -> list[tuple[str, Any]]:
    """The 18 references absent from the training: the design set, then the check set."""

    def periods(f: float) -> int:
        return settled_periods(ctx, f, table3_periods(f))

    design, _ = unseen_trajectories(ctx.plant, freqs_hz=TABLE3_FREQS_HZ, periods=periods)
    check, _ = check_trajectories(ctx.plant, periods=periods)
    return [(f"design:{c.key}", c) for c in design] + [(f"check:{c.key}", c) for c in check]


def evaluate(ctx: Any, ff: Any, refs: list[tuple[str, Any]]) -> dict[str, Any]:
    """e_rms (µm) with the PID on the Table III sines and on every reference."""
    t3 = {
        f"{f:g}": simulate(
            ctx.plant, table3_reference(ctx, f), ff, ctx.pid(), seed=ctx.seed
        ).e_rms_um
        for f in TABLE3_FREQS_HZ
    }
    gen = {
        key: simulate(
            ctx.plant, c.trajectory, ff, ctx.pid(), seed=ctx.seed, window=c.window
        ).e_rms_um
        for key, c in refs
    }
    return {"table3_e_rms_um": t3, "e_rms_um": gen, "gmean_um": geometric_mean(list(gen.values()))}


def objective(net: RBFNetwork) -> float:
    """½ SSE + ½ Σ_g λ_g ‖θ_g‖² of a fitted network on its training samples (V²)."""
    lam_c, lam_b, lam_w = net.lambdas
    pen = (
        lam_c * float(np.sum(net.centers_**2))
        + lam_b * float(np.sum(net.widths_**2))
        + lam_w * float(np.sum(net.weights_**2))
    )
    return 0.5 * net.fit_report_.sse + 0.5 * pen


def fit(data: Any, j: int, lam: float, max_iter: int, progress: Any = None) -> RBFNetwork:
    """Ridge fit (λ_w = λ̃·N) of ``j`` nodes to all of ``data`` by Levenberg–Marquardt."""
    net = RBFNetwork(
        j,
        method="lm",
        regularization=(LAMBDA_CB, LAMBDA_CB, lam * data.n_samples),
        max_iter=max_iter,
        seed=0,
    )
    return net.fit(data.X, data.U, progress=progress)


@contextmanager
def settle(window_rel: tuple[int, float]) -> Iterator[None]:
    """Run Levenberg–Marquardt fits with another settle test (the reference solve)."""
    saved = LevenbergMarquardt.settle
    LevenbergMarquardt.settle = window_rel
    try:
        yield
    finally:
        LevenbergMarquardt.settle = saved


def reference_solve(data: Any, j: int, lam: float, max_iter: int) -> dict[str, Any]:
    """The same fit to a tight settle test, and when its objective came within 1e-3 of the end.

    The continuation's subset iterations report the subset's objective, so the trace keeps
    the full set's only (after the last drop of the iteration counter).
    """
    trace: list[tuple[int, float, float]] = []
    t0 = time.perf_counter()

    def record(k: int, obj: float) -> None:
        if trace and k < trace[-1][0]:
            trace.clear()
        trace.append((k, obj, time.perf_counter() - t0))

    with settle(REFERENCE_SETTLE):
        net = fit(data, j, lam, max_iter, progress=record)
    final = objective(net)
    within = [(k, t) for k, obj, t in trace if (obj - final) <= 1e-3 * final]
    return {
        "network": net,
        "objective_v2": final,
        "status": net.fit_report_.status,
        "iterations": net.fit_report_.iterations,
        "fit_time_s": net.fit_report_.wall_time_s,
        "time_to_1e-3_s": within[0][1] if within else None,
        "iterations_to_1e-3": within[0][0] if within else None,
    }


def cross_validate(ctx: Any, lambdas: Any, candidates: Any, max_iter: int) -> dict[str, Any]:
    """``reproduce``'s cross-validation with converged ridge fits, per λ̃."""
    data = ctx.dataset
    settings = ctx.settings
    names = [f"{f:g}" for f in TABLE3_FREQS_HZ]
    cv = data.per_group(settings.cv_samples_per_freq)
    labels = np.asarray(names)[cv.groups]
    held = interior_groups(data.X, np.asarray(names)[data.groups]) or names
    n_train = cv.n_samples - cv.n_samples // len(names)
    out: dict[str, Any] = {}
    for lam in lambdas:
        status: dict[int, list[str]] = {}

        def record(comp: str, j: int, fold: int, rep: Any, status: Any = status) -> None:
            status.setdefault(j, []).append("failed" if rep is None else rep.status)

        t0 = time.perf_counter()
        cap = select_capacity(
            cv.X,
            cv.U,
            groups=labels,
            held_out=held,
            candidates=candidates,
            compressions=("asinh",),
            seed=ctx.seed,
            method="lm",
            lambdas=(LAMBDA_CB, LAMBDA_CB, lam * n_train),
            max_iter=max_iter,
            progress=record,
            workers=1,
        )
        sel = cap.selection("asinh")
        for s in sel.scores:
            out[f"{s.n_hidden}/{lam:g}"] = {
                "n_hidden": s.n_hidden,
                "lambda_per_sample": lam,
                "held_out_v2": s.val_sse_per_sample_mean,
                "fold_held_out_v2": dict(zip(held, s.fold_val_sse_per_sample, strict=True)),
                "cv_fit_time_s": s.fit_time_s,
                "cv_statuses": status[s.n_hidden],
            }
        print(f"  CV λ̃ = {lam:g}: {time.perf_counter() - t0:.1f} s", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lambdas", type=float, nargs="+", default=LAMBDAS)
    parser.add_argument("--candidates", type=int, nargs="+", default=CANDIDATES)
    parser.add_argument("--final", type=int, nargs="+", default=FINAL)
    parser.add_argument("--max-iter", type=int, default=2000)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    t_start = time.perf_counter()
    ctx = prepare(seed=0, workers=1)
    refs = references(ctx)
    tr = ctx.training
    base = {
        "chosen": {
            "n_hidden": tr["n_hidden"],
            "status": tr["status"],
            "iterations": tr["iterations"],
            "fit_time_s": tr["wall_time_s"],
            "held_out_v2": tr["capacity"]["curve"][
                [r["n_hidden"] for r in tr["capacity"]["curve"]].index(tr["n_hidden"])
            ]["val_sse_per_sample_mean_v2"],
            **evaluate(ctx, ctx.network, refs),
        },
        "paper": {
            "n_hidden": tr["paper_network"]["n_hidden"],
            "status": tr["paper_network"]["status"],
            "iterations": tr["paper_network"]["iterations"],
            "fit_time_s": tr["paper_network"]["wall_time_s"],
            **evaluate(ctx, ctx.paper_network, refs),
        },
        "PID": evaluate(ctx, None, refs),
    }
    ref_chosen = base["chosen"]["e_rms_um"]
    print(
        f"early-stopped chosen J = {base['chosen']['n_hidden']} ({base['chosen']['status']}): "
        f"Table III {fmt(base['chosen']['table3_e_rms_um'])}, gmean over {len(refs)} references "
        f"{base['chosen']['gmean_um']:.3f} µm; 4-15-1 {fmt(base['paper']['table3_e_rms_um'])}, "
        f"gmean {base['paper']['gmean_um']:.3f}; PID gmean {base['PID']['gmean_um']:.3f}",
        flush=True,
    )
    rows = cross_validate(ctx, args.lambdas, args.candidates, args.max_iter)
    for key, row in rows.items():
        if row["n_hidden"] not in args.final:
            continue
        net = fit(ctx.dataset, row["n_hidden"], row["lambda_per_sample"], args.max_iter)
        rep = net.fit_report_
        row.update(
            status=rep.status,
            converged=rep.converged,
            iterations=rep.iterations,
            fit_time_s=rep.wall_time_s,
            objective_v2=objective(net),
            max_abs_weight_v=float(np.max(np.abs(net.weights_))),
            **evaluate(ctx, net, refs),
        )
        row["n_better_than_chosen"] = sum(row["e_rms_um"][k] <= ref_chosen[k] for k in ref_chosen)
        print(line(key, row), flush=True)
    valid = [r for r in rows.values() if math.isfinite(r["held_out_v2"])]
    best = min(valid, key=lambda r: (r["held_out_v2"], r["n_hidden"], r["lambda_per_sample"]))
    best_key = f"{best['n_hidden']}/{best['lambda_per_sample']:g}"
    net = fit(ctx.dataset, best["n_hidden"], best["lambda_per_sample"], args.max_iter)
    if "e_rms_um" not in best:
        best.update(
            status=net.fit_report_.status,
            converged=net.fit_report_.converged,
            iterations=net.fit_report_.iterations,
            fit_time_s=net.fit_report_.wall_time_s,
            objective_v2=objective(net),
            max_abs_weight_v=float(np.max(np.abs(net.weights_))),
            **evaluate(ctx, net, refs),
        )
        best["n_better_than_chosen"] = sum(best["e_rms_um"][k] <= ref_chosen[k] for k in ref_chosen)
    print(f"CV choice {line(best_key, best)}", flush=True)
    ref = reference_solve(
        ctx.dataset, best["n_hidden"], best["lambda_per_sample"], 10 * args.max_iter
    )
    long_net = ref.pop("network")
    ref.update(
        key=best_key,
        relative_gap=(objective(net) - ref["objective_v2"]) / ref["objective_v2"],
        **evaluate(ctx, long_net, refs),
    )
    ref["n_better_than_chosen"] = sum(ref["e_rms_um"][k] <= ref_chosen[k] for k in ref_chosen)
    print(
        f"reference solve of {best_key} (settle {REFERENCE_SETTLE}): objective "
        f"{ref['objective_v2']:.6g} V² ({ref['status']}, {ref['iterations']} iterations, "
        f"{ref['fit_time_s']:.1f} s; within 1e-3 after {ref['time_to_1e-3_s']} s); the default "
        f"stop {objective(net):.6g} V², relative gap {ref['relative_gap']:.2e}"
    )
    print(f"  its network: {line(best_key, {**ref, 'held_out_v2': best['held_out_v2']})}")
    wall = time.perf_counter() - t_start
    print(f"wall time {wall:.1f} s, load average {os.getloadavg()[0]:.2f}")
    out = Path(args.out)
    write_json(
        out / "bench_converged_training.json",
        {
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "early_stopped": base,
            "converged": rows,
            "cv_choice": best_key,
            "reference_solve": ref,
            "wall_time_s": wall,
        },
        kind="bench_converged_training",
    )
    print(f"wrote {out / 'bench_converged_training.json'}")


def fmt(t3: dict[str, float]) -> str:
    """Table III e_rms as one string (µm)."""
    return "/".join(f"{v:.3g}" for v in t3.values()) + " µm"


def line(key: str, row: dict[str, Any]) -> str:
    """One row of the printed table."""
    if "e_rms_um" not in row:
        return f"{key:>10}  held-out {row['held_out_v2']:.3g} V²"
    return (
        f"{key:>10}  held-out {row['held_out_v2']:.3g} V²  Table III {fmt(row['table3_e_rms_um'])}"
        f"  gmean {row['gmean_um']:.3f} µm"
        f"  better on {row['n_better_than_chosen']}/{len(row['e_rms_um'])}"
        f"  {row.get('status')} {row.get('iterations')} it {row.get('fit_time_s', math.nan):.1f} s"
    )


if __name__ == "__main__":
    main()
