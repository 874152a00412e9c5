"""Per-sample online update law: generated C vs. the CasADi Function vs. numpy.

Run: ``python benchmarks/bench_update_law.py [--calls 1000000] [--repeat 7] [--out
benchmarks/results]``. Prints a table and writes ``bench_update_law.json``.

Workload: the 4-15-1 network's per-sample update (eqs. 15–21, descent, projection, NaN
guard), one call per sample with the parameters fed back (a recursion, as in a control
loop), inputs cycling through 1,000 precomputed samples.

* (a) generated C (``piezo_opt.codegen.generator.generate``) in a compiled harness: the harness and
  the generated ``rbf_update.c`` compiled together into one static executable, 1,000,000
  calls, best of ``--repeat`` rounds (all executables run in turn each round); double and
  float, with the Makefile's default flags (``-O2``) and with ``-O3 -march=native``; also
  the double code through the ``-fPIC`` shared library called from the same harness;
* (b) the CasADi ``Function`` called from Python (the SX virtual machine), numpy in/out;
* (c) a straightforward numpy implementation (:func:`piezo_opt.learning.law.numpy_update`).

Also timed: the generated feedforward (``rbf_feedforward``, raw features in), the other
per-sample call of a controller. Timings are the best of ``--repeat`` runs; the JSON records
the load average at the start (another job on this 2-CPU machine slows everything by
10–30 %).

Targets (issue 5): generated C ≤ 500 ns per update in double and ≤ 250 ns in float, and
≥ 100× faster than numpy.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from piezo_opt import codegen
from piezo_opt.io import write_json
from piezo_opt.learning.law import numpy_update, update_law

J = 15
ETA = (1e-4, 1e-4, 1e-3)
LAM = (0.0, 0.0, 1e-6)

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <math.h>
#include <time.h>
#include "rbf_config.h"
#include "rbf_params.h"
#include "rbf_update.h"

#define N_DATA 1000
static rbf_real xs[N_DATA][RBF_N_FEATURES], us[N_DATA];
static rbf_real th[2][RBF_N_THETA];

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char** argv) {
  long n = argc > 1 ? atol(argv[1]) : 1000000L, k;
  int repeat = argc > 2 ? atoi(argv[2]) : 7, r, i, cur = 0, n_bad = 0;
  const rbf_real eta[3] = {%(eta)s}, lam[3] = {%(lam)s};
  rbf_real u_n, status;
  double best = 1e30, sum = 0;
  const casadi_real* arg[RBF_UPDATE_SZ_ARG];
  casadi_real* res[RBF_UPDATE_SZ_RES];
  for (k = 0; k < N_DATA; ++k) {
    double p = 6.283185307179586 * k / 200.0;
    xs[k][0] = (rbf_real)(-cos(p)); xs[k][1] = (rbf_real)cbrt(sin(p));
    xs[k][2] = (rbf_real)cbrt(cos(p)); xs[k][3] = (rbf_real)cbrt(-sin(p));
    us[k] = (rbf_real)(5.0 - 4.0 * cos(p) + 0.3 * sin(2.0 * p));
  }
  for (r = 0; r < repeat; ++r) {
    double t0, dt;
    for (i = 0; i < RBF_N_THETA; ++i) th[0][i] = RBF_THETA0[i];
    cur = 0;
    t0 = now_s();
    for (k = 0; k < n; ++k) {
      int d = (int)(k %% N_DATA);
      arg[0] = th[cur]; arg[1] = xs[d]; arg[2] = &us[d]; arg[3] = eta; arg[4] = lam;
      res[0] = th[1 - cur]; res[1] = &u_n; res[2] = &status;
      rbf_update(arg, res, 0, 0, 0);
      n_bad += status != 0;
      cur = 1 - cur;
    }
    dt = now_s() - t0;
    if (dt / n < best) best = dt / n;
  }
  for (i = 0; i < RBF_N_THETA; ++i) sum += th[cur][i];
  printf("%%.3f %%d %%.9g\n", 1e9 * best, n_bad, (double)sum);
  return 0;
}
"""


