"""Tests for piezo_opt.control.pid (PI/notch design, discrete controller, anti-windup, plots)."""

from __future__ import annotations

import json
import math
import os
import warnings

import casadi
import control
import numpy as np
import pytest

from piezo_opt.control.design import FeedbackDesign, design_pid
from piezo_opt.control.loop import analyse_loop
from piezo_opt.control.pid import DiscretePID, PIDGains, controller_tf
from piezo_opt.plotting.loop import plot_loop

FS = 20_000.0
TS = 1.0 / FS
F_N = 2100.0
ZETA = 0.02
F_AMP = 5000.0

# dense grids used by the tests to recompute |S| and the margins with python-control (up to
# just below Nyquist); deliberately different from the grids used inside piezo_opt.control.pid
OMEGA_DENSE = 2.0 * np.pi * np.logspace(-1.0, math.log10(0.5 * FS * (1.0 - 1e-5)), 20_000)
OMEGA_MARGINS = 2.0 * np.pi * np.logspace(-1.3, math.log10(0.5 * FS * (1.0 - 1e-5)), 5_000)


def stage_model(k_um_per_v: float = 10.0, f_n: float = F_N) -> control.TransferFunction:
    """ZOH model of K·A(s)·M(s): amplifier lag and structural mode (creep ignored)."""
    s = control.tf("s")
    w_n = 2.0 * np.pi * f_n
    amp = 1.0 / (1.0 + s / (2.0 * np.pi * F_AMP))
    mode = w_n**2 / (s**2 + 2.0 * ZETA * w_n * s + w_n**2)
    return control.c2d(k_um_per_v * amp * mode, TS, "zoh")


MODEL_NAMES = ["nominal K=10", "K=6.5", "K=12.4", "f_n -10 %", "f_n +10 %"]


@pytest.fixture(scope="module")
def models() -> list[control.TransferFunction]:
    return [
        stage_model(10.0),
        stage_model(6.5),
        stage_model(12.4),
        stage_model(10.0, 0.9 * F_N),
        stage_model(10.0, 1.1 * F_N),
    ]


@pytest.fixture(scope="module")
def design(models) -> FeedbackDesign:
    return design_pid(models, FS)


@pytest.fixture(scope="module")
def design_pi(models) -> FeedbackDesign:
    return design_pid(models, FS, structure="pi")


def _margins_frd(loop):
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        return control.stability_margins(loop, method="frd")


def _check_robust(
    d: FeedbackDesign, models, *, dense_margins: bool = True
) -> list[tuple[float, float, float, float]]:
    controller = controller_tf(d.gains)
    out = []
    for model in models:
        loop = controller * model
        gm, pm, *_ = _margins_frd(loop)
        gm_d, pm_d = gm, pm
        if dense_margins:
            # the same margins on a dense FRD of L (python-control's FRD method, finer grid)
            resp = control.frequency_response(loop, OMEGA_MARGINS).complex.ravel()
            gm_d, pm_d, *_ = control.stability_margins(control.frd(resp, OMEGA_MARGINS))
        s_peak = np.max(
            np.abs(control.frequency_response(control.feedback(1, loop), OMEGA_DENSE).complex)
        )
        poles = control.feedback(loop, 1).poles()
        gm_db = 20.0 * math.log10(min(gm, gm_d))
        pm_deg = min(pm, pm_d)
        ms_db = 20.0 * math.log10(s_peak)
        assert gm_db >= 6.0 - 0.05
        assert pm_deg >= 45.0 - 0.1
        assert ms_db <= 6.0 + 0.02
        assert np.max(np.abs(poles)) < 1.0
        out.append((gm_db, pm_deg, ms_db, float(np.max(np.abs(poles)))))
    return out


