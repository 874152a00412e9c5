"""The compiled record loop against the reference paths, to round-off."""

import math
import os
import shutil
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.compiled import (
    ChunkedRunner,
    compile_function,
    idle_cpus,
    worker_count,
    worker_pool,
)
from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.plant.dynamics import first_order_pole, mode_zoh
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage, tanh_nonnegative
from piezo_opt.plant.whole_run import closed_loop_step, unit_noise
from piezo_opt.signals import trajectories
from piezo_opt.toolchain import find_compiler, inline_minmax


@pytest.fixture(scope="module")
def loop():
    """A closed-loop step (stage + PI), its x0, p and a 100 Hz record with noise."""
    stage = PiezoStage(seed=0)
    pid = DiscretePID(PIDGains(kp=0.02, ki=400.0, fs_hz=stage.fs))
    fb_fun = pid.casadi_function()
    step = closed_loop_step(stage, fb_fun)
    traj = trajectories.sine(100.0, n_periods=3, fs_hz=stage.fs)
    n = traj.n_samples
    w = np.column_stack([traj.r, np.full(n, 1.0), np.random.default_rng(3).standard_normal(n)])
    x0 = np.concatenate([stage.x0, np.zeros(fb_fun.size1_in(0)), [0.0]])
    p = np.concatenate([stage.params.vector(), pid.params_vector()])
    return step, x0, w, p


def test_record_loop_matches_the_virtual_machine(loop):
    step, x0, w, p = loop
    compiled = ChunkedRunner(step)
    assert compiled.is_compiled
    vm = ChunkedRunner(step, chunk=250, use_compiler=False)
    assert not vm.is_compiled
    out_c, xf_c = compiled.run(x0, w, p)
    out_v, xf_v = vm.run(x0, w, p)
    np.testing.assert_allclose(out_c, out_v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xf_c, xf_v, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [0, 1, 249, 251])
def test_record_loop_any_length_and_state_carry(loop, n):
    """Lengths around a chunk; two halves run back to back give the whole run."""
    step, x0, w, p = loop
    compiled, vm = ChunkedRunner(step), ChunkedRunner(step, chunk=250, use_compiler=False)
    out_c, xf_c = compiled.run(x0, w[:n], p)
    out_v, xf_v = vm.run(x0, w[:n], p)
    assert out_c.shape == (n, 5)
    np.testing.assert_allclose(out_c, out_v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xf_c, xf_v, rtol=0, atol=1e-12)
    half = n // 2
    first, x_mid = compiled.run(x0, w[:half], p)
    second, x_end = compiled.run(x_mid, w[half:n], p)
    np.testing.assert_array_equal(np.vstack([first, second]), out_c)
    np.testing.assert_array_equal(x_end, xf_c)


def test_record_loop_rejects_bad_shapes(loop):
    step, x0, w, p = loop
    runner = ChunkedRunner(step)
    with pytest.raises(ValueError, match="w must have shape"):
        runner.run(x0, w[:, :2], p)
    with pytest.raises(ValueError, match="x0 and p must have shapes"):
        runner.run(x0[:-1], w, p)


