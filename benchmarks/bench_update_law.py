"""Per-sample online update law and feedforward: generated C vs. J exponentials vs. numpy.

Run: ``python benchmarks/bench_update_law.py [--calls 1000000] [--repeat 7] [--hidden 15]
[--out benchmarks/results]``. Prints a table and writes ``bench_update_law.json``.
``--hidden`` sets J, e.g. to the size ``reproduce`` chose (``training.n_hidden`` of its
``metrics.json``); the targets below are for J = 15.

Workload: the 4-J-1 network's (default the paper's 4-15-1) per-sample update (eqs. 15–21,
descent, projection, NaN guard), one call per sample with the parameters fed back (a
recursion, as in a control loop), inputs cycling through 1,000 precomputed samples; the
demo θ of ``rbf_params.h``.

* (a) generated C (``piezo_opt.codegen.generate``) in a compiled harness: the harness and
  the generated ``rbf_update.c`` compiled together into one static executable,
  ``--calls`` calls per round; double and float, with the Makefile's default flags
  (``-O2``) and with ``-O3 -march=native``; also the double code through the ``-fPIC``
  shared library called from the same harness; and, as the reference of the generator's
  post-processing, CasADi's code of :func:`~piezo_opt.learning.law.update_law` as CasADi
  writes it ("CasADi as written": the guarded law, inputs copied into locals, CasADi's
  statement order; only the precision handling and the ``fmin``/``fmax`` comparisons
  applied), same harness and flags; CasADi's ``map`` over the nodes
  (:func:`mapped_update_law`: per-node kernels in a serial loop, a loop a compiler could
  vectorise) and the law written by hand as loops over the nodes (``HAND_C``, not
  generated: what a loop-shaped code gives with the same flags), both checked against
  the generated code's θ trajectory (Σθ after the last round);
* (b) the CasADi ``Function`` called from Python (the SX virtual machine), numpy in/out;
* (c) a straightforward numpy implementation (:func:`piezo_opt.learning.law.numpy_update`);
* where valgrind is installed, the instructions executed per call of each ``-O2`` build
  (callees such as ``exp`` included; callgrind, ``--instruction-calls`` calls): a count
  the machine's load does not change;
* the generated feedforward (``rbf_feedforward``, raw features in), the other per-sample
  call of a controller;
* the generated memory feedforward (``memory_feedforward``, docs/design.md §9: the linear
  tail over 8 play operators, alone and with a residual network of J nodes), raw features
  in, the play states updated in place; the tail's coefficients are a least-squares fit to
  a synthetic table on the Table III sines, the residual network has the demo θ (the cost
  does not depend on the values).

References measured in the same run: numpy (c), and **the J exponentials alone** — a
harness of the same shape that calls ``exp`` (``expf`` in float) on J precomputed
arguments per call (the update's own exponent arguments −‖x − C_j‖²/(2 b_j²) at θ0),
compiled with the same flags. Every C figure is printed as ns and as a ratio to the
exponentials of its precision.

Rounds: all executables run in turn, ``--repeat`` rounds; the table gives the minimum and
the median over rounds (another job on this 2-CPU machine slows everything by 10–30 %;
the JSON records the load average at the start).

Also reported: the ``.text`` size (bytes, ``size``) of each generated object compiled with
``-O2`` (and, where ``arm-none-eabi-gcc`` is installed, of the float objects for
Cortex-M4F: Thumb-2, single-precision FPU), and the operation count per call, counted from
the generated CasADi function's algorithm (``rbf_update``:
:func:`~piezo_opt.learning.law.unguarded_update_law`) (``Function.instruction_id`` over
``n_instructions``, by op type): ``flops`` = ADD, SUB, MUL, DIV, INV, SQ, TWICE, NEG;
``compare_select`` = FABS, LT, LE, EQ, NOT, FMIN, FMAX, IF_ELSE_ZERO; ``math_calls`` = EXP,
ASINH, POW, ….

Targets (J = 15, -O2, static): update ≤ 150 ns double and ≤ 105 ns float and
≤ 2× the J exponentials of the same precision; feedforward ≤ 100 ns double, ≤ 70 ns float.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from piezo_opt import codegen
from piezo_opt.codegen import csource
from piezo_opt.io import write_json
from piezo_opt.learning.law import (
    feedforward_function,
    numpy_update,
    unguarded_update_law,
    update_law,
)
from piezo_opt.models.memory import MEMORY_FRACTIONS, MemoryRBFNetwork
from piezo_opt.models.network import RBFNetwork
from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.signals import trajectories
from piezo_opt.toolchain import inline_minmax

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
%(header)s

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
  const casadi_real* arg[%(sz_arg)s];
  casadi_real* res[%(sz_res)s];
  static casadi_real work[%(sz_w)s + 1];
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
      rbf_update(arg, res, 0, work, 0);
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


HARNESS_MEM = r"""
#include <stdio.h>
#include <stdlib.h>
#include <math.h>
#include <time.h>
#include "rbf_config.h"
#include "memory_params.h"
#include "memory_feedforward.h"

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char** argv) {
  long n = argc > 1 ? atol(argv[1]) : 1000000L, k;
  int repeat = argc > 2 ? atoi(argv[2]) : 7, r, i;
  static rbf_real Xs[1000][RBF_N_FEATURES];
  rbf_real z[MEMORY_N_PLAY], u_ff;
  double best = 1e30, sum = 0;
  const casadi_real* arg[MEMORY_SZ_ARG];
  casadi_real* res[MEMORY_SZ_RES];
  for (k = 0; k < 1000; ++k) {
    double w = 6.283185307179586 * 100.0, t = k / 20000.0;
    Xs[k][0] = (rbf_real)(50.0 - 40.0 * cos(w * t));
    Xs[k][1] = (rbf_real)(40.0 * w * sin(w * t));
    Xs[k][2] = (rbf_real)(40.0 * w * w * cos(w * t));
    Xs[k][3] = (rbf_real)(-40.0 * w * w * w * sin(w * t));
  }
  arg[1] = z; arg[2] = MEMORY_COEF; arg[3] = MEMORY_TAIL_SCALING; arg[4] = MEMORY_THRESHOLDS;
#if MEMORY_N_HIDDEN > 0
  arg[5] = MEMORY_SCALING; arg[6] = MEMORY_THETA;
#endif
  res[0] = &u_ff; res[1] = z;
  for (r = 0; r < repeat; ++r) {
    double t0, dt;
    for (i = 0; i < MEMORY_N_PLAY; ++i) z[i] = Xs[0][0];
    t0 = now_s();
    for (k = 0; k < n; ++k) {
      arg[0] = Xs[k %% 1000];
      memory_feedforward(arg, res, 0, 0, 0);
      sum += u_ff;
    }
    dt = now_s() - t0;
    if (dt / n < best) best = dt / n;
  }
  printf("%%.3f 0 %%.9g\n", 1e9 * best, sum);
  return 0;
}
"""


HARNESS_EXP = r"""
#include <stdio.h>
#include <stdlib.h>
#include <math.h>
#include <time.h>
#include "rbf_config.h"
#include "rbf_params.h"

