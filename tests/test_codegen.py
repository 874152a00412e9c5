import argparse
import ast
import json
import re
import shutil
import subprocess
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from cortex_m import each_target, needs_arm_gcc, soft_float_double, undefined_symbols
from rbf_cases import network_from

from piezo_opt import codegen
from piezo_opt.cli.codegen import register as register_codegen
from piezo_opt.codegen import csource
from piezo_opt.codegen import memory as codegen_memory
from piezo_opt.codegen import text as codegen_text
from piezo_opt.compiled import compile_function
from piezo_opt.learning.law import (
    DEFAULT_WIDTH_BOUNDS,
    STATUS_NONFINITE_INPUT,
    STATUS_NONFINITE_RESULT,
    STATUS_OK,
    feedforward_function,
    gradient_function,
    scaling_vector,
    unguarded_update_law,
    update_law,
)
from piezo_opt.rbf.core import per_group, theta_slices
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.signals import trajectories

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

J = 15
STRICT = ["-O2", "-Wall", "-Wextra", "-Werror"]
EXPECTED = Path(__file__).parent / "data" / "codegen_demo"
TEMPLATES = ("Makefile", "CMakeLists.txt", "main_example.c", "README.md")


def _model(j=J, compress="asinh"):
    rng = np.random.default_rng(0)
    X = trajectories.sine(100.0, n_periods=1).features()
    scaler = FeatureScaler.from_data(X, compress)
    theta = np.concatenate(
        [rng.uniform(-0.8, 0.8, 4 * j), rng.uniform(0.5, 1.5, j), rng.uniform(0.1, 1.0, j)]
    )
    return network_from(theta, scaler, j)


@pytest.fixture(scope="module")
def model():
    return _model()


@pytest.fixture(scope="module")
def built(tmp_path_factory, model):
    """Double and float code for the model, each built by its Makefile with -Werror."""
    out = {}
    for precision in codegen.PRECISIONS:
        folder = tmp_path_factory.mktemp(precision)
        gen = codegen.generate(folder, precision=precision, model=model)
        codegen.build(folder, cflags=STRICT)
        out[precision] = gen
    return out


def _stream(n, seed=0):
    """Scaled features and targets of a 100 Hz sine with noise (n samples)."""
    rng = np.random.default_rng(seed)
    p = 2 * np.pi * np.arange(n) / 200.0
    x = np.column_stack([-np.cos(p), np.sin(p), np.cos(p), -np.sin(p)])
    x += 0.01 * rng.standard_normal(x.shape)
    u = 5.0 - 4.0 * np.cos(p) + 0.3 * np.sin(2 * p)
    return x, u


ETA = np.array([1e-3, 1e-3, 1e-2])
LAM = np.array([0.0, 1e-4, 1e-4])


def test_generate_writes_the_files(built):
    gen = built["double"]
    names = set(gen.files)
    for name in (
        "rbf_update.c",
        "rbf_update.h",
        "rbf_feedforward.c",
        "rbf_feedforward.h",
        "rbf_params.h",
        "rbf_config.h",
        "main_example.c",
        "Makefile",
        "CMakeLists.txt",
        "README.md",
        "manifest.json",
    ):
        assert name in names and (gen.out_dir / name).exists()
    assert "rbf_float_math.h" in built["float"].files
    assert gen.sizes["rbf_update"] == {"sz_arg": 5, "sz_res": 3, "sz_iw": 0, "sz_w": 0}
    assert gen.sizes["rbf_feedforward"]["sz_w"] == 0
    readme = (gen.out_dir / "README.md").read_text()
    for needle in ("sz_w = 0", "must not alias", "RBF_THETA0", "row-major", "heap"):
        assert needle in readme
    assert "expf" in (built["float"].out_dir / "README.md").read_text()


