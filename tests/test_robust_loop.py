"""Model set from the variation, loop evaluation on drawn units, the damping-loop block."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.signal

from piezo_opt.closed_loop import simulate
from piezo_opt.control.damping import DampedPID
from piezo_opt.control.discretise import tustin2
from piezo_opt.control.loop import analyse_loop
from piezo_opt.control.pid import PIDGains, controller_tf
from piezo_opt.control.robust import (
    analysis_grid,
    evaluate_units,
    loop_figures,
    ss_freqresp,
    variation_model_set,
)
from piezo_opt.control.structures import design_robust
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plant.variation import StageVariation, draw_stage
from piezo_opt.studies.robust_loop import step_reference


def test_model_set_nominal_first_and_corner_count():
    models = variation_model_set(n_mode=2, n_draws=1)
    labels = list(models)
    assert labels[0] == "nominal"
    assert len(models) == 1 + 2 * 2 * 2 * 2 + 2
    omega = analysis_grid(20_000.0, 200)
    ref = PiezoStage(use_compiler=False).linear_model()
    np.testing.assert_allclose(
        ss_freqresp(models["nominal"], omega),
        np.asarray(control.frequency_response(ref, omega).complex).ravel(),
        rtol=1e-9,
    )


def test_model_set_slope_corners_cover_drawn_units():
    models = variation_model_set(n_mode=2, n_draws=0)
    dc = {k: abs(ss_freqresp(m, np.array([2 * np.pi * 50.0]))[0]) for k, m in models.items()}
    lo = min(v for k, v in dc.items() if "min slope" in k)
    hi = max(v for k, v in dc.items() if "max slope" in k)
    for i in range(20):
        params, drawn = draw_stage(StageVariation(), None, 3, i)
        st = PiezoStage(params, use_compiler=False)
        s_lo, s_hi, _ = st.slope_range_um_per_v()
        g_lo = abs(ss_freqresp(st.linear_model(s_lo), np.array([2 * np.pi * 50.0]))[0])
        g_hi = abs(ss_freqresp(st.linear_model(s_hi), np.array([2 * np.pi * 50.0]))[0])
        assert lo <= g_lo * (1 + 1e-9) and g_hi <= hi * (1 + 1e-9)
        assert 1473.0 <= drawn["mode_freq_hz"] <= 2521.0


@pytest.mark.parametrize("ki", [6.0, 300.0])
def test_loop_figures_match_python_control(ki):
    gains = PIDGains(kp=0.0, ki=ki)
    model = PiezoStage(use_compiler=False).linear_model()
    ref = analyse_loop(model, gains)
    fig = loop_figures(model, control.ss(controller_tf(gains)), analysis_grid(20_000.0, 4000))
    assert fig.stable == ref.stable
    assert fig.gain_margin_db == pytest.approx(ref.gain_margin_db, abs=0.05)
    if ref.stable:
        assert fig.phase_margin_deg == pytest.approx(ref.phase_margin_deg, abs=0.1)
    else:  # ours is the smallest signed margin over all crossovers (the mode's included)
        assert fig.phase_margin_deg < 0.0 <= ref.phase_margin_deg
    assert fig.bandwidth_hz == pytest.approx(ref.bandwidth_hz, rel=1e-3)
    assert fig.sensitivity_peak_db == pytest.approx(ref.sensitivity_peak_db, abs=0.05)


def test_evaluate_units_known_stable_and_unstable():
    slow = evaluate_units(controller_tf(PIDGains(kp=0.0, ki=6.0)), n_units=4, n_freq=1500)
    s = slow.summary()
    assert s["n_stable"] == 4 and s["n_margins_met"] == 4
    assert slow.nominal.bandwidth_hz == pytest.approx(9.2, rel=0.1)
    # integrator noise: σ·sqrt(bandwidth-ish fraction of Nyquist) — far below σ
    assert 0.0 < slow.nominal.noise_nm_rms < 0.5
    fast = evaluate_units(controller_tf(PIDGains(kp=0.0, ki=300.0)), n_units=4, n_freq=1500)
    assert fast.summary()["n_stable"] == 0
    assert not fast.nominal.stable


def test_design_robust_integrator_meets_limits():
    models = list(variation_model_set(n_mode=2, n_draws=0).values())
    d = design_robust("i", models, 20_000.0)
    omega = analysis_grid(20_000.0, 3000)
    c = control.ss(d.transfer_function())
    for m in models:
        fig = loop_figures(m, c, omega)
        assert fig.stable
        assert fig.gain_margin_db >= 6.0 - 0.05 and fig.phase_margin_deg >= 30.0


def _ppf_block(anti_windup: bool = True) -> DampedPID:
    b0, b1, b2, a1, a2 = tustin2((0.0, 0.0, 1.0), (1.0, 0.5, 1.0), 2 * np.pi * 3000.0, 5e-5)
    g = 0.005
    gains = PIDGains(kp=0.005, ki=100.0, lowpass_hz=480.0, lowpass_order=2)
    return DampedPID(gains, (-g * b0, -g * b1, -g * b2, a1, a2), anti_windup=anti_windup)


def test_damped_pid_linear_response_is_its_transfer_function():
    blk = _ppf_block()
    rng = np.random.default_rng(0)
    e = 1e-3 * rng.standard_normal(400)
    u = blk.run(e) if hasattr(blk, "run") else np.array([blk.step(v, 5.0) for v in e])
    tf = blk.transfer_function()
    num, den = np.asarray(tf.num[0][0]), np.asarray(tf.den[0][0])
    ref = scipy.signal.lfilter(num, den, e)
    np.testing.assert_allclose(u, ref, atol=1e-12)


def test_damped_pid_compiled_and_step_paths_agree_and_anti_windup():
    stage = PiezoStage(StageParams(), use_compiler=False)
    traj = step_reference(stage.fs, hold_s=0.01)
    res_c = simulate(stage, traj, feedback=_ppf_block(), path="compiled", seed=1)
    res_s = simulate(stage, traj, feedback=_ppf_block(), path="step", seed=1)
    assert res_c.n_saturated > 0
    np.testing.assert_allclose(res_c.u_fb, res_s.u_fb, atol=1e-9)
    np.testing.assert_allclose(res_c.y, res_s.y, atol=1e-9)
    # without anti-windup the integrator winds up during the saturated rise
    blk_aw, blk_free = _ppf_block(True), _ppf_block(False)
    simulate(stage, traj, feedback=blk_aw, path="step", seed=1)
    simulate(stage, traj, feedback=blk_free, path="step", seed=1)
    e = 90.0  # a saturating error at the top
    for blk in (blk_aw, blk_free):
        blk.reset()
        for _ in range(200):
            blk.step(e, 0.0)
    assert blk_aw.integrator_v < 10.5
    assert blk_free.integrator_v > 50.0


def test_compare_structures_returns_an_object_whose_plain_form_is_the_file(tmp_path):
    """One structure, few units: the result's ``to_dict()`` is what robust_loop.json holds."""
    import json

    from piezo_opt.studies.robust_loop import (
        StepCheck,
        StructureComparison,
        compare_structures,
        format_table,
        saturated_step_check,
    )

    result = compare_structures(("i",), n_units=3, n_step_units=1, seed=0, out=tmp_path)
    assert isinstance(result, StructureComparison)
    assert (result.n_units, result.seed, len(result.rows)) == (3, 0, 1)
    saved = json.loads((tmp_path / "robust_loop.json").read_text())
    assert saved["kind"] == "robust_loop"
    plain = json.loads(json.dumps(result.to_dict(), default=float))
    assert [r["structure"] for r in saved["rows"]] == ["i"]
    assert saved["n_models"] == plain["n_models"] == result.n_models
    assert saved["rows"][0]["n_stable"] == plain["rows"][0]["n_stable"]
    assert "| i |" in format_table(result)

    models = list(variation_model_set(n_mode=2, n_draws=0).values())
    steps = saturated_step_check(design_robust("i", models, 20_000.0), n_units=1, seed=0)
    assert isinstance(steps, StepCheck) and steps.n_units == 1
    assert steps.to_dict()["tail_rms_nm"] == steps.tail_rms_nm
    assert steps.worst_tail_rms_nm == max(steps.tail_rms_nm)
    assert steps.n_limit_cycles == sum(t > steps.threshold_nm for t in steps.tail_rms_nm)