#define N_DATA 1000
void rbf_exps(const rbf_real* a, rbf_real* out);
static rbf_real xs[N_DATA][RBF_N_FEATURES], args[N_DATA][RBF_N_HIDDEN];

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char** argv) {
  long n = argc > 1 ? atol(argv[1]) : 1000000L, k;
  int repeat = argc > 2 ? atoi(argv[2]) : 7, r, i, j;
  rbf_real out[RBF_N_HIDDEN];
  double best = 1e30, sum = 0;
  for (k = 0; k < N_DATA; ++k) {
    double p = 6.283185307179586 * k / 200.0;
    xs[k][0] = (rbf_real)(-cos(p)); xs[k][1] = (rbf_real)cbrt(sin(p));
    xs[k][2] = (rbf_real)cbrt(cos(p)); xs[k][3] = (rbf_real)cbrt(-sin(p));
    for (j = 0; j < RBF_N_HIDDEN; ++j) {
      double q = 0, b = (double)RBF_THETA0[4 * RBF_N_HIDDEN + j];
      for (i = 0; i < RBF_N_FEATURES; ++i) {
        double d = (double)xs[k][i] - (double)RBF_THETA0[4 * j + i];
        q += d * d;
      }
      args[k][j] = (rbf_real)(-q / (2.0 * b * b));
    }
  }
  for (r = 0; r < repeat; ++r) {
    double t0 = now_s(), dt;
    for (k = 0; k < n; ++k) {
      rbf_exps(args[k %% N_DATA], out);
      sum += (double)out[0];
    }
    dt = now_s() - t0;
    if (dt / n < best) best = dt / n;
  }
  printf("%%.3f 0 %%.9g\n", 1e9 * best, sum);
  return 0;
}
"""


EXPS_C = r"""
#include <math.h>
#include "rbf_config.h"
#ifdef RBF_FLOAT_MATH
#include "rbf_float_math.h"
#endif
void rbf_exps(const rbf_real* a, rbf_real* out) {
  int j;
  for (j = 0; j < RBF_N_HIDDEN; ++j) out[j] = exp(a[j]);
}
"""


def _build_dir(workdir: Path, tag: str, precision: str, flags: list[str]) -> Path:
    """The folder of one executable: its kind, precision and flags in the name (unique)."""
    return workdir / f"{tag}_{precision}_{'_'.join(f.strip('-') for f in flags)}"


def _link(out: Path, name: str, sources: list[str], flags: list[str], defs: list[str]) -> Path:
    """Compile ``sources`` (file names in ``out``) into the static executable ``out/name``."""
    exe = out / name
    cmd = ["gcc", *flags, *defs, "-I", str(out), "-o", str(exe)]
    subprocess.run([*cmd, *(str(out / f) for f in sources), "-lm"], check=True)
    return exe


def _c_exp_harness(workdir: Path, precision: str, flags: list[str]) -> Path:
    """Compile the J-exponentials reference with its timing harness; return the executable."""
    out = _build_dir(workdir, "exp", precision, flags)
    codegen.generate(out, n_hidden=J, precision=precision)
    (out / "bench_exp.c").write_text(HARNESS_EXP % {})
    (out / "exps.c").write_text(EXPS_C)
    defs = ["-DRBF_FLOAT_MATH"] if precision == "float" else []
    return _link(out, "bench_exp", ["bench_exp.c", "exps.c"], flags, defs)


def _c_ff_harness(workdir: Path, precision: str, flags: list[str]) -> Path:
    """Compile the feedforward with its timing harness; return the executable."""
    out = _build_dir(workdir, "ff", precision, flags)
    codegen.generate(out, n_hidden=J, precision=precision)
    (out / "bench_ff.c").write_text(HARNESS_FF % {})
    return _link(out, "bench_ff", ["bench_ff.c", "rbf_feedforward.c"], flags, [])


def memory_model(n_hidden: int) -> MemoryRBFNetwork:
    """A memory model for timing: a tail fitted to a synthetic table, the demo θ residual.

    The tail's 8 play operators are fitted (least squares) to ``0.1 r + 0.05 + 1e-5 v``
    (V) on one period of each Table III sine; ``n_hidden`` > 0 adds a residual network with
    the demo θ of ``rbf_params.h`` and the 100 Hz sine's feature scaling.
    """
    trajs = [trajectories.sine(f, n_periods=1) for f in TABLE3_FREQS_HZ]
    tables = [0.1 * t.r + 0.05 + 1e-5 * t.v for t in trajs]
    tail = MemoryRBFNetwork(0).fit(trajs, tables)
    if n_hidden == 0:
        return tail
    scaler = FeatureScaler.from_data(trajectories.sine(100.0, n_periods=1).features())
    net = RBFNetwork.from_theta(codegen_theta0(n_hidden), scaler, n_hidden=n_hidden)
    params = {k: list(v) if isinstance(v, tuple) else v for k, v in tail.get_params().items()}
    params["n_hidden"] = n_hidden
    return MemoryRBFNetwork.from_dict(
        {"hyper_parameters": params, "tail": tail.tail_.to_dict(), "network": net.to_dict()}
    )


def _c_mem_harness(workdir: Path, precision: str, flags: list[str], n_hidden: int) -> Path:
    """Compile the memory feedforward with its timing harness; return the executable."""
    out = _build_dir(workdir, f"mem{n_hidden}", precision, flags)
    codegen.generate(out, precision=precision, model=memory_model(n_hidden))
    (out / "bench_mem.c").write_text(HARNESS_MEM % {})
    return _link(out, "bench_mem", ["bench_mem.c", "memory_feedforward.c"], flags, [])


def _casadi_as_written(out: Path, precision: str) -> None:
    """Replace ``rbf_update.c`` by CasADi's code of :func:`update_law` as CasADi writes it.

    The reference of the generator's own post-processing: the guarded law, inputs copied
    into locals, statements in CasADi's order; only the precision's types, literals and
    math calls and the comparisons for ``fmin``/``fmax`` (as the generator does).
    """
    _write_casadi_code(update_law(J, name="rbf_update"), out, precision, with_header=True)


def _write_casadi_code(fun: ca.Function, out: Path, precision: str, with_header: bool) -> None:
    """Write CasADi's code of ``fun`` as ``out/rbf_update.c`` with only the precision's
    types, literals and math calls and the comparisons for ``fmin``/``fmax``."""
    opts: dict[str, object] = {"with_header": with_header, "static_aux": True}
    if precision == "float":
        opts.update(casadi_real="float", casadi_int="int")
    cg = ca.CodeGenerator("rbf_update.c", opts)
    cg.add(fun)
    cg.generate(str(out) + os.sep)
    source = inline_minmax((out / "rbf_update.c").read_text())
    if precision == "float":
        source = source.replace(
            "#include <math.h>", '#include <math.h>\n#include "rbf_float_math.h"'
        )
        source = csource.float_literals(source)
    (out / "rbf_update.c").write_text(csource.PRAGMA + source)


HAND_C = r"""
/* The update law written by hand as loops over the nodes (not generated): the reference
 * of what a loop-shaped code gives with the same compiler flags. The same operations as
 * piezo_opt.learning.law's unguarded law and the generated entry's guard. */