def test_double_build_matches_casadi_over_a_stream(built, model):
    loaded = codegen.load(built["double"].out_dir)
    law = update_law(J)
    x, u = _stream(1500)
    th_c = th_py = model.theta_.copy()
    worst = 0.0
    for k in range(x.shape[0]):
        out_c = loaded.update(th_c, x[k], u[k], ETA, LAM)
        out_py = law(th_py, x[k], u[k], ETA, LAM)
        th_c, th_py = np.array(out_c[0]).ravel(), np.array(out_py[0]).ravel()
        assert int(out_c[2]) == int(out_py[2]) == STATUS_OK
        worst = max(worst, float(abs(out_c[1] - out_py[1])), np.max(np.abs(th_c - th_py)))
    assert worst <= 1e-12
    # learning happened: the recursion moved the parameters
    assert np.max(np.abs(th_c - model.theta_)) > 1e-2
    # a NaN sample: θ copied bit for bit, flag set
    bad = loaded.update(th_c, [np.nan, 0, 0, 0], 1.0, ETA, LAM)
    assert np.array(bad[0]).ravel().tobytes() == th_c.tobytes()
    assert int(bad[2]) == STATUS_NONFINITE_INPUT
    # feedforward: raw features in, saturated u_ff and scaled x out, as the network
    traj = trajectories.sine(100.0, n_periods=1)
    X = traj.features()
    ff = feedforward_function(J, compress=model.scaler_.compress)
    scaling = scaling_vector(model.scaler_)
    u_ff = np.array([float(loaded.feedforward(X[k], scaling, model.theta_)[0]) for k in range(50)])
    np.testing.assert_allclose(u_ff, model.feedforward(traj)[:50], rtol=1e-12, atol=1e-14)
    xs = np.array(loaded.feedforward(X[7], scaling, model.theta_)[1]).ravel()
    np.testing.assert_allclose(xs, model.scaler_.transform(X[7:8])[0], rtol=1e-12, atol=1e-15)
    assert float(ff(X[7], scaling, model.theta_)[0]) == pytest.approx(u_ff[7], rel=1e-13)


HARNESS = r"""
#include <stdio.h>
#include "rbf_config.h"
#include "rbf_update.h"
int main(void) {
  static rbf_real theta[RBF_N_THETA], theta_next[RBF_N_THETA];
  rbf_real x[4], u, eta[3], lam[3], u_n, status;
  const casadi_real* arg[RBF_UPDATE_SZ_ARG] = {theta, x, &u, eta, lam};
  casadi_real* res[RBF_UPDATE_SZ_RES] = {theta_next, &u_n, &status};
  double v;
  int i;
  for (;;) {
    for (i = 0; i < RBF_N_THETA + 11; ++i) {
      if (scanf("%lf", &v) != 1) return 0;
      if (i < RBF_N_THETA) theta[i] = (rbf_real)v;
      else if (i < RBF_N_THETA + 4) x[i - RBF_N_THETA] = (rbf_real)v;
      else if (i == RBF_N_THETA + 4) u = (rbf_real)v;
      else if (i < RBF_N_THETA + 8) eta[i - RBF_N_THETA - 5] = (rbf_real)v;
      else lam[i - RBF_N_THETA - 8] = (rbf_real)v;
    }
    rbf_update(arg, res, 0, 0, 0);
    for (i = 0; i < RBF_N_THETA; ++i) printf("%.9g ", (double)theta_next[i]);
    printf("%.9g %d\n", (double)u_n, (int)status);
  }
}
"""


def test_double_build_keeps_theta_bit_for_bit_when_rejected(built, model):
    loaded = codegen.load(built["double"].out_dir)
    law = update_law(J)
    theta = model.theta_.copy()
    theta[[0, 7, 5 * J + 2]] = -0.0
    x, u = _stream(3)
    bad = STATUS_NONFINITE_RESULT
    cases = [
        (theta, [np.nan, 0, 0, 0], 1.0, STATUS_NONFINITE_INPUT),
        (np.where(np.arange(6 * J) == 5 * J + 4, np.nan, theta), x[1], u[1], bad),
        (np.where(np.arange(6 * J) == 3, -np.inf, theta), x[2], u[2], bad),
        (np.where(np.arange(6 * J) == 4 * J + 1, 0.0, theta), x[0], u[0], bad),  # b_j = 0
    ]
    for th, xk, uk, status in cases:
        out_c = loaded.update(th, xk, uk, ETA, LAM)
        out_py = law(th, xk, uk, ETA, LAM)
        assert int(out_c[2]) == int(out_py[2]) == status
        assert np.array(out_c[0]).ravel().tobytes() == th.tobytes()  # −0.0 and NaN kept
        assert float(out_c[1]) == float(out_py[1])
    # an applied step: the same bits as the CasADi law
    out_c = loaded.update(theta, x[0], u[0], ETA, LAM)
    out_py = law(theta, x[0], u[0], ETA, LAM)
    assert int(out_c[2]) == STATUS_OK
    assert np.array(out_c[0]).tobytes() == np.array(out_py[0]).tobytes()