# --------------------------------------------------------------------------------------------
# design
# --------------------------------------------------------------------------------------------
def test_design_pi_notch_is_robust(design, models):
    measured = _check_robust(design, models)
    assert design.stable
    assert design.structure == "pi_notch"
    g = design.gains
    assert g.notch_hz is not None and abs(g.notch_hz - F_N) < 20.0
    # measured ~1.08 kHz nominal bandwidth, worst case (K=6.5) ~0.73 kHz
    assert design.bandwidth_hz > 60.0
    assert design.bandwidth_hz > 500.0
    assert design.worst_bandwidth_hz <= design.bandwidth_hz
    # reported numbers agree with the test's own python-control computation
    gm_db, pm_deg, ms_db, _ = measured[0]
    assert design.gain_margin_db == pytest.approx(gm_db, abs=0.2)
    assert design.phase_margin_deg == pytest.approx(pm_deg, abs=0.05)
    assert design.sensitivity_peak_db == pytest.approx(ms_db, abs=0.02)
    assert design.worst_gain_margin_db == pytest.approx(min(m[0] for m in measured), abs=0.2)
    assert design.worst_phase_margin_deg == pytest.approx(min(m[1] for m in measured), abs=0.05)
    assert design.worst_sensitivity_peak_db == pytest.approx(max(m[2] for m in measured), abs=0.02)
    # at least one constraint is (nearly) active: the design is not needlessly conservative
    assert design.worst_sensitivity_peak_db > 5.8 or design.worst_phase_margin_deg < 46.0


def test_reported_bandwidth_matches_python_control(design, models):
    loop = controller_tf(design.gains) * models[0]
    t_cl = control.feedback(loop, 1)
    bw = design.bandwidth_hz
    z_lo = np.exp(1j * 2.0 * np.pi * 0.995 * bw * TS)
    z_hi = np.exp(1j * 2.0 * np.pi * 1.005 * bw * TS)
    assert abs(t_cl(z_lo)) > 1.0 / math.sqrt(2.0) > abs(t_cl(z_hi))
    # |T| stays above -3 dB below the reported bandwidth (first crossing)
    w = 2.0 * np.pi * np.logspace(0.0, math.log10(0.99 * bw), 400)
    assert np.all(np.abs(control.frequency_response(t_cl, w).complex) > 1.0 / math.sqrt(2.0))


def test_pi_without_notch_is_slower(design, design_pi, models):
    _check_robust(design_pi, models)
    assert design_pi.gains.notch_hz is None
    # measured ~30 Hz (integrator-like PI limited by the mode) vs ~1 kHz with the notch
    assert design_pi.bandwidth_hz < 60.0
    assert design_pi.bandwidth_hz < 0.2 * design.bandwidth_hz


def test_pi_with_tuned_lowpass(design, design_pi, models):
    d = design_pid(models, FS, structure="pi", lowpass_hz="auto")
    _check_robust(d, models, dense_margins=False)
    assert d.gains.lowpass_hz is not None and d.gains.notch_hz is None
    # measured ~490 Hz: roll-off above the crossover lets the PI gain rise ~16x vs. plain PI
    assert d.bandwidth_hz > 5.0 * design_pi.bandwidth_hz
    assert d.bandwidth_hz < design.bandwidth_hz


def test_pi_zero_guard_on_nominal_only_design(models):
    d = design_pid(models[0], FS)
    g = d.gains
    f_i = g.ki / (2.0 * math.pi * g.kp)
    assert f_i >= 0.1 * d.bandwidth_hz * 0.98
    # the integrator is effective: the linear step response settles within 2 % in 10 ms
    t_cl = control.feedback(controller_tf(g) * models[0], 1)
    t = np.arange(400) * TS
    y = np.asarray(control.step_response(t_cl, t).outputs).ravel()
    assert np.max(np.abs(y[200:] - 1.0)) < 0.02
    # without the guard the optimiser exploits a |T| plateau just above -3 dB (slow integrator)
    d0 = design_pid(models[0], FS, pi_zero_min_ratio=0.0)
    f_i0 = d0.gains.ki / (2.0 * math.pi * d0.gains.kp)
    assert f_i0 < 0.01 * d0.bandwidth_hz