#include <math.h>
#include "rbf_config.h"
#ifdef RBF_FLOAT_MATH
#include "rbf_float_math.h"
#endif
#define J RBF_N_HIDDEN
typedef rbf_real R;
int rbf_update(const R** arg, R** res, long long* iw, R* work, int mem) {
  const R *th = arg[0], *x = arg[1], *eta = arg[3], *lam = arg[4];
  const R u = arg[2][0], S = (R)5.9604644775390625e-08;
  const R *C = th, *b = th + 4 * J, *w = th + 5 * J;
  R *out = res[0];
  R d0[J], d1[J], d2[J], d3[J], a[J], h[J], r2[J], qb[J];
  R un = 0, e, el0, el1, el2, ew, fin = 0, fin_in, st, unc;
  int j;
  (void)iw; (void)work; (void)mem;
  for (j = 0; j < J; ++j) {
    R t0 = x[0] - C[4 * j], t1 = x[1] - C[4 * j + 1];
    R t2 = x[2] - C[4 * j + 2], t3 = x[3] - C[4 * j + 3];
    R q = (t0 * t0 + t1 * t1) + (t2 * t2 + t3 * t3), r = 1 / b[j], rr = r * r;
    d0[j] = t0; d1[j] = t1; d2[j] = t2; d3[j] = t3;
    r2[j] = rr; qb[j] = (q * rr) * b[j]; a[j] = (R)-0.5 * (q * rr);
  }
  for (j = 0; j < J; ++j) h[j] = exp(a[j]);
  for (j = 0; j < J; ++j) un += w[j] * h[j];
  e = u - un;
  el0 = eta[0] * lam[0]; el1 = eta[1] * lam[1]; el2 = eta[2] * lam[2]; ew = eta[2] * e;
  for (j = 0; j < J; ++j) {
    R s = e * (w[j] * h[j]) * r2[j], sc = eta[0] * s;
    R c0 = C[4 * j] - (el0 * C[4 * j] - sc * d0[j]);
    R c1 = C[4 * j + 1] - (el0 * C[4 * j + 1] - sc * d1[j]);
    R c2 = C[4 * j + 2] - (el0 * C[4 * j + 2] - sc * d2[j]);
    R c3 = C[4 * j + 3] - (el0 * C[4 * j + 3] - sc * d3[j]);
    R bb = b[j] - (el1 * b[j] - (eta[1] * s) * qb[j]);
    R ww = w[j] - (el2 * w[j] - ew * h[j]);
    fin += ((c0 * S + c1 * S) + (c2 * S + c3 * S)) + (bb * S + ww * S);
    out[4 * j] = c0; out[4 * j + 1] = c1; out[4 * j + 2] = c2; out[4 * j + 3] = c3;
    bb = bb > (R)RBF_B_MIN ? bb : (R)RBF_B_MIN;
    out[4 * J + j] = bb < (R)RBF_B_MAX ? bb : (R)RBF_B_MAX;
    out[5 * J + j] = ww;
  }
  fin_in = ((x[0] + x[1]) + (x[2] + x[3]) + u + (eta[0] + eta[1] + eta[2])
            + (lam[0] + lam[1] + lam[2])) * S;
  fin += un * S;
  st = fabs(fin_in) < (R)INFINITY ? (fabs(fin) < (R)INFINITY ? 0 : 2) : 1;
  unc = un > (R)RBF_U_MIN_V ? un : (R)RBF_U_MIN_V;
  unc = unc < (R)RBF_U_MAX_V ? unc : (R)RBF_U_MAX_V;
  res[1][0] = fabs(un) < (R)INFINITY ? unc : 0;
  res[2][0] = st;
  if (st != 0) for (j = 0; j < 6 * J; ++j) out[j] = th[j];
  return 0;
}
"""


def mapped_update_law(n_hidden: int) -> ca.Function:
    """The per-sample law built with CasADi's ``map`` over the nodes.

    Two per-node SX kernels — the forward pass (d, 1/b², ‖x − C_j‖²/b, h, w h) and the
    step (C⁺, b⁺ clipped, w⁺, the scaled finiteness sum) — mapped serially over the J
    nodes (CasADi writes a loop calling each kernel), with U_n and the finiteness sum as
    map reductions. The same operations as
    :func:`~piezo_opt.learning.law.unguarded_update_law` (``status``, U_n saturation);
    the harness checks its θ trajectory against the generated code's (checksum).
    """
    nf, s_fin = 4, 2.0**-24
    c, b, w, x = ca.SX.sym("c", nf), ca.SX.sym("b"), ca.SX.sym("w"), ca.SX.sym("x", nf)
    d = x - c
    q = (d[0] * d[0] + d[1] * d[1]) + (d[2] * d[2] + d[3] * d[3])
    r2 = (1 / b) * (1 / b)
    h = ca.exp(-0.5 * (q * r2))
    fwd = ca.Function("node_forward", [c, b, w, x], [d, r2, (q * r2) * b, h, w * h])
    dd, r2s, qb, hs = ca.SX.sym("d", nf), ca.SX.sym("r2"), ca.SX.sym("qb"), ca.SX.sym("h")
    e, eta, lam = ca.SX.sym("e"), ca.SX.sym("eta", 3), ca.SX.sym("lam", 3)
    s = e * (w * hs) * r2s
    c_n = c - (eta[0] * lam[0] * c - (eta[0] * s) * dd)
    b_n = b - (eta[1] * lam[1] * b - (eta[1] * s) * qb)
    w_n = w - (eta[2] * lam[2] * w - (eta[2] * e) * hs)
    fin = ((c_n[0] * s_fin + c_n[1] * s_fin) + (c_n[2] * s_fin + c_n[3] * s_fin)) + (
        b_n * s_fin + w_n * s_fin
    )
    step = ca.Function(
        "node_step",
        [c, b, w, dd, r2s, qb, hs, e, eta, lam],
        [c_n, ca.fmin(ca.fmax(b_n, 0.05), 2.0), w_n, fin],
    )
    j = n_hidden
    fwd_map = fwd.map("forward_map", "serial", j, [3], [4])
    step_map = step.map("step_map", "serial", j, [7, 8, 9], [3])
    th, xm, um = ca.MX.sym("theta", 6 * j), ca.MX.sym("x", nf), ca.MX.sym("u")
    etam, lamm = ca.MX.sym("eta", 3), ca.MX.sym("lam", 3)
    cm, bm, wm = ca.reshape(th[: 4 * j], nf, j), th[4 * j : 5 * j].T, th[5 * j :].T
    d_m, r2_m, qb_m, h_m, u_n = fwd_map(cm, bm, wm, xm)
    c_n, b_n, w_n, fin = step_map(cm, bm, wm, d_m, r2_m, qb_m, h_m, um - u_n, etam, lamm)
    ok_in = ca.fabs(ca.sum1(ca.vertcat(xm, um, etam, lamm) * s_fin)) < math.inf
    ok_out = ca.fabs(fin + u_n * s_fin) < math.inf
    status = ca.if_else(ok_in, ca.if_else(ok_out, 0.0, 2.0), 1.0)
    u_sat = ca.if_else(ca.fabs(u_n) < math.inf, ca.fmin(ca.fmax(u_n, 0.0), 10.0), 0.0)
    theta_next = ca.vertcat(ca.vec(c_n), b_n.T, w_n.T)
    return ca.Function("rbf_update", [th, xm, um, etam, lamm], [theta_next, u_sat, status])


def _replace_update(out: Path, kind: str, precision: str) -> dict[str, str]:
    """Put the ``kind`` variant's ``rbf_update.c`` in ``out``; return the harness sizes."""
    sizes = {
        "sz_arg": "RBF_UPDATE_SZ_ARG",
        "sz_res": "RBF_UPDATE_SZ_RES",
        "sz_w": "RBF_UPDATE_SZ_W",
        "header": '#include "rbf_update.h"',
    }
    if kind == "as_written":
        _casadi_as_written(out, precision)
    elif kind == "hand":
        (out / "rbf_update.c").write_text(HAND_C)
        sizes["header"] = (
            "int rbf_update(const casadi_real** arg, casadi_real** res, long long* iw, "
            "casadi_real* w, int mem);"
        )
    elif kind == "mapped":
        fun = mapped_update_law(J)
        _write_casadi_code(fun, out, precision, with_header=False)
        int_t = "int" if precision == "float" else "long long int"
        sizes = {
            "sz_arg": str(fun.sz_arg()),
            "sz_res": str(fun.sz_res()),
            "sz_w": str(fun.sz_w()),
            "header": (
                f"int rbf_update(const casadi_real** arg, casadi_real** res, {int_t}* iw, "
                "casadi_real* w, int mem);"
            ),
        }
    return sizes


