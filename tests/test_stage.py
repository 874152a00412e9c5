import dataclasses

import control
import numpy as np
import pytest

from piezo_opt.control.frf import measure_response, resonance_hz
from piezo_opt.plant.characterise import creep_per_decade, hysteresis_loop
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.protocol import FunctionPlant
from piezo_opt.plant.stage import PiezoStage

FS = 20_000.0


@pytest.fixture(scope="module")
def stage():
    return PiezoStage(seed=1)


@pytest.mark.parametrize("freq_hz", [0.1, 1.0])
def test_quasi_static_stroke_is_100_um(stage, freq_hz):
    loop = hysteresis_loop(stage, freq_hz, n_periods=2)
    assert loop.stroke_um == pytest.approx(100.0, rel=0.05)


def test_static_stroke_formula(stage):
    assert stage.stroke_um() == pytest.approx(100.0, rel=1e-3)


def test_hysteresis_loop_width_and_rate_dependence(stage):
    w1 = hysteresis_loop(stage, 1.0).loop_width
    w100 = hysteresis_loop(stage, 100.0).loop_width
    assert 0.10 <= w1 <= 0.15
    assert w100 > w1


def test_rate_dependence_comes_from_the_thresholds(stage):
    """Without the rate law the 100 Hz loop is narrower than with it (by > 1 % of range)."""
    no_rate = PiezoStage(StageParams(rate_gain=0.0))
    w_rate = hysteresis_loop(stage, 100.0).loop_width
    w_norate = hysteresis_loop(no_rate, 100.0).loop_width
    assert w_rate > w_norate + 0.01


def test_small_signal_resonance_near_2100_hz(stage):
    # as the characterisation study: 0.3 V at 5 V, lines 500-4000 Hz every 10 Hz
    r = measure_response(stage, 5.0, 0.3, round(stage.fs / 10.0), np.arange(50, 401), u_start_v=0.0)
    f, h = r.f_hz, r.response
    assert resonance_hz(f, h) == pytest.approx(2100.0, rel=0.05)
    # the low-frequency gain is the local hysteresis slope around 5 V, within its range
    lo, hi, _ = stage.slope_range_um_per_v()
    assert lo * 0.9 < abs(h[0]) < hi * 1.1


def test_creep_rises_one_to_two_percent_per_decade(stage):
    assert 0.01 <= creep_per_decade(stage) <= 0.02


def test_characterisation_runs_on_any_plant():
    """The same experiments work through the Plant protocol on a stepping plant."""
    stage = PiezoStage(seed=1)
    stepped = FunctionPlant(stage.step, fs=stage.fs, reset=stage.reset)
    a = hysteresis_loop(stage, 50.0, n_periods=2)
    b = hysteresis_loop(stepped, 50.0, n_periods=2)
    assert a == b


def test_same_seed_same_output_and_noise_level(stage):
    u = np.full(4000, 3.0)
    a = stage.simulate(u, seed=7)
    b = stage.simulate(u, seed=7)
    c = stage.simulate(u, seed=8)
    np.testing.assert_array_equal(a.y_um, b.y_um)
    assert not np.array_equal(a.y_um, c.y_um)
    noise = a.y_um - a.y_true_um
    assert np.std(noise) == pytest.approx(0.0025, rel=0.1)


def test_step_path_equals_compiled_path(stage):
    rng = np.random.default_rng(3)
    u = np.clip(5 + np.cumsum(rng.normal(0, 0.2, 3000)), -1, 11)
    res = stage.simulate(u, seed=5)
    stage.reset(5)
    y = np.array([stage.step(v) for v in u])
    np.testing.assert_allclose(y, res.y_um, atol=1e-9, rtol=0)
    assert stage.n_saturated == res.n_saturated


def test_vm_fallback_equals_compiled():
    u = np.linspace(0, 10, 500)
    a = PiezoStage(seed=2).simulate(u)
    b = PiezoStage(seed=2, use_compiler=False).simulate(u)
    np.testing.assert_allclose(a.y_um, b.y_um, atol=1e-9, rtol=0)


