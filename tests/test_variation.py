import math

import numpy as np
import pytest

from piezo_opt.plant.params import StageParams
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plant.variation import StageVariation, draw_stage, draw_stages

NOMINAL = StageParams()


@pytest.fixture(scope="module")
def draws():
    return draw_stages(StageVariation(), 200, seed=11)


def test_draw_is_deterministic_and_independent_of_order():
    var = StageVariation()
    forward = [draw_stage(var, NOMINAL, 5, i) for i in range(6)]
    backward = [draw_stage(var, NOMINAL, 5, i) for i in reversed(range(6))][::-1]
    alone = draw_stage(var, NOMINAL, 5, 4)
    assert forward == backward
    assert forward[4] == alone
    assert draw_stages(var, 6, 5) == forward
    # another index or another seed gives another stage
    assert forward[0][0] != forward[1][0]
    assert draw_stage(var, NOMINAL, 6, 0)[0] != forward[0][0]


def test_draws_lie_in_the_documented_ranges(draws):
    f_n, zeta = NOMINAL.mode_freq_hz, NOMINAL.mode_damping
    w0 = np.concatenate([NOMINAL.play_weights, NOMINAL.deadzone_weights])
    cols = {k: np.array([d[k] for _, d in draws]) for k in draws[0][1]}
    assert np.all((cols["resonance_factor"] >= 0.8) & (cols["resonance_factor"] <= 1.2))
    assert np.all((cols["load_mass_ratio"] >= 0.0) & (cols["load_mass_ratio"] <= 0.3))
    assert np.all((cols["damping_factor"] >= 0.5) & (cols["damping_factor"] <= 2.0))
    assert np.all((cols["creep_gamma"] >= 0.01) & (cols["creep_gamma"] <= 0.02))
    amp = cols["amplifier_bandwidth_factor"]
    assert np.all((amp >= 0.5) & (amp <= 1.5))
    # the spread really covers the ranges (200 draws)
    assert cols["resonance_factor"].min() < 0.82 and cols["resonance_factor"].max() > 1.18
    assert cols["load_mass_ratio"].max() > 0.28
    # log-uniform: the median damping factor is near the geometric mean 1, not 1.25
    assert abs(np.median(np.log(cols["damping_factor"]))) < 0.15
    # mode = nominal * resonance / sqrt(1 + load)
    expected = f_n * cols["resonance_factor"] / np.sqrt(1 + cols["load_mass_ratio"])
    np.testing.assert_allclose(cols["mode_freq_hz"], expected, rtol=1e-15)
    np.testing.assert_allclose(cols["mode_damping"], zeta * cols["damping_factor"], rtol=1e-15)
    np.testing.assert_allclose(cols["amplifier_bandwidth_hz"], 5000.0 * amp, rtol=1e-15)
    for params, d in draws:
        w = np.concatenate([params.play_weights, params.deadzone_weights])
        scale = w / w0
        assert np.all((scale >= 0.9 - 1e-12) & (scale <= 1.1 + 1e-12))
        assert d["hysteresis_weight_scale_mean"] == pytest.approx(scale.mean(), rel=1e-12)
        assert d["hysteresis_weight_scale_min"] == pytest.approx(scale.min(), rel=1e-12)
        assert params.creep_gamma == d["creep_gamma"]
        # everything not varied is nominal
        assert params.play_thresholds_v == NOMINAL.play_thresholds_v
        assert params.sensor_noise_um == NOMINAL.sensor_noise_um
    # stroke follows the weights: ±10 % weights keep it within ≈ ±20 % of the nominal 100 µm
    assert np.all((cols["stroke_um"] > 80) & (cols["stroke_um"] < 120))
    assert cols["stroke_um"].std() > 1.0