def _c_harness(
    workdir: Path, precision: str, flags: list[str], shared: bool, kind: str = "update"
) -> Path:
    """Generate the code (``kind``: the generator's, CasADi as written, CasADi ``map`` or
    hand-written loops), compile it with the timing harness; return the executable."""
    out = _build_dir(workdir, kind + ("_so" if shared else ""), precision, flags)
    codegen.generate(out, n_hidden=J, precision=precision)
    sizes = _replace_update(out, kind, precision)
    src = HARNESS % {
        "eta": ", ".join(map(str, ETA)),
        "lam": ", ".join(map(str, LAM)),
        **sizes,
    }
    (out / "bench.c").write_text(src)
    defs = ["-DRBF_FLOAT_MATH"] if precision == "float" and kind == "hand" else []
    if not shared:
        return _link(out, "bench", ["bench.c", "rbf_update.c"], flags, defs)
    exe, lib = out / "bench", out / "librbf_update.so"
    cc = ["gcc", *flags, *defs, "-I", str(out)]
    subprocess.run(
        [*cc, "-fPIC", "-shared", "-o", str(lib), str(out / "rbf_update.c"), "-lm"], check=True
    )
    subprocess.run(
        [*cc, "-o", str(exe), str(out / "bench.c"), str(lib), f"-Wl,-rpath,{out}", "-lm"],
        check=True,
    )
    return exe