NULL_OUTPUTS = r"""
#include <math.h>
#include <string.h>
#include "rbf_config.h"
#include "rbf_params.h"
#include "rbf_update.h"
int main(void) {
  rbf_real out[RBF_N_THETA], u_n = -1, x[4] = {NAN, 0, 0, 0}, u = 1;
  const rbf_real eta[3] = {1e-3, 1e-3, 1e-2}, lam[3] = {0, 0, 0};
  const casadi_real* arg[RBF_UPDATE_SZ_ARG] = {RBF_THETA0, x, &u, eta, lam};
  casadi_real* res[RBF_UPDATE_SZ_RES] = {out, 0, 0};
  int bad = 0;
  memset(out, 0, sizeof out);
  rbf_update(arg, res, 0, 0, 0); /* rejected, no status requested: theta kept */
  bad += memcmp(out, RBF_THETA0, sizeof out) != 0;
  x[0] = 0.1;
  res[1] = &u_n;
  rbf_update(arg, res, 0, 0, 0); /* applied */
  bad += 2 * (memcmp(out, RBF_THETA0, sizeof out) == 0 || !(u_n > 0));
  res[0] = 0;
  x[0] = NAN;
  rbf_update(arg, res, 0, 0, 0); /* no theta_next requested: nothing written */
  return bad;
}
"""


@pytest.mark.parametrize("precision", codegen.PRECISIONS)
def test_update_entry_point_with_null_outputs(built, tmp_path, precision):
    folder = built[precision].out_dir
    (tmp_path / "null_outputs.c").write_text(NULL_OUTPUTS)
    exe = tmp_path / "null_outputs"
    cmd = ["gcc", *STRICT, "-I", str(folder), "-o", str(exe), str(tmp_path / "null_outputs.c")]
    subprocess.run([*cmd, str(folder / "rbf_update.c"), "-lm"], check=True)
    assert subprocess.run([str(exe)]).returncode == 0


def test_unguarded_law_is_the_law_where_the_step_is_applied(model):
    law, raw = update_law(J), unguarded_update_law(J)
    x, u = _stream(40, seed=3)
    theta = model.theta_.copy()
    for k in range(x.shape[0]):
        a, b = law(theta, x[k], u[k], ETA, LAM), raw(theta, x[k], u[k], ETA, LAM)
        assert int(a[2]) == int(b[2]) == STATUS_OK
        for p, q in zip(a, b, strict=True):
            assert np.array(p).tobytes() == np.array(q).tobytes()
        theta = np.array(a[0]).ravel()
    # rejected: the same status and U_n; θ⁺ is the caller's to discard
    for th, uk in ((theta, np.nan), (np.where(np.arange(6 * J) == 2, np.nan, theta), 1.0)):
        a, b = law(th, x[0], uk, ETA, LAM), raw(th, x[0], uk, ETA, LAM)
        assert int(a[2]) == int(b[2]) != STATUS_OK
        assert float(a[1]) == float(b[1])
        assert np.array(a[0]).ravel().tobytes() == th.tobytes()