def test_design_to_dict_and_controller(design):
    d = design.to_dict()
    text = json.dumps(d, allow_nan=False)
    assert "bandwidth_hz" in text
    assert isinstance(d["bandwidth_hz"], float)
    assert d["gains"]["kp"] == design.gains.kp
    assert len(d["reports"]) == 5
    ctrl = design.controller()
    assert isinstance(ctrl, DiscretePID)
    assert ctrl.gains == design.gains
    assert np.all(ctrl.state == 0.0)


def test_analyse_loop_resonance_shift(design):
    # robustness check outside the design set: +-5 % resonance shift is also fine
    for f_n in (0.95 * F_N, 1.05 * F_N):
        rep = analyse_loop(stage_model(10.0, f_n), design.gains)
        assert rep.stable
        assert rep.gain_margin_db > 6.0 - 0.05
        assert rep.phase_margin_deg > 45.0 - 0.1
        assert rep.sensitivity_peak_db < 6.05


def test_design_accepts_state_space_models(models):
    ss_models = [control.ss(m) for m in models[:2]]
    d = design_pid(ss_models, FS, structure="pi")
    assert d.stable
    assert d.worst_gain_margin_db >= 6.0 - 0.05


def test_infeasible_and_invalid_design_arguments(models):
    with pytest.raises(ValueError, match="pm_min_deg"):
        design_pid(models, FS, pm_min_deg=90.0)
    with pytest.raises(ValueError, match="ms_max_db"):
        design_pid(models, FS, ms_max_db=0.0)
    with pytest.raises(ValueError, match="structure"):
        design_pid(models, FS, structure="lqg")
    with pytest.raises(ValueError, match="lowpass_hz"):
        design_pid(models, FS, lowpass_hz="fast")
    with pytest.raises(ValueError, match="lowpass_hz"):
        design_pid(models, FS, lowpass_hz=15_000.0)
    with pytest.raises(ValueError, match="dt"):
        design_pid([stage_model()], 2.0 * FS)
    # PM >= 89 deg is achievable only with a slow loop: demanding 60 Hz makes it infeasible
    with pytest.raises(RuntimeError, match="infeasible"):
        design_pid(models, FS, structure="pi", pm_min_deg=89.0, min_bandwidth_hz=60.0)


# --------------------------------------------------------------------------------------------
# gains validation
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kp": -1e-3}, "kp"),
        ({"ki": -1.0}, "ki"),
        ({"kd": -1e-6, "derivative_filter_hz": 1000.0}, "kd"),
        ({"ki": float("nan")}, "ki"),
        ({"kp": float("inf")}, "kp"),
        ({"notch_hz": 12_000.0}, "notch_hz"),
        ({"notch_hz": 10_000.0}, "notch_hz"),
        ({"notch_hz": float("nan")}, "notch_hz"),
        ({"lowpass_hz": 10_000.0}, "lowpass_hz"),
        ({"notch_hz": 2000.0, "notch_width": 0.0}, "notch_width"),
        ({"notch_hz": 2000.0, "notch_depth_db": -3.0}, "notch_depth_db"),
        ({"lowpass_hz": 3000.0, "lowpass_order": 3}, "lowpass_order"),
        ({"kd": 1e-6}, "derivative_filter_hz"),
        ({"fs_hz": -1.0}, "fs_hz"),
        ({"u_min_v": 10.0, "u_max_v": 0.0}, "u_max_v"),
    ],
)
def test_gains_validation(kwargs, field):
    base = {"kp": 0.01, "ki": 300.0}
    base.update(kwargs)
    with pytest.raises(ValueError, match=field):
        PIDGains(**base)


# --------------------------------------------------------------------------------------------
# discrete controller
# --------------------------------------------------------------------------------------------
GAIN_SETS = [
    PIDGains(kp=0.0157, ki=443.0, notch_hz=2099.0, notch_width=1.34, notch_depth_db=60.0),
    PIDGains(kp=0.002, ki=80.0, notch_hz=2100.0, notch_width=0.3, notch_depth_db=20.0),
    PIDGains(kp=0.001, ki=30.0),
    PIDGains(
        kp=0.01,
        ki=200.0,
        kd=2e-6,
        derivative_filter_hz=3000.0,
        notch_hz=2100.0,
        lowpass_hz=4000.0,
        lowpass_order=2,
    ),
    PIDGains(kp=0.01, ki=0.0, lowpass_hz=1500.0, lowpass_order=1),
]