#: the entry symbol each kind of executable calls once per sample
_SYMBOL = {
    "update": "rbf_update",
    "as_written": "rbf_update",
    "mapped": "rbf_update",
    "hand": "rbf_update",
    "feedforward": "rbf_feedforward",
    "memory0": "memory_feedforward",
    "memoryJ": "memory_feedforward",
    "exp": "rbf_exps",
}


def instructions_per_call(exe: Path, symbol: str, calls: int) -> float:
    """Instructions executed per call of ``symbol``, its callees included (callgrind).

    Runs ``exe`` for ``calls`` calls under ``valgrind --tool=callgrind`` with collection
    on only inside ``symbol`` (``--toggle-collect``): the program total over the calls.
    Load-independent, unlike the timings; needs valgrind (code without AVX-512).
    """
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        subprocess.run(
            [
                "valgrind",
                "--tool=callgrind",
                f"--callgrind-out-file={out}",
                f"--toggle-collect={symbol}",
                str(exe),
                str(calls),
                "1",
            ],
            check=True,
            capture_output=True,
        )
        for line in out.read_text().splitlines():
            if line.startswith("totals:") or line.startswith("summary:"):
                return int(line.split()[1]) / calls
    raise RuntimeError(f"no instruction total in callgrind's output for {exe}")