def test_float_build_matches_through_a_c_harness(built, model, tmp_path):
    folder = built["float"].out_dir
    (tmp_path / "harness.c").write_text(HARNESS)
    exe = tmp_path / "harness"
    subprocess.run(
        [
            "gcc",
            *STRICT,
            "-I",
            str(folder),
            "-o",
            str(exe),
            str(tmp_path / "harness.c"),
            str(folder / "rbf_update.c"),
            "-lm",
        ],
        check=True,
    )
    # the double recursion gives realistic states; each float update is compared with the
    # double update from the same (float-rounded) inputs
    law = update_law(J)
    x, u = _stream(1200, seed=1)
    theta = model.theta_.copy()
    rows, expected = [], []
    for k in range(x.shape[0]):
        inputs = np.concatenate([theta, x[k], [u[k]], ETA, LAM]).astype(np.float32)
        rows.append(" ".join(f"{v:.9g}" for v in inputs))
        args = inputs.astype(float)
        out = law(args[: 6 * J], args[6 * J : 6 * J + 4], args[6 * J + 4], args[-6:-3], args[-3:])
        expected.append(np.concatenate([np.array(out[0]).ravel(), [float(out[1])]]))
        theta = np.array(law(theta, x[k], u[k], ETA, LAM)[0]).ravel()
    proc = subprocess.run(
        [str(exe)], input="\n".join(rows) + "\n", capture_output=True, text=True, check=True
    )
    got = np.array([[float(v) for v in line.split()] for line in proc.stdout.splitlines()])
    assert got.shape == (x.shape[0], 6 * J + 2)
    assert np.all(got[:, -1] == STATUS_OK)
    ref = np.array(expected)
    rel = np.max(np.abs(got[:, :-1] - ref), axis=1) / np.max(np.abs(ref), axis=1)
    assert rel.max() <= 1e-5
    # the whole float recursion stays close to the double one too
    theta_f = model.theta_.astype(np.float32).astype(float)
    rows = []
    for k in range(200):
        inputs = np.concatenate([theta_f, x[k], [u[k]], ETA, LAM])
        line = subprocess.run(
            [str(exe)],
            input=" ".join(f"{v:.9g}" for v in inputs) + "\n",
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        theta_f = np.array([float(v) for v in line[: 6 * J]])
        rows.append(theta_f)
    theta_d = model.theta_.copy()
    for k in range(200):
        theta_d = np.array(law(theta_d, x[k], u[k], ETA, LAM)[0]).ravel()
    assert np.max(np.abs(theta_f - theta_d)) / np.max(np.abs(theta_d)) <= 1e-5


def _undefined_symbols(obj):
    out = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True, check=True)
    return {line.split()[-1].split("@")[0] for line in out.stdout.splitlines() if line.strip()}


@pytest.mark.skipif(shutil.which("nm") is None, reason="needs nm")
def test_objects_use_no_heap_and_float_math_in_float(built, tmp_path):
    for precision, gen in built.items():
        for name in ("rbf_update", "rbf_feedforward"):
            obj = tmp_path / f"{name}_{precision}.o"
            subprocess.run(
                ["gcc", *STRICT, "-c", str(gen.out_dir / f"{name}.c"), "-o", str(obj)],
                check=True,
            )
            syms = _undefined_symbols(obj)
            assert not syms & {"malloc", "calloc", "realloc", "free"}, syms
            if precision == "float":
                assert syms <= {"expf", "asinhf", "powf", "fabsf", "fminf", "fmaxf"}, syms
            else:
                assert syms <= {"exp", "asinh", "pow", "fabs", "fmin", "fmax"}, syms
        update_syms = _undefined_symbols(tmp_path / f"rbf_update_{precision}.o")
        assert update_syms == ({"expf"} if precision == "float" else {"exp"})


def test_makefile_builds_and_runs_main_example(built):
    for precision, gen in built.items():
        exe = gen.out_dir / "main_example"
        assert exe.exists() and (gen.out_dir / codegen.LIBRARY).exists()
        out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
        assert f"precision {precision}, params trained" in out
        assert "updates: 4000, rejected: 0" in out
        # the RMS of U − U_n per period falls as the loop learns
        rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+\s", line)]
        rms = np.array([float(r[1]) for r in rows])
        assert rms.size == 20 and rms[-1] < 0.5 * rms[0]
    subprocess.run(
        ["make", "-C", str(built["double"].out_dir), "clean"], check=True, capture_output=True
    )
    assert not (built["double"].out_dir / "main_example").exists()
    subprocess.run(["make", "-C", str(built["double"].out_dir)], check=True, capture_output=True)
    assert (built["double"].out_dir / "main_example").exists()


@pytest.mark.skipif(shutil.which("cmake") is None, reason="needs cmake")
def test_cmake_builds_main_example(built, tmp_path):
    src = built["float"].out_dir
    subprocess.run(["cmake", "-S", str(src), "-B", str(tmp_path)], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(tmp_path)], check=True, capture_output=True)
    out = subprocess.run([str(tmp_path / "main_example")], capture_output=True, text=True)
    assert out.returncode == 0 and "rejected: 0" in out.stdout


def test_params_header_holds_the_model_exactly(built, model):
    text = (built["double"].out_dir / "rbf_params.h").read_text()

    def array(name):
        body = text.split(name)[1].split("{")[1].split("}")[0]
        return np.array([float(v) for v in body.replace("\n", " ").split(",")])

    np.testing.assert_array_equal(array("RBF_THETA0"), model.theta_)
    np.testing.assert_array_equal(array("RBF_SCALING"), scaling_vector(model.scaler_))
    assert "#define RBF_PARAMS_TRAINED 1" in text
    demo = codegen.params_header(None, 4)
    assert "#define RBF_PARAMS_TRAINED 0" in demo and "DEMO" in demo
    config = (built["float"].out_dir / "rbf_config.h").read_text()
    assert '#define RBF_PRECISION "float"' in config and "#define RBF_N_THETA 90" in config