@pytest.mark.parametrize("gains", GAIN_SETS)
def test_discrete_pid_matches_controller_tf(gains):
    n = 600
    t = np.arange(n) * gains.ts_s
    rng = np.random.default_rng(1)
    tf = controller_tf(gains)
    assert tf.dt == pytest.approx(gains.ts_s)
    # impulse response and a random sequence, no saturation involved
    pulse = np.zeros(n)
    pulse[0] = 1.0
    for u_in in (pulse, rng.normal(size=n)):
        ctrl = DiscretePID(gains, anti_windup=False)
        u_block = ctrl.run(u_in)
        u_tf = np.asarray(control.forced_response(tf, T=t, U=u_in).outputs).ravel()
        assert np.max(np.abs(u_block - u_tf)) <= 1e-9 * max(1.0, np.max(np.abs(u_tf)))
    # with anti-windup on, small signals (no saturation) give the same result
    ctrl = DiscretePID(gains)
    u_small = 1e-3 * rng.normal(size=n)
    u_ff = np.full(n, 5.0)
    u_block = ctrl.run(u_small, u_ff)
    u_tf = np.asarray(control.forced_response(tf, T=t, U=u_small).outputs).ravel()
    assert np.max(np.abs(u_block - u_tf)) <= 1e-12


@pytest.mark.parametrize("gains", GAIN_SETS)
def test_casadi_function_equals_step(gains):
    ctrl = DiscretePID(gains)
    f = ctrl.casadi_function()
    assert f.name() == "pid_step"
    assert f.is_a("SXFunction")
    assert f.name_in() == ["xc", "e", "u_ff", "p"]
    assert f.name_out() == ["xc_next", "u_fb"]
    assert f.size1_in(0) == ctrl.n_states
    assert f.size1_in(3) == ctrl.params_vector().size
    # the same function is available without an instance
    assert DiscretePID.casadi_function_for(gains.structure()) is f
    assert DiscretePID.casadi_function_for(gains) is f

    rng = np.random.default_rng(7)
    errors = rng.normal(scale=200.0, size=500)
    errors[100:180] = 400.0  # long positive error: drives the total control into u_max
    errors[300:380] = -400.0  # and into u_min
    u_ff = rng.uniform(-1.0, 11.0, size=500)
    p = casadi.DM(ctrl.params_vector())
    xc = casadi.DM(ctrl.state)
    n_hi = n_lo = 0
    max_dx = max_du = 0.0
    for e, uff in zip(errors.tolist(), u_ff.tolist(), strict=True):
        u_step = ctrl.step(e, uff)
        xc, u_cas = f(xc, e, uff, p)
        max_dx = max(max_dx, float(np.max(np.abs(np.asarray(xc).ravel() - ctrl.state))))
        max_du = max(max_du, abs(float(u_cas) - u_step))
        total = uff + u_step
        n_hi += total > gains.u_max_v
        n_lo += total < gains.u_min_v
    assert n_hi > 10 and n_lo > 10  # saturation events really happened
    assert max_dx <= 1e-12
    assert max_du <= 1e-12


def test_state_reset_and_params():
    gains = GAIN_SETS[3]
    ctrl = DiscretePID(gains)
    assert ctrl.n_states == 2 + 2 + 1 + 2
    assert np.array_equal(ctrl.state, np.zeros(ctrl.n_states))
    ctrl.step(1.0, 0.0)
    assert np.any(ctrl.state != 0.0)
    state = ctrl.state
    state[:] = 123.0  # a copy: does not change the controller
    assert not np.any(ctrl.state == 123.0)
    ctrl.reset()
    assert np.array_equal(ctrl.state, np.zeros(ctrl.n_states))
    p = ctrl.params_vector()
    assert p[0] == pytest.approx(TS)
    assert p[1] == gains.kp and p[2] == gains.ki
    assert p[5] == gains.u_min_v and p[6] == gains.u_max_v
    assert DiscretePID(GAIN_SETS[2]).n_states == 1