#: the update-law variants timed in the update harness
_UPDATE_KINDS = ("update", "as_written", "mapped", "hand")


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


def codegen_theta0(n_hidden: int | None = None) -> np.ndarray:
    """The demo θ of the generated ``rbf_params.h`` (same start as the C harness)."""
    text = codegen.params_header(None, J if n_hidden is None else n_hidden)
    body = text.split("RBF_THETA0")[1].split("{")[1].split("}")[0]
    return np.array([float(v) for v in body.replace("\n", " ").split(",")])


def _time_python(fn, n: int, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(n)
        times.append((time.perf_counter() - t0) / n)
    return times


_FLOPS = ("ADD", "SUB", "MUL", "DIV", "INV", "SQ", "TWICE", "NEG")
_COMPARE = ("FABS", "LT", "LE", "EQ", "NE", "NOT", "FMIN", "FMAX", "IF_ELSE_ZERO")
_NOT_COUNTED = ("INPUT", "OUTPUT", "CONST", "PARAMETER")


def operation_counts(fun: ca.Function) -> dict[str, object]:
    """Operations per call of an SX function, counted from its algorithm by op type."""
    names = {getattr(ca, n): n[3:] for n in dir(ca) if n.startswith("OP_")}
    by_op: dict[str, int] = {}
    for k in range(fun.n_instructions()):
        op = names.get(fun.instruction_id(k), str(fun.instruction_id(k)))
        by_op[op] = by_op.get(op, 0) + 1
    flops = sum(by_op.get(op, 0) for op in _FLOPS)
    compare = sum(by_op.get(op, 0) for op in _COMPARE)
    calls = {op: n for op, n in by_op.items() if op not in (*_FLOPS, *_COMPARE, *_NOT_COUNTED)}
    return {"flops": flops, "compare_select": compare, "math_calls": calls, "by_op": by_op}


#: Cortex-M4F flags of the float code-size figure (arm-none-eabi-gcc, where installed)
CORTEX_M4F = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]