def test_drawn_stage_is_valid_and_simulates_finite_output(draws):
    params, drawn = draws[3]
    stage = PiezoStage(params, seed=0)
    t = np.arange(4000) / params.fs_hz
    u = 5.0 - 4.0 * np.cos(2 * np.pi * 10.0 * t)
    resp = stage.simulate(u)
    assert np.all(np.isfinite(resp.y_um))
    # 1 V .. 9 V reaches most of the stroke of this stage
    assert 0.6 * drawn["stroke_um"] < resp.y_true_um.max() < drawn["stroke_um"]
    assert stage.stroke_um() == drawn["stroke_um"]


def test_none_gives_the_nominal_stage_exactly():
    custom = StageParams(mode_freq_hz=1800.0, creep_gamma=0.012)
    for nominal in (NOMINAL, custom):
        for i in range(5):
            params, drawn = draw_stage(StageVariation.none(), nominal, 3, i)
            assert params == nominal
            assert drawn["resonance_factor"] == 1.0
            assert drawn["load_mass_ratio"] == 0.0
            assert drawn["hysteresis_weight_scale_mean"] == 1.0
            assert drawn["mode_freq_hz"] == nominal.mode_freq_hz
            assert drawn["creep_gamma"] == nominal.creep_gamma


def test_narrowing_one_range_keeps_the_other_draws():
    wide = draw_stage(StageVariation(), NOMINAL, 2, 9)[1]
    fixed_load = draw_stage(StageVariation(load_mass_ratio=(0.0, 0.0)), NOMINAL, 2, 9)[1]
    for key in ("resonance_factor", "damping_factor", "creep_gamma", "stroke_um"):
        assert fixed_load[key] == wide[key]
    assert fixed_load["load_mass_ratio"] == 0.0
    assert fixed_load["mode_freq_hz"] == pytest.approx(2100.0 * wide["resonance_factor"])


def test_variation_round_trips_through_a_dict():
    var = StageVariation(resonance_factor=[0.9, 1.1], creep_gamma=None)
    assert var.resonance_factor == (0.9, 1.1)
    data = var.to_dict()
    assert data["resonance_factor"] == [0.9, 1.1] and data["creep_gamma"] is None
    assert StageVariation.from_dict(data) == var


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"resonance_factor": (1.2, 0.8)}, r"resonance_factor.*lower bound 1.2 exceeds"),
        ({"damping_factor": (0.0, 2.0)}, r"damping_factor.*must be > 0"),
        ({"load_mass_ratio": (-0.1, 0.3)}, r"load_mass_ratio.*must be >= 0"),
        ({"hysteresis_weight_factor": (-0.5, 1.1)}, r"hysteresis_weight_factor.*> 0"),
        ({"creep_gamma": (0.01, math.nan)}, r"creep_gamma.*finite numbers"),
        ({"amplifier_bandwidth_factor": 1.5}, r"amplifier_bandwidth_factor must be a pair"),
        ({"resonance_factor": (0.8, 1.0, 1.2)}, r"must be a pair"),
    ],
)
def test_bad_ranges_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StageVariation(**kwargs)


def test_bad_draw_arguments_raise():
    with pytest.raises(ValueError, match="unknown StageVariation key"):
        StageVariation.from_dict({"resonance": [1, 1]})
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        draw_stage(StageVariation(), NOMINAL, -1, 0)
    with pytest.raises(ValueError, match="index must be an integer >= 0"):
        draw_stage(StageVariation(), NOMINAL, 0, 1.5)
    with pytest.raises(TypeError, match="variation must be a StageVariation"):
        draw_stage({"resonance_factor": (1, 1)}, NOMINAL, 0, 0)
    # a draw that breaks a StageParams rule names the draw
    fast = StageParams(amplifier_bandwidth_hz=9000.0)
    var = StageVariation(amplifier_bandwidth_factor=(1.5, 1.5))
    with pytest.raises(ValueError, match=r"seed=0, index=2.*amplifier_bandwidth_hz.*fs/2"):
        draw_stage(var, fast, 0, 2)
