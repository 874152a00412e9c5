"""C code of the memory feedforward: the symbolic step, generated files, gcc builds vs Python."""

import argparse
import json
import math
import shutil
import subprocess

import numpy as np
import pytest
from cortex_m import each_target, needs_arm_gcc, soft_float_double, undefined_symbols

from piezo_opt import codegen
from piezo_opt.cli.codegen import register as register_codegen
from piezo_opt.compiled import compile_function
from piezo_opt.learning.law import scaling_vector
from piezo_opt.models.memory import MemoryRBFNetwork, tail_step_function
from piezo_opt.signals import trajectories
from piezo_opt.signals.raster_scan import raster

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

STRICT = ["-O2", "-Wall", "-Wextra", "-Werror"]
PROMOTION = ["-O2", "-std=c99", "-Wall", "-Wextra", "-Wdouble-promotion", "-Werror"]
FS = 10_000.0

#: Double-precision libm functions the float build must never call.
DOUBLE_LIBM = {"exp", "log", "pow", "sqrt", "fabs", "fmin", "fmax", "asinh", "sinh", "cosh"}


def _training():
    """Three sines and synthetic tables (one period each) the tail cannot fit exactly."""
    trajs = [
        trajectories.sine(f, offset_um=50.0, amplitude_um=40.0, n_periods=3, fs_hz=FS)
        for f in (5.0, 20.0, 50.0)
    ]
    tables = []
    for t in trajs:
        n = round(t.period_s * t.fs_hz)
        r, v = t.r[-n:], t.v[-n:]
        tables.append(0.1 * r + 0.2 * np.tanh(v / 2000.0) ** 3 + 0.05)
    return trajs, tables


@pytest.fixture(scope="module")
def models():
    """A tail-only model (bounds 1–9 V, so that u_ff clips) and one with a J = 3 residual."""
    trajs, tables = _training()
    tail_only = MemoryRBFNetwork(0, output_bounds=(1.0, 9.0)).fit(trajs, tables)
    residual = MemoryRBFNetwork(3, samples_per_trajectory=200, max_iter=20).fit(trajs, tables)
    return {"tail": tail_only, "residual": residual}


#: The references run through the C code: a 50 Hz sine of 3 periods and a raster.
REFERENCES = {
    "sine50": trajectories.sine(50.0, n_periods=3),
    "raster25": raster(25.0, n_periods=2),
}


@pytest.fixture(scope="module")
def built(tmp_path_factory, models):
    """Double and float code of both models, each built by its Makefile with -Werror."""
    out = {}
    for name, model in models.items():
        for precision in codegen.PRECISIONS:
            folder = tmp_path_factory.mktemp(f"{name}_{precision}")
            gen = codegen.generate(folder, precision=precision, model=model)
            codegen.build(folder, cflags=STRICT)
            out[name, precision] = gen
    return out


def _extra(model):
    """The residual network's inputs [scaling, theta] of memory_feedforward (none for J = 0)."""
    net = model.network_
    return [] if net is None else [scaling_vector(net.scaler_), net.theta_]


def _run_function(fun, model, traj):
    """Run a memory_feedforward-shaped function over a trajectory, z started at r[0]."""
    tail = model.tail_
    X = traj.features()
    z = np.full(len(tail.thresholds_um), X[0, 0])
    u = np.empty(X.shape[0])
    for k in range(X.shape[0]):
        out = fun(X[k], z, tail.coef, tail.scaling, tail.thresholds_um, *_extra(model))
        u[k], z = float(out[0]), np.array(out[1]).ravel()
    return u