def text_bytes(source: Path, precision: str, target: str = "x86") -> int:
    """``.text`` size (bytes, Berkeley ``size``) of ``source`` compiled with ``-O2 -c``.

    ``target`` 'x86' uses the system gcc; 'cortex-m4f' uses ``arm-none-eabi-gcc`` with
    :data:`CORTEX_M4F` (Thumb-2 code, single-precision FPU).
    """
    obj = source.with_suffix(f".{precision}.{target}.o")
    cc, size, flags = ("gcc", "size", [])
    if target == "cortex-m4f":
        cc, size, flags = ("arm-none-eabi-gcc", "arm-none-eabi-size", CORTEX_M4F)
    include = ["-I", str(source.parent)]
    subprocess.run([cc, "-O2", *flags, *include, "-c", str(source), "-o", str(obj)], check=True)
    out = subprocess.run([size, str(obj)], check=True, capture_output=True, text=True)
    return int(out.stdout.splitlines()[1].split()[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--python-calls", type=int, default=20_000)
    parser.add_argument("--hidden", type=int, default=15, help="hidden nodes J (default 15)")
    parser.add_argument(
        "--instruction-calls",
        type=int,
        default=20_000,
        help="calls counted under callgrind where valgrind is installed (0: skip)",
    )
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    global J  # every measurement below reads the network size from here
    J = args.hidden

    load_before = os.getloadavg()[0]
    variants = [
        ("C double -O2 (static)", "update", "double", ["-O2"], False),
        ("C double -O2, CasADi as written", "as_written", "double", ["-O2"], False),
        (
            "C double -O3 -march=native (static)",
            "update",
            "double",
            ["-O3", "-march=native"],
            False,
        ),
        ("C double -O2 (-fPIC .so)", "update", "double", ["-O2"], True),
        ("C double -O2, CasADi map over nodes", "mapped", "double", ["-O2"], False),
        ("C double -O2, hand-written loops", "hand", "double", ["-O2"], False),
        (
            "C double -O3 -march=native, hand loops",
            "hand",
            "double",
            ["-O3", "-march=native"],
            False,
        ),
        ("C float -O2 (static)", "update", "float", ["-O2"], False),
        ("C float -O2, CasADi as written", "as_written", "float", ["-O2"], False),
        ("C float -O3 -march=native (static)", "update", "float", ["-O3", "-march=native"], False),
        ("C float -O2, CasADi map over nodes", "mapped", "float", ["-O2"], False),
        ("C float -O2, hand-written loops", "hand", "float", ["-O2"], False),
        ("C float -O3 -march=native, hand loops", "hand", "float", ["-O3", "-march=native"], False),
        ("feedforward C double -O2 (static)", "feedforward", "double", ["-O2"], False),
        ("feedforward C float -O2 (static)", "feedforward", "float", ["-O2"], False),
        ("memory tail C double -O2 (static)", "memory0", "double", ["-O2"], False),
        ("memory tail C float -O2 (static)", "memory0", "float", ["-O2"], False),
        (f"memory tail+{J} C double -O2 (static)", "memoryJ", "double", ["-O2"], False),
        (f"memory tail+{J} C float -O2 (static)", "memoryJ", "float", ["-O2"], False),
        (f"{J} exp, C double -O2 (reference)", "exp", "double", ["-O2"], False),
        (f"{J} expf, C float -O2 (reference)", "exp", "float", ["-O2"], False),
        (f"{J} exp, C double -O3 -march=native", "exp", "double", ["-O3", "-march=native"], False),
        (f"{J} expf, C float -O3 -march=native", "exp", "float", ["-O3", "-march=native"], False),
    ]
    code: dict[str, dict[str, object]] = {}
    rounds: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        exes = {}
        for label, kind, precision, flags, shared in variants:
            if kind in _UPDATE_KINDS:
                exes[label] = _c_harness(work, precision, flags, shared, kind)
            elif kind == "feedforward":
                exes[label] = _c_ff_harness(work, precision, flags)
            elif kind.startswith("memory"):
                exes[label] = _c_mem_harness(work, precision, flags, 0 if kind == "memory0" else J)
            else:
                exes[label] = _c_exp_harness(work, precision, flags)
        for precision in codegen.PRECISIONS:
            folder = work / f"size_{precision}"
            codegen.generate(folder, n_hidden=J, precision=precision)
            code[precision] = {
                f"{name}_text_bytes": text_bytes(folder / f"{name}.c", precision)
                for name in ("rbf_update", "rbf_feedforward")
            }
            folder = work / f"size_{precision}_as_written"
            codegen.generate(folder, n_hidden=J, precision=precision)
            _casadi_as_written(folder, precision)
            code[precision]["rbf_update_as_written_text_bytes"] = text_bytes(
                folder / "rbf_update.c", precision
            )
            for tag, j in (("memory_tail", 0), (f"memory_tail_{J}", J)):
                folder = work / f"size_{precision}_{tag}"
                codegen.generate(folder, precision=precision, model=memory_model(j))
                code[precision][f"{tag}_text_bytes"] = text_bytes(
                    folder / "memory_feedforward.c", precision
                )
        if shutil.which("arm-none-eabi-gcc") and shutil.which("arm-none-eabi-size"):
            arm: dict[str, object] = {"flags": " ".join(["-O2", *CORTEX_M4F])}
            for name, model, j in (
                ("rbf_update", None, J),
                ("rbf_feedforward", None, J),
                ("memory_tail", memory_model(0), 0),
                (f"memory_tail_{J}", memory_model(J), J),
            ):
                folder = work / f"arm_{name}"
                if model is None:
                    codegen.generate(folder, n_hidden=j, precision="float")
                else:
                    codegen.generate(folder, precision="float", model=model)
                stem = name if model is None else "memory_feedforward"
                arm[f"{name}_text_bytes"] = text_bytes(folder / f"{stem}.c", "float", "cortex-m4f")
            code["float_cortex_m4f"] = arm
        # rounds over all executables, each ``--calls`` calls: the variants see the same
        # background load; min and median over rounds
        checks: dict[str, dict[str, float]] = {}
        for _ in range(args.repeat):
            for label, exe in exes.items():
                res = _run_c(exe, args.calls, 1)
                rounds.setdefault(label, []).append(res["ns_per_update"])
                checks[label] = res
        # instructions per call, where valgrind runs (not the -march=native builds)
        instructions: dict[str, float] = {}
        if shutil.which("valgrind") and args.instruction_calls > 0:
            for label, kind, _precision, flags, shared in variants:
                if "-march=native" not in flags and not shared:
                    instructions[label] = instructions_per_call(
                        exes[label], _SYMBOL[kind], args.instruction_calls
                    )

    n_play = len(MEMORY_FRACTIONS)
    ops = {
        "rbf_update": operation_counts(unguarded_update_law(J)),
        "rbf_update_as_written": operation_counts(update_law(J)),
        "rbf_feedforward": operation_counts(feedforward_function(J)),
        "memory_tail": operation_counts(codegen.memory_feedforward_function(n_play)),
        f"memory_tail_{J}": operation_counts(codegen.memory_feedforward_function(n_play, J)),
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
        rounds[label] = [1e9 * t for t in _time_python(fn, n_py, max(3, args.repeat // 2))]

    def ref_label(label: str, precision: str) -> str:
        tuned = "-O3" in label
        if precision == "double":
            return f"{J} exp, C double " + ("-O3 -march=native" if tuned else "-O2 (reference)")
        return f"{J} expf, C float " + ("-O3 -march=native" if tuned else "-O2 (reference)")

    numpy_ns = min(rounds["numpy (Python)"])
    rows: dict[str, dict[str, object]] = {}
    for label, times in rounds.items():
        row: dict[str, object] = {
            "ns_min": min(times),
            "ns_median": statistics.median(times),
            "rounds": len(times),
            "vs_numpy": numpy_ns / min(times),
        }
        spec = next((v for v in variants if v[0] == label), None)
        if spec is not None:
            _, kind, precision, flags, shared = spec
            ref = ref_label(label, precision)
            row.update(
                kind=kind,
                precision=precision,
                flags=" ".join(flags),
                calls=args.calls,
                vs_exps=min(times) / min(rounds[ref]),
                exps_reference=ref,
                rejected=int(checks[label]["rejected"]),
                instructions_per_call=instructions.get(label),
                checksum=checks[label]["checksum"],
            )
            if kind in (*_UPDATE_KINDS, "feedforward"):
                row["ns_per_node"] = min(times) / J
            if kind in _UPDATE_KINDS:
                # the same θ trajectory as the generated code of this precision
                gen = f"C {precision} -O2 (static)"
                ref_sum = float(checks[gen]["checksum"])
                row["checksum_rel_diff"] = abs(float(checks[label]["checksum"]) - ref_sum) / abs(
                    ref_sum
                )
        else:
            row["calls"] = n_py
        rows[label] = row

    def ns(label: str) -> float:
        return float(rows[label]["ns_min"])

    def ratio(label: str) -> float:
        return float(rows[label]["vs_exps"])

    d, f = "C double -O2 (static)", "C float -O2 (static)"
    ffd, fff = "feedforward C double -O2 (static)", "feedforward C float -O2 (static)"
    targets = {
        "update_double_ns_max": 150.0,
        "update_float_ns_max": 105.0,
        "update_vs_exps_max": 2.0,
        "feedforward_double_ns_max": 100.0,
        "feedforward_float_ns_max": 70.0,
        "update_double_met": ns(d) <= 150.0,
        "update_float_met": ns(f) <= 105.0,
        "update_vs_exps_met": ratio(d) <= 2.0 and ratio(f) <= 2.0,
        "feedforward_double_met": ns(ffd) <= 100.0,
        "feedforward_float_met": ns(fff) <= 70.0,
    }
    result = {
        "workload": {"n_hidden": J, "eta": list(ETA), "lam": list(LAM), "c_calls": args.calls},
        "paths": rows,
        "code_size": code,
        "operations_per_call": ops,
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
    print(f"per-sample update law and feedforward, J = {J} (4-{J}-1 network, {6 * J} parameters)")
    print(
        f"{'path':<38} {'ns min':>9} {'median':>9} {'ns/node':>8} {'vs J exp':>9} "
        f"{'vs numpy':>9} {'instr.':>7}"
    )
    for label, row in rows.items():
        per_node = f"{row['ns_per_node']:8.2f}" if "ns_per_node" in row else " " * 8
        vs_exp = f"{row['vs_exps']:8.2f}x" if "vs_exps" in row else " " * 9
        n_instr = row.get("instructions_per_call")
        instr = f"{n_instr:7.0f}" if n_instr is not None else ""
        print(
            f"{label:<38} {row['ns_min']:>9.1f} {row['ns_median']:>9.1f} {per_node} {vs_exp} "
            f"{row['vs_numpy']:>8.0f}x {instr}"
        )
    worst = {
        p: max(
            float(r["checksum_rel_diff"])
            for r in rows.values()
            if r.get("precision") == p and "checksum_rel_diff" in r
        )
        for p in codegen.PRECISIONS
    }
    print(
        "update variants: Σθ after the last round agrees with the generated code's to "
        + ", ".join(f"{v:.1e} ({p})" for p, v in worst.items())
        + " relative"
    )
    for name in ops:
        o = ops[name]
        sizes = ", ".join(f"{p} {code[p][f'{name}_text_bytes']} B" for p in codegen.PRECISIONS)
        arm_bytes = code.get("float_cortex_m4f", {}).get(f"{name}_text_bytes")
        if arm_bytes is not None:
            sizes += f", float Cortex-M4F {arm_bytes} B"
        print(
            f"{name}: {o['flops']} flops, {o['compare_select']} compare/select, "
            f"math calls {o['math_calls']} per call; .text (-O2) {sizes}"
        )
    print(
        "targets: update <= 150 ns double "
        f"{'met' if targets['update_double_met'] else 'NOT met'}, <= 105 ns float "
        f"{'met' if targets['update_float_met'] else 'NOT met'}, <= 2x the J exponentials "
        f"{'met' if targets['update_vs_exps_met'] else 'NOT met'}; feedforward <= 100 ns "
        f"double {'met' if targets['feedforward_double_met'] else 'NOT met'}, <= 70 ns float "
        f"{'met' if targets['feedforward_float_met'] else 'NOT met'} (-O2, static)"
    )
    out = write_json(Path(args.out) / "bench_update_law.json", result, kind="benchmark")
    print(f"load average at start {load_before:.2f} on {os.cpu_count()} CPUs; wrote {out}")


if __name__ == "__main__":
    main()