HARNESS_FF = r"""
#include <stdio.h>
#include <stdlib.h>
#include <math.h>
#include <time.h>
#include "rbf_config.h"
#include "rbf_params.h"
#include "rbf_feedforward.h"

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char** argv) {
  long n = argc > 1 ? atol(argv[1]) : 1000000L, k;
  int repeat = argc > 2 ? atoi(argv[2]) : 7, r;
  static rbf_real Xs[1000][RBF_N_FEATURES];
  rbf_real x[RBF_N_FEATURES], u_ff;
  double best = 1e30, sum = 0;
  const casadi_real* arg[RBF_FF_SZ_ARG];
  casadi_real* res[RBF_FF_SZ_RES];
  for (k = 0; k < 1000; ++k) {
    double w = 6.283185307179586 * 100.0, t = k / 20000.0;
    Xs[k][0] = (rbf_real)(50.0 - 40.0 * cos(w * t));
    Xs[k][1] = (rbf_real)(40.0 * w * sin(w * t));
    Xs[k][2] = (rbf_real)(40.0 * w * w * cos(w * t));
    Xs[k][3] = (rbf_real)(-40.0 * w * w * w * sin(w * t));
  }
  for (r = 0; r < repeat; ++r) {
    double t0 = now_s(), dt;
    for (k = 0; k < n; ++k) {
      arg[0] = Xs[k %% 1000]; arg[1] = RBF_SCALING; arg[2] = RBF_THETA0;
      res[0] = &u_ff; res[1] = x;
      rbf_feedforward(arg, res, 0, 0, 0);
      sum += u_ff;
    }
    dt = now_s() - t0;
    if (dt / n < best) best = dt / n;
  }
  printf("%%.3f 0 %%.9g\n", 1e9 * best, sum);
  return 0;
}
"""


def _c_ff_harness(workdir: Path, precision: str, flags: list[str]) -> Path:
    """Compile the feedforward with its timing harness; return the executable."""
    out = workdir / f"ff_{precision}"
    codegen.generate(out, n_hidden=J, precision=precision)
    (out / "bench_ff.c").write_text(HARNESS_FF % {})
    exe = out / "bench_ff"
    subprocess.run(
        [
            "gcc",
            *flags,
            "-I",
            str(out),
            "-o",
            str(exe),
            str(out / "bench_ff.c"),
            str(out / "rbf_feedforward.c"),
            "-lm",
        ],
        check=True,
    )
    return exe


def _c_harness(workdir: Path, precision: str, flags: list[str], shared: bool) -> Path:
    """Generate the code, compile it with the timing harness; return the executable."""
    out = workdir / f"{precision}{'_so' if shared else ''}_{'_'.join(f.strip('-') for f in flags)}"
    codegen.generate(out, n_hidden=J, precision=precision)
    src = HARNESS % {
        "eta": ", ".join(map(str, ETA)),
        "lam": ", ".join(map(str, LAM)),
    }
    (out / "bench.c").write_text(src)
    exe = out / "bench"
    cc = ["gcc", *flags, "-I", str(out)]
    if shared:
        lib = out / "librbf_update.so"
        subprocess.run(
            [*cc, "-fPIC", "-shared", "-o", str(lib), str(out / "rbf_update.c"), "-lm"],
            check=True,
        )
        subprocess.run(
            [*cc, "-o", str(exe), str(out / "bench.c"), str(lib), f"-Wl,-rpath,{out}", "-lm"],
            check=True,
        )
    else:
        subprocess.run(
            [*cc, "-o", str(exe), str(out / "bench.c"), str(out / "rbf_update.c"), "-lm"],
            check=True,
        )
    return exe


def _run_c(exe: Path, calls: int, repeat: int) -> dict[str, float]:
    proc = subprocess.run(
        [str(exe), str(calls), str(repeat)], check=True, capture_output=True, text=True
    )
    ns, n_bad, checksum = proc.stdout.split()
    return {"ns_per_update": float(ns), "rejected": int(n_bad), "checksum": float(checksum)}


def _inputs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = 2 * np.pi * np.arange(n) / 200.0
    x = np.column_stack([-np.cos(p), np.cbrt(np.sin(p)), np.cbrt(np.cos(p)), np.cbrt(-np.sin(p))])
    u = 5.0 - 4.0 * np.cos(p) + 0.3 * np.sin(2 * p)
    theta = codegen_theta0()
    return theta, x, u


def codegen_theta0() -> np.ndarray:
    """The demo θ of the generated ``rbf_params.h`` (same start as the C harness)."""
    text = codegen.params_header(None, J)
    body = text.split("RBF_THETA0")[1].split("{")[1].split("}")[0]
    return np.array([float(v) for v in body.replace("\n", " ").split(",")])


