"""Closed-loop simulation speed: compiled record loop, its reference paths, where the time goes.

Run: ``python benchmarks/bench_simulation.py [--repeat 15] [--out benchmarks/results]``.
Prints two tables and writes ``bench_simulation.json``. Workload: 1 s at 20 kHz tracking the
100 Hz Table III sine with the designed PI + notch loop on the built-in stage.

Paths, all on the same step function and measured in the same run:

* ``simulate``: :func:`piezo_opt.closed_loop.simulate`, the compiled record loop (one C
  call runs every sample) plus the Python around it;
* ``mapaccum``: the reference, the step wrapped in a compiled ``Function.mapaccum`` over
  chunks of 1000 samples and called chunk by chunk (the previous compiled path);
* ``step``: the Python step loop (one compiled step call per sample).

The profile splits a ``simulate`` call into the record loop (C), the Python and numpy
around it, and shows what the noise draw costs when it is not cached; inside the loop, the
stage alone (open loop) against stage + controller, the step with the C library's ``tanh``
in place of its exp form (:func:`piezo_opt.plant.stage.tanh_nonnegative`), and the step
with CasADi's ``fmin``/``fmax`` helpers calling the C library (through the PLT) instead of
inline.
Targets: ``simulate`` ≥ 10,000,000 samples/s and ≥ 100× the step path.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import casadi as ca
import numpy as np

from piezo_opt import toolchain as toolchain_module
from piezo_opt.closed_loop import simulate
from piezo_opt.compiled import ChunkedRunner, _bind, compile_function
from piezo_opt.control.design import design_for_stage
from piezo_opt.io import write_json
from piezo_opt.plant import stage as stage_module
from piezo_opt.plant.stage import PiezoStage, stage_step_function
from piezo_opt.plant.whole_run import closed_loop_runner, closed_loop_step
from piezo_opt.signals import trajectories

TARGET_SAMPLES_PER_S = 10e6
TARGET_SPEEDUP = 100.0


def _time(fn, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def _row(times: list[float], n: int) -> dict[str, float]:
    best = min(times)
    return {
        "best_s": best,
        "median_s": statistics.median(times),
        "samples_per_s": n / best,
        "ns_per_sample": 1e9 * best / n,
        "repeats": len(times),
    }


def _mapaccum_reference(step: ca.Function, chunk: int = 1000):
    """The compiled chunked ``mapaccum`` path: returns ``run(x0, w, p) -> out``.

    The step wrapped in ``mapaccum`` over ``chunk`` samples, compiled, bound to numpy
    buffers and called chunk by chunk with the parameters repeated per sample.
    """
    fun = compile_function(step.mapaccum(f"{step.name()}_ref{chunk}", chunk))
    nx, nw, np_, nout = (step.size1_in(0), step.size1_in(1), step.size1_in(2), step.size1_out(1))
    x0b, wb, pb = np.zeros(nx), np.zeros((chunk, nw)), np.zeros((chunk, np_))
    xs, ob = np.zeros((chunk, nx)), np.zeros((chunk, nout))
    bufs = _bind(fun, [x0b, wb, pb], [xs, ob])

    def run(x0: np.ndarray, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        n = w.shape[0]
        out = np.empty((n, nout))
        x0b[:] = x0
        pb[:] = p[None, :]
        for start in range(0, n, chunk):
            stop = min(start + chunk, n)
            m = stop - start
            wb[:m] = w[start:stop]
            wb[m:] = w[stop - 1]
            bufs.evaluate()
            out[start:stop] = ob[:m]
            x0b[:] = xs[m - 1]
        return out

    return run


def _libm_tanh_runner(fb_fun: ca.Function) -> ChunkedRunner:
    """The closed-loop record loop built with ``casadi.tanh`` for the rate widening."""
    exp_form = stage_module.tanh_nonnegative
    stage_module.tanh_nonnegative = ca.tanh
    try:
        return ChunkedRunner(closed_loop_step(PiezoStage(seed=0), fb_fun))
    finally:
        stage_module.tanh_nonnegative = exp_form


def _libm_minmax_runner(step: ca.Function) -> ChunkedRunner:
    """The closed-loop record loop with CasADi's ``fmin``/``fmax`` calling the C library."""
    inline = toolchain_module._INLINE_MINMAX
    toolchain_module._INLINE_MINMAX = ()
    try:
        return ChunkedRunner(step)
    finally:
        toolchain_module._INLINE_MINMAX = inline


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()

    stage = PiezoStage(seed=0)
    traj = trajectories.sine(100.0, duration_s=1.0, fs_hz=stage.fs)
    pid = design_for_stage(stage).controller()
    n = traj.n_samples
    t0 = time.perf_counter()
    res = simulate(stage, traj, feedback=pid)  # build + compile (cached on disk afterwards)
    build_s = time.perf_counter() - t0

    fb_fun = pid.casadi_function()
    runner = closed_loop_runner(stage, fb_fun)
    step = closed_loop_step(stage, fb_fun)
    w = np.column_stack([traj.r, np.zeros(n), np.random.default_rng(0).standard_normal(n)])
    x0 = np.concatenate([stage.x0, np.zeros(fb_fun.size1_in(0)), [0.0]])
    p = np.concatenate([stage.params.vector(), pid.params_vector()])
    reference = _mapaccum_reference(step)
    out_ref = reference(x0, w, p)
    out_new, _ = runner.run(x0, w, p)
    agreement = float(np.max(np.abs(out_ref - out_new)))
    stage_runner = ChunkedRunner(stage_step_function(stage.params.structure))
    w_stage = np.column_stack([res.u, w[:, 2]])
    p_stage = stage.params.vector()
    tanh_runner = _libm_tanh_runner(fb_fun)
    minmax_runner = _libm_minmax_runner(step)

    rep = args.repeat
    few = max(2, rep // 5)
    paths = {
        "simulate": _row(_time(lambda: simulate(stage, traj, feedback=pid), rep), n),
        "mapaccum": _row(_time(lambda: reference(x0, w, p), rep), n),
        "step": _row(_time(lambda: simulate(stage, traj, feedback=pid, path="step"), few), n),
    }
    profile = {
        "record loop (C)": _row(_time(lambda: runner.run(x0, w, p), rep), n),
        "noise draw, uncached": _row(
            _time(lambda: np.random.default_rng(0).standard_normal(n), rep), n
        ),
        "stage alone (C loop)": _row(
            _time(lambda: stage_runner.run(stage.x0, w_stage, p_stage), rep), n
        ),
        "loop with libm tanh (C)": _row(_time(lambda: tanh_runner.run(x0, w, p), rep), n),
        "loop, fmin/fmax via PLT (C)": _row(_time(lambda: minmax_runner.run(x0, w, p), rep), n),
    }
    sim = paths["simulate"]
    python_s = sim["best_s"] - profile["record loop (C)"]["best_s"]
    profile["Python around the loop"] = {
        "best_s": python_s,
        "ns_per_sample": 1e9 * python_s / n,
    }
    speedup = sim["samples_per_s"] / paths["step"]["samples_per_s"]
    ref_ratio = sim["samples_per_s"] / paths["mapaccum"]["samples_per_s"]
    result = {
        "workload": {"samples": n, "fs_hz": stage.fs, "freq_hz": 100.0, "controller": "PID"},
        "first_call_build_s": build_s,
        "paths": paths,
        "profile": profile,
        "speedup_over_step": speedup,
        "speedup_over_mapaccum": ref_ratio,
        "max_abs_difference_to_mapaccum": agreement,
        "load_average": os.getloadavg(),
        "targets": {
            "samples_per_s_min": TARGET_SAMPLES_PER_S,
            "speedup_min": TARGET_SPEEDUP,
            "samples_per_s_met": sim["samples_per_s"] >= TARGET_SAMPLES_PER_S,
            "speedup_met": speedup >= TARGET_SPEEDUP,
        },
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    load = os.getloadavg()[0]
    print(
        f"closed loop, {n} samples (1 s at 20 kHz, 100 Hz sine, PI + notch); load average "
        f"{load:.2f} on {os.cpu_count()} CPUs"
    )
    print(f"{'path':<10} {'best (ms)':>10} {'median (ms)':>12} {'samples/s':>12} {'ns/sample':>10}")
    for path, row in paths.items():
        print(
            f"{path:<10} {1e3 * row['best_s']:>10.2f} {1e3 * row['median_s']:>12.2f} "
            f"{row['samples_per_s']:>12.3g} {row['ns_per_sample']:>10.0f}"
        )
    print("\nwhere the time goes (best of the repeats)")
    print(f"{'part':<28} {'ms':>8} {'ns/sample':>10}")
    for part, row in profile.items():
        print(f"{part:<28} {1e3 * row['best_s']:>8.3f} {row['ns_per_sample']:>10.1f}")
    t = result["targets"]
    print(
        f"\nsimulate: {sim['samples_per_s']:.3g} samples/s (target >= {TARGET_SAMPLES_PER_S:.0e}: "
        f"{'met' if t['samples_per_s_met'] else 'NOT met'}); {ref_ratio:.2f}x the mapaccum "
        f"reference; {speedup:.0f}x the step path (target >= {TARGET_SPEEDUP:.0f}x: "
        f"{'met' if t['speedup_met'] else 'NOT met'}); record loop vs mapaccum max |diff| "
        f"{agreement:.1e}; first call incl. build {build_s:.2f} s"
    )
    out = write_json(Path(args.out) / "bench_simulation.json", result, kind="benchmark")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