def test_tail_step_is_predict_sample_by_sample(models):
    tail = models["residual"].tail_
    fun = tail_step_function(len(tail.thresholds_um))
    assert fun.name_in() == ["X", "z", "coef", "scaling", "thresholds"]
    assert fun.name_out() == ["u_tail", "z_next"]
    for traj in REFERENCES.values():
        X = traj.features()
        z = np.full(len(tail.thresholds_um), X[0, 0])
        u, plays = [], []
        for k in range(X.shape[0]):
            out = fun(X[k], z, tail.coef, tail.scaling, tail.thresholds_um)
            z = np.array(out[1]).ravel()
            u.append(float(out[0]))
            plays.append(z)
        ref = tail.predict(traj)
        np.testing.assert_allclose(u, ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
        # z_next is the play operators' output, as play_features runs them
        np.testing.assert_array_equal(np.array(plays), tail.regressors(traj)[:, 7:15])
    with pytest.raises(ValueError, match="n_play"):
        tail_step_function(0)


@pytest.mark.parametrize("name", ["tail", "residual"])
def test_symbolic_memory_feedforward_is_the_python_feedforward(models, name):
    model = models[name]
    info = {"n_play": len(model.tail_.thresholds_um), "n_hidden": model.n_hidden}
    fun = codegen.memory_feedforward_function(
        info["n_play"],
        info["n_hidden"],
        compress=model.compress,
        output_bounds=model.output_bounds,
    )
    assert fun.n_in() == (5 if name == "tail" else 7)
    for traj in REFERENCES.values():
        u = _run_function(fun, model, traj)
        ref = model.feedforward(traj)
        assert np.max(np.abs(u - ref)) <= 1e-12
    if name == "tail":  # the bounds (1, 9) V are reached: the clip is exercised
        ref = model.feedforward(REFERENCES["raster25"])
        assert ref.min() == 1.0 or ref.max() == 9.0
        assert np.any(model.predict(REFERENCES["raster25"].features()) != ref)


def test_memory_feedforward_function_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n_play"):
        codegen.memory_feedforward_function(0)
    with pytest.raises(ValueError, match="n_hidden"):
        codegen.memory_feedforward_function(3, -1)
    with pytest.raises(ValueError, match="output_bounds"):
        codegen.memory_feedforward_function(3, output_bounds=(5.0, 1.0))


def test_generate_writes_the_memory_files(built, models):
    for name, model in models.items():
        gen = built[name, "double"]
        m, j = len(model.tail_.thresholds_um), model.n_hidden
        assert gen.memory == {"n_play": m, "n_hidden": j}
        for f in ("memory_feedforward.c", "memory_feedforward.h", "memory_params.h"):
            assert f in gen.files and (gen.out_dir / f).exists()
        assert gen.sizes["memory_feedforward"] == {
            "sz_arg": 5 if j == 0 else 7,
            "sz_res": 2,
            "sz_iw": 0,
            "sz_w": 0,
        }
        manifest = json.loads((gen.out_dir / "manifest.json").read_text())
        assert manifest["memory"] == {"n_play": m, "n_hidden": j}
        config = (gen.out_dir / "rbf_config.h").read_text()
        assert f"#define MEMORY_N_PLAY {m} " in config
        assert f"#define MEMORY_N_HIDDEN {j} " in config
        readme = (gen.out_dir / "README.md").read_text()
        assert "## Memory feedforward" in readme and "{" not in readme.split("## Memory")[0]
        assert "first reference sample" in readme and "z_next" in readme
        makefile = (gen.out_dir / "Makefile").read_text()
        assert "memory_feedforward.c" in makefile and "memory_example:" in makefile
    # the residual network is the network of the rbf_* files; the tail alone leaves demo values
    assert built["residual", "double"].has_model and built["residual", "double"].n_hidden == 3
    assert not built["tail", "double"].has_model


def test_memory_params_header_holds_the_model_exactly(built, models):
    def array(text, name):
        body = text.split(f" {name}[")[1].split("{")[1].split("}")[0]
        return np.array([float(v) for v in body.replace("\n", " ").split(",")])

    for name, model in models.items():
        text = (built[name, "double"].out_dir / "memory_params.h").read_text()
        tail = model.tail_
        np.testing.assert_array_equal(array(text, "MEMORY_COEF"), tail.coef)
        np.testing.assert_array_equal(array(text, "MEMORY_THRESHOLDS"), tail.thresholds_um)
        np.testing.assert_array_equal(array(text, "MEMORY_TAIL_SCALING"), tail.scaling)
        assert (" MEMORY_THETA[" in text) == (model.network_ is not None)
        if model.network_ is not None:
            np.testing.assert_array_equal(array(text, "MEMORY_THETA"), model.network_.theta_)
            np.testing.assert_array_equal(
                array(text, "MEMORY_SCALING"), scaling_vector(model.network_.scaler_)
            )
        assert text == codegen.memory_params_header(model)
    text = codegen.memory_params_header(models["residual"], "float")
    body = text.split(" MEMORY_THETA[")[1].split("{")[1].split("}")[0]
    assert all(v.strip().endswith("f") for v in body.split(","))


@pytest.mark.parametrize("name", ["tail", "residual"])
def test_double_library_matches_python_over_whole_references(built, models, name):
    loaded = codegen.load(built[name, "double"].out_dir)
    assert loaded.memory is not None
    for traj in REFERENCES.values():
        u = _run_function(loaded.memory, models[name], traj)
        assert np.max(np.abs(u - models[name].feedforward(traj))) <= 1e-12


HARNESS = r"""
#include <stdio.h>
#include "rbf_config.h"
#include "memory_feedforward.h"
#include "memory_params.h"
/* rows of X (4 values) on stdin; u_ff per row on stdout. z starts at the first row's r.
   argv[1] = "inplace": z_next = z, else a second buffer copied back. */
int main(int argc, char** argv) {
  int in_place = argc > 1, first = 1, i;
  rbf_real X[4], z[MEMORY_N_PLAY], z_next[MEMORY_N_PLAY], u_ff;
  const casadi_real* arg[MEMORY_SZ_ARG];
  casadi_real* res[MEMORY_SZ_RES];
  double v;
  (void)argv;
  arg[0] = X; arg[1] = z; arg[2] = MEMORY_COEF; arg[3] = MEMORY_TAIL_SCALING;
  arg[4] = MEMORY_THRESHOLDS;
#if MEMORY_N_HIDDEN > 0
  arg[5] = MEMORY_SCALING; arg[6] = MEMORY_THETA;
#endif
  res[0] = &u_ff; res[1] = in_place ? z : z_next;
  for (;;) {
    for (i = 0; i < 4; ++i) {
      if (scanf("%lf", &v) != 1) return 0;
      X[i] = (rbf_real)v;
    }
    if (first) {
      for (i = 0; i < MEMORY_N_PLAY; ++i) z[i] = X[0];
      first = 0;
    }
    memory_feedforward(arg, res, 0, 0, 0);
    if (!in_place)
      for (i = 0; i < MEMORY_N_PLAY; ++i) z[i] = z_next[i];
    printf("%.17g\n", (double)u_ff);
  }
}
"""


def _harness(folder, tmp_path):
    src = tmp_path / "harness.c"
    src.write_text(HARNESS)
    exe = tmp_path / "harness"
    proc = subprocess.run(
        [
            "gcc",
            *PROMOTION,
            "-I",
            str(folder),
            "-o",
            str(exe),
            str(src),
            str(folder / "memory_feedforward.c"),
            "-lm",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    return exe


def _run_harness(exe, X, *flags):
    rows = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in X) + "\n"
    proc = subprocess.run(
        [str(exe), *flags], input=rows, capture_output=True, text=True, check=True
    )
    return np.array([float(v) for v in proc.stdout.split()])


@pytest.mark.parametrize("precision", codegen.PRECISIONS)
@pytest.mark.parametrize("name", ["tail", "residual"])
def test_c_harness_matches_python_over_whole_references(built, models, tmp_path, name, precision):
    exe = _harness(built[name, precision].out_dir, tmp_path)
    model = models[name]
    for traj in REFERENCES.values():
        X = traj.features()
        ref = model.feedforward(traj)
        u = _run_harness(exe, X)
        assert u.shape == ref.shape
        # in place (z_next = z) gives the same bits as two buffers
        assert np.array_equal(_run_harness(exe, X, "inplace"), u)
        err = np.max(np.abs(u - ref))
        if precision == "double":
            assert err <= 1e-12
        else:
            assert err / np.max(np.abs(ref)) <= 1e-5


@pytest.mark.parametrize("precision", codegen.PRECISIONS)
def test_c_non_finite_position_gives_zero_and_leaves_the_play_states(built, tmp_path, precision):
    exe = _harness(built["residual", precision].out_dir, tmp_path)
    X = REFERENCES["sine50"].features()[:400]
    bad = [57, 58, 203, 371]  # NaN, +inf, -inf, NaN: two in a row, then single ones
    X_bad = X.copy()
    X_bad[bad, 0] = [np.nan, np.inf, -np.inf, np.nan]
    u_bad = _run_harness(exe, X_bad)
    assert np.all(u_bad[bad] == 0.0)
    keep = np.setdiff1d(np.arange(len(X)), bad)
    # the play states are held over the bad samples: the rest is the run without them
    assert np.array_equal(u_bad[keep], _run_harness(exe, X[keep]))
    assert np.array_equal(_run_harness(exe, X_bad, "inplace"), u_bad)


def _undefined_symbols(obj):
    out = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True, check=True)
    return {line.split()[-1].split("@")[0] for line in out.stdout.splitlines() if line.strip()}


@pytest.mark.parametrize("name", ["tail", "residual"])
def test_float_object_is_warning_free_and_calls_only_float_math(built, tmp_path, name):
    for precision in codegen.PRECISIONS:
        folder = built[name, precision].out_dir
        for stem in ("memory_feedforward", "memory_example"):
            obj = tmp_path / f"{stem}_{precision}.o"
            cmd = ["gcc", *PROMOTION, "-I", str(folder), "-c", str(folder / f"{stem}.c")]
            proc = subprocess.run(
                [*cmd, "-o", str(obj)],
                capture_output=True,
                text=True,
            )
            assert proc.returncode == 0 and proc.stderr == "", proc.stderr
        if shutil.which("nm") is None:
            continue
        syms = _undefined_symbols(tmp_path / f"memory_feedforward_{precision}.o")
        assert not syms & {"malloc", "calloc", "realloc", "free"}, syms
        if precision == "float":
            assert not syms & DOUBLE_LIBM, syms
            assert syms <= {"expf", "asinhf", "powf", "fabsf"}, syms
        else:
            assert syms <= {"exp", "asinh", "pow", "fabs"}, syms
        # the tail alone is arithmetic and comparisons only: no math library call
        if name == "tail":
            assert syms <= {"fabs", "fabsf"}, syms


@needs_arm_gcc
@each_target
@pytest.mark.parametrize("name", ["tail", "residual"])
def test_float_memory_feedforward_cross_compiles_for_cortex_m(built, tmp_path, name, target, flags):
    folder = built[name, "float"].out_dir
    obj = tmp_path / f"memory_feedforward_{target}.o"
    cmd = ["arm-none-eabi-gcc", *flags, *PROMOTION, "-I", str(folder)]
    proc = subprocess.run(
        [*cmd, "-c", str(folder / "memory_feedforward.c"), "-o", str(obj)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    syms = undefined_symbols(obj)
    # soft-float helpers (__aeabi_d*) would mean double arithmetic on the FPU-less path
    assert not soft_float_double(syms), syms
    assert not syms & DOUBLE_LIBM, syms
    assert not syms & {"malloc", "calloc", "realloc", "free"}, syms


def test_makefile_builds_and_runs_memory_example(built, models):
    for (name, precision), gen in built.items():
        exe = gen.out_dir / "memory_example"
        assert exe.exists() and (gen.out_dir / "main_example").exists()
        out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
        j = models[name].n_hidden
        assert f"8 play operators, {j} residual nodes, precision {precision}" in out
        assert "samples: 1200" in out
        rows = [line.split() for line in out.splitlines() if line[:6].strip().isdigit()]
        assert len(rows) == 3
        # the example's 50 Hz sine is REFERENCES["sine50"]: the same per-period extremes
        ref = models[name].feedforward(REFERENCES["sine50"]).reshape(3, -1)
        got = np.array([[float(v) for v in r[1:3]] for r in rows])
        tol = 1e-5 if precision == "double" else 1e-3
        np.testing.assert_allclose(got[:, 0], ref.min(axis=1), atol=tol)
        np.testing.assert_allclose(got[:, 1], ref.max(axis=1), atol=tol)


@pytest.mark.skipif(shutil.which("cmake") is None, reason="needs cmake")
def test_cmake_builds_memory_example(built, tmp_path):
    src = built["residual", "float"].out_dir
    subprocess.run(["cmake", "-S", str(src), "-B", str(tmp_path)], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(tmp_path)], check=True, capture_output=True)
    out = subprocess.run([str(tmp_path / "memory_example")], capture_output=True, text=True)
    assert out.returncode == 0 and "samples: 1200" in out.stdout


def test_build_without_make_builds_the_memory_code(models, tmp_path):
    codegen.generate(tmp_path, model=models["tail"])
    codegen.build(tmp_path, cflags=STRICT, use_make=False)
    assert (tmp_path / "memory_example").exists()
    loaded = codegen.load(tmp_path)
    traj = REFERENCES["sine50"]
    u = _run_function(loaded.memory, models["tail"], traj)
    assert np.max(np.abs(u - models["tail"].feedforward(traj))) <= 1e-12


def test_plain_model_after_a_memory_model_leaves_no_memory_files(models, tmp_path):
    codegen.generate(tmp_path, model=models["residual"])
    assert (tmp_path / "memory_params.h").exists()
    gen = codegen.generate(tmp_path, n_hidden=4)
    assert gen.memory is None
    for f in ("memory_feedforward.c", "memory_feedforward.h", "memory_params.h"):
        assert not (tmp_path / f).exists()
    assert "memory" not in (tmp_path / "Makefile").read_text()
    assert json.loads((tmp_path / "manifest.json").read_text())["memory"] is None
    codegen.build(tmp_path, cflags=STRICT)
    assert codegen.load(tmp_path).memory is None


def test_generate_refuses_an_unfitted_memory_model(tmp_path):
    with pytest.raises(RuntimeError, match="not fitted"):
        codegen.generate(tmp_path, model=MemoryRBFNetwork(0))


def _parser():
    parser = argparse.ArgumentParser(prog="piezo-opt")
    register_codegen(parser.add_subparsers(dest="command", required=True))
    return parser


def test_cli_codegen_with_a_memory_model(models, tmp_path, capsys):
    path = models["residual"].save(tmp_path / "memory.json")
    out = tmp_path / "code"
    args = _parser().parse_args(
        ["codegen", "--out", str(out), "--precision", "float", "--model", str(path), "--build"]
    )
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "J = 3, float, trained model" in text
    assert "memory feedforward: 8 play operators, 3 residual nodes" in text
    assert (out / "memory_example").exists()
    loaded_manifest = json.loads((out / "manifest.json").read_text())
    assert loaded_manifest["memory"] == {"n_play": 8, "n_hidden": 3}
    # a path to a memory model is the same as the model itself
    again = codegen.generate(tmp_path / "again", precision="float", model=models["residual"])
    for f in ("memory_feedforward.c", "memory_params.h", "rbf_params.h", "rbf_config.h"):
        assert (out / f).read_text() == (again.out_dir / f).read_text()
    (tmp_path / "broken.json").write_text('{"schema_version": 1, "kind": "memory_rbf_network"}')
    args = _parser().parse_args(
        ["codegen", "--out", str(out), "--model", str(tmp_path / "broken.json")]
    )
    assert args.func(args) == 2
    assert "memory RBF network" in capsys.readouterr().err


#: Operands of the play operators' ``fmin``/``fmax``: signed zeros, NaN, infinities.
MINMAX_VALUES = [-0.0, 0.0, 1.0, math.nan, math.inf, -math.inf]


def _bits(outputs):
    """The bytes of every output of a CasADi call (NaN payloads and signed zeros count)."""
    return b"".join(np.array(v, dtype=float).tobytes() for v in outputs)


def test_nan_in_fmin_fmax_gives_the_same_bits_in_both_builds(built, models):
    """The play operators ``fmax(r − h, fmin(r + h, z))`` fed NaN in x, in y and in both.

    The same function built by ``codegen.build`` (the generated C) and by
    ``compile_function`` (the in-process object) must give the CasADi function's bits
    (its virtual machine follows C99) for every pair of operands; and the C99 semantics
    themselves: a NaN operand returns the other operand, two NaN give NaN.
    """
    model = models["tail"]
    tail = model.tail_
    m = len(tail.thresholds_um)
    fun = codegen.memory_feedforward_function(m, 0, output_bounds=tuple(model.output_bounds))
    paths = {
        "codegen.build": codegen.load(built["tail", "double"].out_dir).memory,
        "compile_function": compile_function(fun),
    }
    assert paths["compile_function"].is_a("External")
    r = 0.0  # r ± h is then ±h: the operand pairs are (±h, z) exactly
    for z0 in MINMAX_VALUES:
        for h0 in MINMAX_VALUES:
            z = np.full(m, 0.5)
            h = np.array(tail.thresholds_um, dtype=float)
            z[0], h[0] = z0, h0
            args = ([r, 0.0, 0.0, 0.0], z, tail.coef, tail.scaling, h)
            ref = _bits(fun(*args))
            for name, path in paths.items():
                assert _bits(path(*args)) == ref, (name, z0, h0)
    # C99: NaN in y (z) returns x; NaN in x (r ± h) returns y; NaN in both gives NaN
    z = np.full(m, 0.5)
    for z0, h0, expected in ((math.nan, 1.0, 1.0), (0.25, math.nan, 0.25), (math.nan,) * 3):
        z[0], h = z0, np.array(tail.thresholds_um, dtype=float)
        h[0] = h0
        for path in paths.values():
            got = float(path([r, 0.0, 0.0, 0.0], z, tail.coef, tail.scaling, h)[1][0])
            assert got == expected or (math.isnan(got) and math.isnan(expected)), (z0, h0)