def _closed_loop(gains: PIDGains, anti_windup: bool, r: np.ndarray):
    """Simulate the sampled loop on the nominal model with u saturated to [0, 10] V."""
    plant = control.ss(stage_model(10.0))
    a, b = np.asarray(plant.A), np.asarray(plant.B).ravel()
    c, d = np.asarray(plant.C).ravel(), float(np.asarray(plant.D).ravel()[0])
    assert d == 0.0
    ctrl = DiscretePID(gains, anti_windup=anti_windup)
    x = np.zeros(a.shape[0])
    y_hist, u_hist, i_hist = [], [], []
    for r_k in r:
        y = float(c @ x)
        u_fb = ctrl.step(r_k - y, 0.0)
        u = min(max(u_fb, gains.u_min_v), gains.u_max_v)
        x = a @ x + b * u
        y_hist.append(y)
        u_hist.append(u)
        i_hist.append(ctrl.integrator_v)
    return np.array(y_hist), np.array(u_hist), np.array(i_hist)


def test_anti_windup_limits_integrator_and_recovers(design):
    gains = design.gains
    n1, n2 = 1000, 1000  # 50 ms unreachable target (120 µm > 10 V · 10 µm/V), then 50 µm
    r = np.concatenate([np.full(n1, 120.0), np.full(n2, 50.0)])
    y_aw, u_aw, i_aw = _closed_loop(gains, True, r)
    y_nw, u_nw, i_nw = _closed_loop(gains, False, r)
    # both saturate at u_max during the first phase
    assert np.all(u_aw[n1 - 100 : n1] == 10.0)
    assert np.all(u_nw[n1 - 100 : n1] == 10.0)
    # the clamped integrator stays near the saturation level; the plain one winds up
    assert np.max(np.abs(i_aw)) < 11.0
    assert i_nw[n1 - 1] > 5.0 * i_aw[n1 - 1]
    # after the reversal, leave saturation promptly (AW) vs. long stay (no AW)
    leave_aw = int(np.argmax(u_aw[n1:] < 10.0))
    leave_nw = int(np.argmax(u_nw[n1:] < 10.0)) if np.any(u_nw[n1:] < 10.0) else n2
    assert leave_aw <= 5  # samples (≤ 250 µs)
    assert leave_nw > 20 * max(leave_aw, 1)
    # 10 ms after the reversal the wound-up loop is still stuck near 100 µm
    assert y_nw[n1 + 200] > 90.0
    assert abs(y_aw[n1 + 200] - 50.0) < 5.0
    # and the AW loop settles to the new target within the window
    assert abs(y_aw[-1] - 50.0) < 0.5
    assert np.max(np.abs(y_aw[n1 + 400 :] - 50.0)) < 1.0