def test_load_refuses_a_float_build_and_a_missing_library(built, tmp_path):
    with pytest.raises(ValueError, match="garbage"):
        codegen.load(built["float"].out_dir)
    codegen.generate(tmp_path, n_hidden=3)
    with pytest.raises(ValueError, match="not built"):
        codegen.load(tmp_path)
    with pytest.raises(ValueError, match="manifest"):
        codegen.load(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="precision"):
        codegen.generate(tmp_path, precision="half")


def _parser():
    parser = argparse.ArgumentParser(prog="piezo-opt")
    register_codegen(parser.add_subparsers(dest="command", required=True))
    return parser


def test_cli_codegen(tmp_path, capsys):
    model = _model(j=5, compress="cbrt")
    path = model.save(tmp_path / "model.json")
    out = tmp_path / "code"
    args = _parser().parse_args(
        ["codegen", "--out", str(out), "--precision", "float", "--model", str(path), "--build"]
    )
    assert args.func(args) == 0
    assert "J = 5, float, trained model" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["n_hidden"] == 5 and manifest["compress"] == "cbrt"
    assert (out / "main_example").exists()
    # cbrt compression: pow in the source, mapped to powf in the float object
    assert "pow(" in (out / "rbf_feedforward.c").read_text()
    if shutil.which("nm"):
        assert "powf" in _undefined_symbols(out / codegen.LIBRARY)
    demo = tmp_path / "demo"
    args = _parser().parse_args(["codegen", "--out", str(demo), "--hidden", "4"])
    assert args.func(args) == 0
    assert "#define RBF_N_HIDDEN 4" in (demo / "rbf_config.h").read_text()
    (tmp_path / "bad.json").write_text('{"kind": "benchmark"}')
    args = _parser().parse_args(
        ["codegen", "--out", str(demo), "--model", str(tmp_path / "bad.json")]
    )
    assert args.func(args) == 2
    assert "not an RBF network model" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parser().parse_args(["codegen", "--out", str(demo), "--hidden", "0"])


def test_templates_are_package_files():
    folder = resources.files("piezo_opt.codegen").joinpath("templates")
    for name in TEMPLATES:
        assert folder.joinpath(name).is_file(), name
        assert folder.joinpath(name).read_text(encoding="utf-8").strip()


def test_demo_files_match_the_stored_expected_bytes(tmp_path):
    codegen.generate(tmp_path)
    for name in TEMPLATES:
        got = (tmp_path / name).read_bytes()
        if name == "README.md":
            got = got.replace(
                f"(CasADi {ca.__version__} code".encode(), b"(CasADi <version> code", 1
            )
        assert got == (EXPECTED / name).read_bytes(), name


def test_float_makefile_and_readme_differ_only_where_the_precision_does(tmp_path):
    codegen.generate(tmp_path / "d", n_hidden=4)
    codegen.generate(tmp_path / "f", n_hidden=4, precision="float")
    mk_d = (tmp_path / "d" / "Makefile").read_text()
    mk_f = (tmp_path / "f" / "Makefile").read_text()
    assert mk_f == mk_d.replace("rbf_params.h\n", "rbf_params.h rbf_float_math.h\n", 1)
    readme = (tmp_path / "f" / "README.md").read_text()
    assert readme.startswith("# Generated RBF feedforward and online update law (J = 4, float)")
    assert "This is the **float** build" in readme and "{" not in readme


@pytest.mark.parametrize("module", [codegen.generator, csource, codegen_memory, codegen_text])
def test_generator_imports_neither_builder_nor_loader(module):
    """The generating modules import neither the builder nor the loader."""
    source = Path(module.__file__).read_text()
    imported = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
    assert not {"piezo_opt.codegen.builder", "piezo_opt.codegen.loader"} & imported
    generating = {f"piezo_opt.codegen.{name}" for name in ("csource", "memory", "text")}
    codegen_modules = {m for m in imported if m and m.startswith("piezo_opt.codegen.")}
    assert codegen_modules <= generating