def _time_python(fn, n: int, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(n)
        times.append((time.perf_counter() - t0) / n)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--python-calls", type=int, default=20_000)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()

    rows: dict[str, dict[str, float | str]] = {}
    feedforward: dict[str, dict[str, float]] = {}
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        variants = [
            ("C double -O2 (static)", "double", ["-O2"], False),
            ("C double -O3 -march=native (static)", "double", ["-O3", "-march=native"], False),
            ("C double -O2 (-fPIC .so)", "double", ["-O2"], True),
            ("C float -O2 (static)", "float", ["-O2"], False),
            ("C float -O3 -march=native (static)", "float", ["-O3", "-march=native"], False),
        ]
        exes = {label: _c_harness(work, p, f, sh) for label, p, f, sh in variants}
        for precision in ("double", "float"):
            exes[f"ff {precision}"] = _c_ff_harness(work, precision, ["-O2"])
        # rounds over all executables (each 1,000,000 calls), best per executable: the
        # variants see the same background load
        best: dict[str, dict[str, float]] = {}
        for _ in range(args.repeat):
            for label, exe in exes.items():
                res = _run_c(exe, args.calls, 1)
                if label not in best or res["ns_per_update"] < best[label]["ns_per_update"]:
                    best[label] = res
        for label, precision, flags, _ in variants:
            rows[label] = {
                **best[label],
                "precision": precision,
                "flags": " ".join(flags),
                "calls": args.calls,
                "rounds": args.repeat,
            }
        for precision in ("double", "float"):
            feedforward[f"C {precision} -O2 (static)"] = {
                "ns_per_call": best[f"ff {precision}"]["ns_per_update"],
                "calls": args.calls,
            }

    theta0, x, u = _inputs(1000)
    fun = update_law(J)
    n_py = args.python_calls

    def run_casadi(n: int) -> None:
        th = theta0
        for k in range(n):
            th = fun(th, x[k % 1000], u[k % 1000], ETA, LAM)[0]

    def run_numpy(n: int) -> None:
        th = theta0
        for k in range(n):
            th = numpy_update(th, x[k % 1000], u[k % 1000], ETA, LAM, n_hidden=J)[0]

    for label, fn in (("CasADi Function (Python)", run_casadi), ("numpy (Python)", run_numpy)):
        times = _time_python(fn, n_py, max(3, args.repeat // 2))
        rows[label] = {
            "ns_per_update": 1e9 * min(times),
            "median_ns": 1e9 * statistics.median(times),
            "calls": n_py,
        }
    numpy_ns = rows["numpy (Python)"]["ns_per_update"]
    d_ns = rows["C double -O2 (static)"]["ns_per_update"]
    f_ns = rows["C float -O2 (static)"]["ns_per_update"]
    targets = {
        "double_ns_max": 500.0,
        "float_ns_max": 250.0,
        "speedup_over_numpy_min": 100.0,
        "double_met": d_ns <= 500.0,
        "float_met": f_ns <= 250.0,
        "speedup_double": numpy_ns / d_ns,
        "speedup_float": numpy_ns / f_ns,
        "speedup_met": numpy_ns / d_ns >= 100.0 and numpy_ns / f_ns >= 100.0,
    }
    result = {
        "workload": {"n_hidden": J, "eta": list(ETA), "lam": list(LAM), "c_calls": args.calls},
        "paths": rows,
        "feedforward_c": feedforward,
        "targets": targets,
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "load_average_1min_at_start": load_before,
            "gcc": subprocess.run(
                ["gcc", "-dumpfullversion"], capture_output=True, text=True
            ).stdout.strip(),
        },
    }
    print(f"per-sample update law, J = {J} (4-{J}-1 network, {6 * J} parameters)")
    print(f"{'path':<38} {'ns/update':>10} {'vs numpy':>9}")
    for label, row in rows.items():
        ns = float(row["ns_per_update"])
        print(f"{label:<38} {ns:>10.1f} {numpy_ns / ns:>8.0f}x")
    for label, row in feedforward.items():
        print(f"feedforward {label:<26} {row['ns_per_call']:>10.1f}")
    print(
        f"targets: double <= 500 ns {'met' if targets['double_met'] else 'NOT met'}, "
        f"float <= 250 ns {'met' if targets['float_met'] else 'NOT met'}, >= 100x numpy "
        f"{'met' if targets['speedup_met'] else 'NOT met'} (Makefile default -O2, static)"
    )
    out = write_json(Path(args.out) / "bench_update_law.json", result, kind="benchmark")
    print(f"load average at start {load_before:.2f} on {os.cpu_count()} CPUs; wrote {out}")


if __name__ == "__main__":
    main()