# --------------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------------
def test_plot_loop_writes_png(design, models, tmp_path):
    path = tmp_path / "loop.png"
    fig = plot_loop(design, models, path, labels=MODEL_NAMES)
    assert path.exists() and path.stat().st_size > 10_000
    assert sorted(os.listdir(tmp_path)) == ["loop.png"]  # no temporary file left behind
    with open(path, "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    axes = fig.get_axes()
    assert len(axes) == 4
    for ax in axes:
        assert ax.get_ylabel()
        assert ax.get_xscale() == "log"
    assert any("Hz" in ax.get_xlabel() for ax in axes)
    assert {ax.get_ylabel() for ax in axes} == {"|L| [dB]", "∠L [deg]", "|S| [dB]", "|T| [dB]"}
    legend_texts = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert legend_texts[: len(MODEL_NAMES)] == MODEL_NAMES
    # gains alone work as well, without saving
    fig2 = plot_loop(design.gains, models[0])
    assert len(fig2.get_axes()) == 4


# --------------------------------------------------------------------------------------------
# saved designs: save / load / from_dict
# --------------------------------------------------------------------------------------------
def test_design_save_load_round_trip(design, tmp_path):
    path = design.save(tmp_path / "sub" / "feedback.json")
    payload = json.loads(path.read_text())
    assert payload["schema_version"] == 1 and payload["kind"] == "feedback_design"
    loaded = FeedbackDesign.load(path)
    assert loaded.gains == design.gains
    assert loaded.to_dict() == design.to_dict()
    assert not list(path.parent.glob("*.tmp"))  # atomic write leaves no temporary file
    assert PIDGains.from_dict(design.gains.to_dict()) == design.gains


def test_load_design_names_the_problem(design, tmp_path):
    good = design.to_dict()

    def write(data, name="bad.json", kind="feedback_design", version=1):
        path = tmp_path / name
        path.write_text(json.dumps({"schema_version": version, "kind": kind, **data}))
        return path

    with pytest.raises(ValueError, match=r"holds kind 'mpi_model', not a feedback design"):
        FeedbackDesign.load(write(good, kind="mpi_model"))
    with pytest.raises(ValueError, match=r"schema_version 7 is not supported"):
        FeedbackDesign.load(write(good, version=7))
    (tmp_path / "text.json").write_text("no json")
    with pytest.raises(ValueError, match=r"not a JSON file"):
        FeedbackDesign.load(tmp_path / "text.json")
    missing = {k: v for k, v in good.items() if k != "crossover_hz"}
    with pytest.raises(
        ValueError, match=r"bad.json: FeedbackDesign is missing field.* crossover_hz"
    ):
        FeedbackDesign.load(write(missing))
    with pytest.raises(ValueError, match=r"unknown field.* colour"):
        FeedbackDesign.load(write(good | {"colour": "red"}))
    gains_nan = good | {"gains": good["gains"] | {"kp": math.nan}}
    with pytest.raises(ValueError, match=r"PIDGains.kp must be finite, got nan"):
        FeedbackDesign.load(write(gains_nan))  # json writes NaN, which json reads back
    no_ki = good | {"gains": {k: v for k, v in good["gains"].items() if k != "ki"}}
    with pytest.raises(ValueError, match=r"PIDGains is missing field.* ki"):
        FeedbackDesign.load(write(no_ki))
    with pytest.raises(ValueError, match=r"PIDGains.kd must be a number, got '0'"):
        PIDGains.from_dict(good["gains"] | {"kd": "0"})
    with pytest.raises(ValueError, match=r"lowpass_order must be 1 or 2, got True"):
        PIDGains.from_dict(good["gains"] | {"lowpass_order": True})
    with pytest.raises(ValueError, match=r"FeedbackDesign.bandwidth_hz must be finite"):
        FeedbackDesign.from_dict(good | {"bandwidth_hz": math.inf})
    with pytest.raises(ValueError, match=r"FeedbackDesign.structure must be one of"):
        FeedbackDesign.from_dict(good | {"structure": "lqr"})
    with pytest.raises(ValueError, match=r"FeedbackDesign.stable must be true or false"):
        FeedbackDesign.from_dict(good | {"stable": 1})
    with pytest.raises(ValueError, match=r"reports must be a non-empty list"):
        FeedbackDesign.from_dict(good | {"reports": []})
    report = good["reports"][0] | {"stable": "yes"}
    with pytest.raises(ValueError, match=r"LoopReport.stable must be true or false"):
        FeedbackDesign.from_dict(good | {"reports": [report]})
    with pytest.raises(ValueError, match=r"FeedbackDesign must be a JSON object"):
        FeedbackDesign.from_dict([1, 2])
    # a figure written as null (not finite when designed) loads as NaN
    loaded = FeedbackDesign.from_dict(good | {"crossover_hz": None})
    assert math.isnan(loaded.crossover_hz)