def test_inline_fmin_fmax_give_the_c_library_bits():
    """Signed zeros, NaN and infinities: the compiled helpers return what the VM returns."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    fun = ca.Function("minmax_bits", [x, y], [ca.fmax(x, y), ca.fmin(x, y)])
    compiled = compile_function(fun)
    assert compiled.is_a("External")
    values = [-0.0, 0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, 1e-300]
    for a in values:
        for b in values:
            got = [float(v) for v in compiled(a, b)]
            ref = [float(v) for v in fun(a, b)]
            for g, r in zip(got, ref, strict=True):
                assert (math.isnan(g) and math.isnan(r)) or (
                    g == r and math.copysign(1, g) == math.copysign(1, r)
                ), (a, b, got, ref)


def test_tanh_exp_form_agrees_with_tanh():
    x = ca.SX.sym("x")
    fun = ca.Function("tanh_exp_form", [x], [tanh_nonnegative(x)])
    grid = np.concatenate([[0.0, 1e-300, 1e-12], np.linspace(0.0, 2.0, 2001), [5.0, 20.0, 400.0]])
    got = np.array([float(fun(v)) for v in grid])
    np.testing.assert_allclose(got, np.tanh(grid), rtol=0, atol=4e-16)


def _numpy_stage(prm: StageParams, u: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Measured position (µm) after each sample, straight from the module docstring's chain.

    The formulas of ``piezo_opt.plant.stage`` with ``tanh`` and the divisions as written
    there (the compiled model multiplies by reciprocals and uses the exp form of tanh).
    """
    r, wts = np.asarray(prm.play_thresholds_v), np.asarray(prm.play_weights)
    d, ws = np.asarray(prm.deadzone_thresholds_v), np.asarray(prm.deadzone_weights)
    tau = np.asarray(prm.creep_time_constants_s)
    a_amp = first_order_pole(prm.amplifier_bandwidth_hz, prm.fs_hz)
    a_rate = first_order_pole(prm.rate_filter_hz, prm.fs_hz)
    a_c = first_order_pole(1.0 / (2.0 * np.pi * tau), prm.fs_hz)
    a_m, b_m = mode_zoh(prm.mode_freq_hz, prm.mode_damping, prm.fs_hz)
    v, rate, z, c, m = 0.0, 0.0, r.copy(), np.zeros(tau.size), np.zeros(2)
    y = np.empty(u.size)
    for k, uk in enumerate(np.clip(u, prm.u_min_v, prm.u_max_v)):
        v_next = a_amp * v + (1 - a_amp) * uk
        rate = a_rate * rate + (1 - a_rate) * (v_next - v) * prm.fs_hz
        v = v_next
        widen = 1 + prm.rate_gain * np.tanh(abs(rate) / prm.rate_scale_v_per_s)
        z = np.maximum(v - r * widen, np.minimum(v + r * widen, z))
        gamma = float(np.dot(ws, np.maximum(np.dot(wts, z) - d, 0.0)))
        x_h = prm.output_gain_um * (gamma - prm.gamma0())
        c = a_c * c + (1 - a_c) * x_h
        x_c = (x_h + prm.creep_gamma * c.sum()) / (1 + tau.size * prm.creep_gamma)
        m = a_m @ m + b_m * x_c
        y[k] = m[0] + prm.sensor_noise_um * noise[k]
    return y


def test_compiled_stage_matches_the_numpy_formulas_to_round_off():
    stage = PiezoStage(seed=5)
    t = np.arange(3000) / stage.fs
    u = 5.0 + 5.5 * np.sin(2 * np.pi * 150.0 * t) * np.minimum(1.0, 40.0 * t)
    res = stage.simulate(u, seed=5)
    ref = _numpy_stage(stage.params, u, np.random.default_rng(5).standard_normal(u.size))
    assert res.n_saturated > 0  # the range is exercised
    np.testing.assert_allclose(res.y_um, ref, rtol=0, atol=1e-9)


def test_noise_is_cached_only_for_integer_seeds():
    a, b = unit_noise(7, 100), unit_noise(7, 100)
    assert a is b and not a.flags.writeable
    np.testing.assert_array_equal(a, np.random.default_rng(7).standard_normal(100))
    assert not np.array_equal(unit_noise(None, 100), unit_noise(None, 100))


def test_simulate_is_repeatable_with_the_cached_noise():
    stage = PiezoStage(seed=2)
    traj = trajectories.sine(50.0, n_periods=2, fs_hz=stage.fs)
    pid = DiscretePID(PIDGains(kp=0.02, ki=400.0, fs_hz=stage.fs))
    first = simulate(stage, traj, feedback=pid)
    again = simulate(stage, traj, feedback=pid)
    step = simulate(stage, traj, feedback=pid, path="step")
    np.testing.assert_array_equal(first.y, again.y)
    np.testing.assert_allclose(first.y, step.y, rtol=0, atol=1e-12)


def test_record_loop_of_an_mx_step_with_work_arrays():
    """An MX step (work arrays, sub-functions) runs the same compiled as in the VM."""
    x, w, p = ca.MX.sym("x", 3), ca.MX.sym("w", 2), ca.MX.sym("p", 9)
    a = ca.reshape(p, 3, 3)
    inner = ca.Function("inner", [x], [ca.sin(x) * 0.5])
    x_next = ca.mtimes(a, inner(x)) + ca.vertcat(w, ca.fmax(w[0], w[1]))
    step = ca.Function("mx_record_step", [x, w, p], [x_next, ca.vertcat(ca.sum1(x), x[0] * w[1])])
    assert step.sz_w() > 0
    rng = np.random.default_rng(0)
    pv = 0.4 * rng.standard_normal(9)
    wv = rng.standard_normal((300, 2))
    out_c, xf_c = ChunkedRunner(step).run(np.ones(3), wv, pv)
    out_v, xf_v = ChunkedRunner(step, chunk=64, use_compiler=False).run(np.ones(3), wv, pv)
    np.testing.assert_allclose(out_c, out_v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xf_c, xf_v, rtol=0, atol=1e-12)