def test_saturation_is_applied_and_counted(stage):
    u = np.array([-1.0, 0.0, 5.0, 10.0, 12.0, 3.0, 10.5])
    res = stage.simulate(u)
    assert res.n_saturated == 3
    np.testing.assert_array_equal(res.u_v, np.clip(u, 0, 10))


def test_relaxed_state_is_at_zero(stage):
    res = stage.simulate(np.zeros(100))
    np.testing.assert_allclose(res.y_true_um, 0.0, atol=1e-12)


def test_step_function_is_named_and_labelled(stage):
    f = stage.step_function
    assert f.name() == "piezo_stage_step"
    assert f.name_in() == ["x", "u"]
    assert f.name_out() == ["x_next", "y"]
    assert f.is_a("SXFunction")
    x_next, y = f(stage.x0, 10.0)
    assert float(y) > 0.0
    assert float(y) == pytest.approx(float(x_next[stage.n_states - 2]))


def test_linear_model_matches_a_linear_stage_exactly():
    """A stage whose hysteresis is a pure gain follows its linear model to 1e-9 µm."""
    prm = StageParams(
        play_thresholds_v=(0.0,),
        play_weights=(1.0,),
        deadzone_thresholds_v=(0.0,),
        deadzone_weights=(1.0,),
        rate_gain=0.0,
        sensor_noise_um=0.0,
    )
    st = PiezoStage(prm)
    rng = np.random.default_rng(0)
    u = np.clip(2 + rng.normal(0, 0.5, 2000), 0.1, 10)
    y = st.simulate(u).y_um
    model = st.linear_model(prm.output_gain_um)
    resp = control.forced_response(model, U=u)
    # the model output at k is the measurement the controller has at k: y from step k-1
    np.testing.assert_allclose(resp.outputs[1:], y[:-1], atol=1e-9)
    assert resp.outputs[0] == 0.0


def test_linear_model_dc_gain_and_mode(stage):
    g = stage.linear_model(10.0)
    assert float(control.dcgain(g)) == pytest.approx(10.0, rel=1e-9)
    f = np.linspace(1800, 2400, 601)
    mag = np.abs(g(np.exp(2j * np.pi * f / FS)))
    assert f[np.argmax(mag)] == pytest.approx(2100.0, rel=0.01)
    lo, hi, mean = stage.slope_range_um_per_v()
    assert lo == pytest.approx(6.48, rel=1e-3)
    assert hi == pytest.approx(12.42, rel=1e-3)
    assert lo < mean < hi


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("mode_freq_hz", 15_000.0, "mode_freq_hz"),
        ("mode_freq_hz", -1.0, "mode_freq_hz"),
        ("fs_hz", 0.0, "fs_hz"),
        ("u_max_v", -1.0, "u_max_v"),
        ("play_weights", (0.5, 0.1), "play_weights"),
        (
            "play_thresholds_v",
            (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0),
            "play_thresholds_v",
        ),
        ("sensor_noise_um", float("nan"), "sensor_noise_um"),
        ("creep_time_constants_s", (0.1, -1.0, 10.0, 100.0), "creep_time_constants_s"),
        ("deadzone_weights", (0.0, 0.05, 0.05, 0.05), "deadzone_weights"),
    ],
)
def test_invalid_params_name_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(StageParams(), **{field: value})


def test_bad_input_signals(stage):
    with pytest.raises(ValueError, match=r"non-finite.*sample 2"):
        stage.simulate(np.array([1.0, 2.0, np.nan]))
    with pytest.raises(ValueError, match="non-finite"):
        stage.simulate(np.array([1.0, np.inf]))
    with pytest.raises(ValueError, match="1-D"):
        stage.simulate(np.ones((10, 2)))
    with pytest.raises(ValueError, match="empty"):
        stage.simulate(np.array([]))
    with pytest.raises(ValueError, match="finite"):
        stage.step(float("nan"))
    with pytest.raises(ValueError, match="x0"):
        stage.simulate(np.ones(5), x0=np.zeros(3))
    with pytest.raises(TypeError, match="StageParams"):
        PiezoStage(params={"fs_hz": 1.0})