def test_update_law_is_the_ad_gradient_step_to_round_off(model):
    """The per-node gradient of the generated law equals the AD gradient's step (1e-12)."""
    law = update_law(J)
    grad = gradient_function(J)
    x, u = _stream(300, seed=2)
    theta = model.theta_.copy()
    wid = theta_slices(J)[1]
    worst = 0.0
    for k in range(x.shape[0]):
        out = law(theta, x[k], u[k], ETA, LAM)
        g = np.array(grad(theta, x[k], u[k], LAM)[1]).ravel()
        ref = theta - per_group(ETA, J) * g
        ref[wid] = np.clip(ref[wid], *DEFAULT_WIDTH_BOUNDS)
        new = np.array(out[0]).ravel()
        worst = max(worst, float(np.max(np.abs(new - ref))))
        u_n = float(grad(theta, x[k], u[k], LAM)[2])
        assert float(out[1]) == pytest.approx(min(max(u_n, 0.0), 10.0), abs=1e-12)
        theta = new
    assert worst <= 1e-12
    assert np.max(np.abs(theta - model.theta_)) > 1e-3  # the recursion moved θ


def _compile_object(source, obj, flags, cc="gcc"):
    proc = subprocess.run(
        [cc, *flags, "-c", str(source), "-o", str(obj)], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stderr


#: Double-precision libm functions the float build must never call.
DOUBLE_LIBM = {"exp", "log", "pow", "sqrt", "fabs", "fmin", "fmax", "asinh", "sinh", "cosh"}


def test_float_build_is_warning_free_with_double_promotion(built, tmp_path):
    flags = ["-O2", "-std=c99", "-Wall", "-Wextra", "-Wdouble-promotion", "-Werror"]
    for name in ("rbf_update", "rbf_feedforward", "main_example"):
        src = built["float"].out_dir / f"{name}.c"
        obj = tmp_path / f"{name}.o"
        stderr = _compile_object(src, obj, [*flags, "-I", str(src.parent)])
        assert stderr == "", stderr
        if name != "main_example" and shutil.which("nm"):
            syms = _undefined_symbols(obj)
            assert not syms & DOUBLE_LIBM, syms
            assert all(s.endswith("f") for s in syms), syms


@needs_arm_gcc
@each_target
def test_float_build_cross_compiles_for_cortex_m(built, tmp_path, target, flags):
    folder = built["float"].out_dir
    strict = ["-O2", "-std=c99", "-Wall", "-Wextra", "-Wdouble-promotion", "-Werror"]
    for name in ("rbf_update", "rbf_feedforward"):
        obj = tmp_path / f"{name}_{target}.o"
        stderr = _compile_object(
            folder / f"{name}.c", obj, [*flags, *strict, "-I", str(folder)], "arm-none-eabi-gcc"
        )
        assert stderr == "", stderr
        syms = undefined_symbols(obj)
        # soft-float helpers (__aeabi_d*) would mean double arithmetic on the FPU-less path
        assert not soft_float_double(syms), syms
        assert not syms & DOUBLE_LIBM, syms


def test_nan_gives_the_same_bits_in_both_builds(built, model):
    """NaN in the sample, θ (a width: the operand of the projection's fmin/fmax) or the
    rates: ``codegen.build``, ``compile_function`` and the CasADi law agree bit for bit,
    and the guard sees every NaN (it tests the values before they are clipped)."""
    law = update_law(J)
    paths = {
        "codegen.build": codegen.load(built["double"].out_dir).update,
        "compile_function": compile_function(law),
    }
    theta = model.theta_.copy()
    x, u = _stream(1)
    width = 4 * J + 2
    nan_width = np.where(np.arange(6 * J) == width, np.nan, theta)
    cases = [
        (theta, [np.nan, 0, 0, 0], u[0], ETA, STATUS_NONFINITE_INPUT),
        (theta, x[0], np.nan, ETA, STATUS_NONFINITE_INPUT),
        (theta, x[0], u[0], [np.nan, 1e-3, 1e-2], STATUS_NONFINITE_INPUT),
        (nan_width, x[0], u[0], ETA, STATUS_NONFINITE_RESULT),
        (nan_width, x[0], np.nan, ETA, STATUS_NONFINITE_INPUT),
    ]
    for th, xk, uk, eta, status in cases:
        ref = law(th, xk, uk, eta, LAM)
        assert int(ref[2]) == status
        for name, path in paths.items():
            out = path(th, xk, uk, eta, LAM)
            for got, want in zip(out, ref, strict=True):
                assert np.array(got).tobytes() == np.array(want).tobytes(), (name, status)