def test_worker_count_and_the_shared_pool(monkeypatch, tmp_path):
    assert 1 <= idle_cpus() <= (os.cpu_count() or 1)
    # without /proc/stat: from the load average
    monkeypatch.setattr("piezo_opt.compiled._cpu_times", lambda: None)
    assert 1 <= idle_cpus() <= (os.cpu_count() or 1)
    assert worker_count(4, 2) == 2 and worker_count(1, 10) == 1 and worker_count(3, 0) == 1
    assert 1 <= worker_count(None, 10) <= (os.cpu_count() or 1)
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="workers"):
            worker_count(bad, 3)
    with pytest.raises(ValueError, match="at least 2"):
        worker_pool(1)
    pool = worker_pool(2)
    assert worker_pool(2) is pool  # one pool per worker count, kept
    assert pool.submit(math.sqrt, 16.0).result() == 4.0
    # a new sys.path (a user's plant module, say) needs processes started with it
    monkeypatch.syspath_prepend(str(tmp_path))
    fresh = worker_pool(2)
    assert fresh is not pool and worker_pool(2) is fresh
    assert fresh.submit(math.sqrt, 9.0).result() == 3.0


def _power(x, k):
    return x**k


def test_run_tasks_gives_results_by_key_here_and_in_the_pool():
    from piezo_opt.compiled import run_tasks

    tasks = {"a": (2, 3), "b": (3, 2), "c": (5, 1)}
    seen = []
    here = run_tasks(_power, tasks, 1, done=lambda k, r: seen.append((k, r)))
    assert here == {"a": 8, "b": 9, "c": 5}
    assert seen == [("a", 8), ("b", 9), ("c", 5)]  # here: in the order given
    seen.clear()
    assert run_tasks(_power, tasks, 2, done=lambda k, r: seen.append((k, r))) == here
    assert sorted(seen) == sorted(here.items())
    # a call the pool cannot take (a lambda does not pickle) runs here, same result
    assert run_tasks(lambda x, k: x**k, tasks, 2) == here


#: A process that compiles one function and prints its value at 0.5 (bits as hex).
_COMPILE_ONE = """
import casadi as ca
from piezo_opt.compiled import compile_function
x = ca.SX.sym("x")
fun = compile_function(ca.Function("lock_probe", [x], [ca.sin(x) * ca.exp(x) + 0.25]))
assert fun.is_a("External")
print(float(fun(0.5)).hex())
"""


def test_two_processes_compiling_one_function_run_the_compiler_once(tmp_path):
    """Both start on an empty cache; the compiler (a counting wrapper of gcc that takes a
    second, so that both processes look for the object while it is built) runs once."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("needs gcc")
    count = tmp_path / "builds.txt"
    wrapper = tmp_path / "counting-cc"
    wrapper.write_text(f'#!/bin/sh\necho build >> "{count}"\nsleep 1\nexec "{gcc}" "$@"\n')
    wrapper.chmod(0o755)
    env = {**os.environ, "CC": str(wrapper), "PIEZO_OPT_CACHE_DIR": str(tmp_path / "cache")}
    cmd = [sys.executable, "-W", "error::RuntimeWarning", "-c", _COMPILE_ONE]
    procs = [
        subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err for _, err in outs]
    assert count.read_text().splitlines() == ["build"]
    values = [float.fromhex(out) for out, _ in outs]
    assert values[0] == values[1]  # one object: the same bits
    assert values[0] == pytest.approx(math.sin(0.5) * math.exp(0.5) + 0.25, rel=1e-15, abs=0)
    assert len(list((tmp_path / "cache").glob("lock_probe_*.so"))) == 1


def test_find_compiler_and_the_strict_minmax_rewrite(monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-here")
    assert find_compiler("also-not-a-compiler") in (None, "gcc", "cc")
    if shutil.which("gcc"):
        assert find_compiler("gcc") == "gcc"
    helper = "casadi_real casadi_fmax(casadi_real x, casadi_real y) {\n  return x;\n}\n"
    with pytest.raises(RuntimeError, match="unexpected CasADi output"):
        inline_minmax(helper)
    assert inline_minmax(helper, strict=False) == helper
    libm = helper.replace("return x;", "return fmax(x, y);")
    assert inline_minmax(libm) == helper.replace("return x;", "return (x >= y || y != y) ? x : y;")
