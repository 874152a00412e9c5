"""The loop of black-box plants: identification, structure choice, checks, reproduce."""

import json
import math

import numpy as np
import pytest

from piezo_opt.cli import main
from piezo_opt.control.identification import identify_loop
from piezo_opt.control.loop_design import _model_check, design_black_box
from piezo_opt.control.pid import PIDGains
from tests import plants


@pytest.fixture(scope="module")
def designs():
    return {}


def _design(designs, name):
    if name not in designs:
        designs[name] = design_black_box(getattr(plants, name)())
    return designs[name]


@pytest.mark.parametrize(
    ("name", "order", "delay"),
    [("LagPlant", "lag", 0), ("FeedthroughPlant", "gain", 0), ("ModePlant", "mode", 0)],
)
def test_identification_picks_the_order_of_each_plant_class(designs, name, order, delay):
    idf = _design(designs, name).identification
    nom = idf.nominal
    assert nom.order == order
    assert nom.delay_samples == delay  # 0: the plant responds within the sample
    assert nom.at_bounds == ()
    assert nom.fit_error < 0.05
    assert all(f.order == order for f in idf.fits)
    lo, hi = idf.slope_range_um_per_v
    assert 0 < lo < nom.gain_um_per_v * 1.01 and hi > 1.5 * lo  # the hysteresis slope range


def test_identification_parameters_match_the_plants(designs):
    lag = _design(designs, "LagPlant").identification.nominal
    assert lag.lag_hz == pytest.approx(1.0 / (2 * math.pi * 1e-3), rel=0.03)
    mode = _design(designs, "ModePlant").identification
    f_n, zeta = mode.nominal.modes[0]
    assert f_n == pytest.approx(36.0, rel=0.01)
    assert zeta == pytest.approx(0.01, rel=0.3)
    assert mode.step.ring_hz == pytest.approx(36.0, rel=0.05)
    assert mode.step.settling_s > 0.5  # the ringing set the experiment length
    assert mode.responses[0].f_hz[0] < 0.5
    assert mode.mode_shift >= 0.1


@pytest.mark.parametrize("name", ["LagPlant", "FeedthroughPlant", "ModePlant"])
def test_design_meets_margins_and_its_bandwidth_is_measured_on_the_plant(designs, name):
    bb = _design(designs, name)
    d = bb.design
    assert d.stable
    assert d.worst_gain_margin_db >= 6.0
    assert d.worst_phase_margin_deg >= 45.0
    assert d.worst_sensitivity_peak_db <= 6.0
    assert len(d.reports) == len(bb.models)
    assert bb.measured_bandwidth_hz == pytest.approx(d.bandwidth_hz, rel=0.2)
    assert bb.model_check < 1.0
    refs = getattr(plants, name).reference_freqs_hz if name != "LagPlant" else (1.0,)
    refs = refs.fget(getattr(plants, name)()) if isinstance(refs, property) else refs
    assert d.bandwidth_hz >= min(refs)
    assert bb.structure in bb.reason and str(bb.structure) in bb.candidates


def test_structures_chosen_for_the_plant_classes(designs):
    assert _design(designs, "LagPlant").structure == "pi"
    assert _design(designs, "FeedthroughPlant").structure == "i"  # a delay: no use for kp
    mode = _design(designs, "ModePlant")
    assert mode.structure in ("pi_lowpass", "pi_notch")
    assert mode.candidates["pi"] < 0.1 * mode.design.bandwidth_hz  # the mode limits a PI


def test_a_plant_no_linear_model_explains_is_refused():
    with pytest.raises(RuntimeError, match="no linear model explains"):
        identify_loop(plants.SwitchingGainPlant())


def test_model_check_flags_a_model_that_misses_the_data_where_the_loop_acts(designs):
    bb = _design(designs, "LagPlant")
    idf = bb.identification
    assert _model_check(idf, bb.design.gains)[0] < 1.0
    from dataclasses import replace

    wrong = replace(idf, fits=tuple(replace(f, lag_hz=3.0 * f.lag_hz) for f in idf.fits))
    ratio, f_hz = _model_check(wrong, bb.design.gains)
    assert ratio >= 1.0 and 0 < f_hz < 10_000
    # a slow loop does not care where the model is wrong
    slow = PIDGains(kp=0.0, ki=5.0, fs_hz=idf.nominal.fs_hz)
    assert _model_check(wrong, slow)[0] < 1.0


def test_model_response_and_state_space_agree(designs):
    fit = _design(designs, "ModePlant").identification.nominal
    f = np.array([1.0, 30.0, 36.0, 100.0])
    ss = fit.model()
    z = np.exp(2j * np.pi * f / fit.fs_hz)
    a, b, c = (np.asarray(m) for m in (ss.A, ss.B, ss.C))
    p = np.array([(c @ np.linalg.solve(zi * np.eye(a.shape[0]) - a, b)).item() for zi in z])
    np.testing.assert_allclose(z * p, fit.response(f), rtol=1e-9)


def _reproduce(tmp_path, spec):
    out = tmp_path / "out"
    assert main(["reproduce", "--quick", "--quiet", "--out", str(out), "--plant", spec]) == 0
    return json.loads((out / "metrics.json").read_text())


def _check_reproduce(m, freqs):
    assert m["freqs_hz"] == list(freqs)
    assert set(m["table3"]["PID"]) == {f"{f:g}" for f in freqs}
    assert m["loop_design"]["measured_bandwidth_hz"] > 0
    assert "saturated_fraction" in m


def test_reproduce_quick_on_the_lag_plant(tmp_path):
    m = _reproduce(tmp_path, "tests.plants:LagPlant")
    _check_reproduce(m, (1.0, 10.0, 50.0, 100.0))
    assert m["warnings"] == []


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "warned"),
    [
        ("FeedthroughPlant", False),
        ("ModePlant", False),
        ("SmallStrokeLagPlant", True),
        ("LongStrokeModePlant", True),
    ],
)
def test_reproduce_quick_on_every_plant_class(tmp_path, name, warned):
    plant = getattr(plants, name)()
    m = _reproduce(tmp_path, f"tests/plants.py:{name}")
    _check_reproduce(m, tuple(getattr(plant, "reference_freqs_hz", (1.0, 10.0, 50.0, 100.0))))
    assert bool(m["warnings"]) == warned


def test_a_second_mode_is_fitted_only_when_the_data_ask_for_it():
    from piezo_opt.control.loop_model import LoopModelFit, fit_loop_model

    f = np.geomspace(20.0, 4000.0, 120)
    two = LoopModelFit("lag+2 modes", 5.0, 2000.0, ((300.0, 0.02), (900.0, 0.03)), 0.0, 1, 1e4)
    fit = fit_loop_model(f, two.response(f), 1e4)
    assert fit.order == "lag+2 modes"
    assert [m[0] for m in fit.modes] == pytest.approx([300.0, 900.0], rel=1e-3)
    one = LoopModelFit("lag+mode", 5.0, 2000.0, ((300.0, 0.02),), 0.0, 1, 1e4)
    assert fit_loop_model(f, one.response(f), 1e4).order == "lag+mode"


def test_a_loop_slower_than_the_lowest_reference_is_an_error():
    with pytest.raises(RuntimeError, match="slower than the lowest reference frequency 20 Hz"):
        design_black_box(plants.ModePlant(), reference_freqs_hz=(20.0, 40.0))


def test_a_bandwidth_the_plant_does_not_confirm_is_an_error(monkeypatch):
    from piezo_opt.control import loop_design

    monkeypatch.setattr(loop_design, "_closed_loop_bandwidth", lambda _p, _g, _i, bw, _s: 1.5 * bw)
    with pytest.raises(RuntimeError, match="differs from the designed"):
        design_black_box(plants.LagPlant())


def test_margins_are_relaxed_in_the_stated_steps_when_the_references_ask_for_more():
    from piezo_opt.control.loop_design import RELAXATION_STEPS, relaxation_ladder

    bb = design_black_box(plants.DelayPlant((40.0,)))
    ladder = relaxation_ladder(6.0, 45.0, 6.0)
    assert ladder[0] == (6.0, 45.0, 6.0) and ladder[1:] == list(RELAXATION_STEPS)
    # the default margins give ~37 Hz, the first relaxed step ~46 Hz
    assert bb.relaxation_step == 1
    assert bb.margin_limits == RELAXATION_STEPS[0]
    d = bb.design
    gm, pm, ms = RELAXATION_STEPS[0]
    assert d.worst_gain_margin_db >= gm and d.worst_phase_margin_deg >= pm
    assert d.worst_sensitivity_peak_db <= ms
    assert d.worst_phase_margin_deg < 45.0  # the requested margin is what had to give
    assert d.bandwidth_hz >= 40.0
    assert "relaxed to step 1 of 3 (GM >= 6 dB, PM >= 35 deg, Ms <= 7 dB)" in bb.reason
    assert "PM >= 45 deg, Ms <= 6 dB: the best loop (pi," in bb.reason
    assert "slower than the lowest reference frequency 40 Hz" in bb.warnings[0]
    assert bb.to_dict()["relaxation_step"] == 1
    assert bb.to_dict()["warnings"] == list(bb.warnings)
    strict = design_black_box(plants.DelayPlant((1.0,)))
    assert strict.relaxation_step == 0 and strict.warnings == ()
    assert strict.design.worst_phase_margin_deg >= 45.0


def test_no_relaxation_step_is_an_error_naming_the_best_margins_reached():
    with pytest.raises(RuntimeError, match=r"at any step down to the floor GM >= 4 dB") as err:
        design_black_box(plants.DelayPlant((100.0,)))
    text = str(err.value)
    assert "the best loop (pi, " in text and "under GM >= 4 dB, PM >= 25 deg" in text
    assert "reaching GM" in text and "slower than the lowest reference frequency 100 Hz" in text
    with pytest.raises(RuntimeError, match="slower than the lowest reference frequency 40 Hz"):
        design_black_box(plants.DelayPlant((40.0,)), relax=False)


def test_reproduce_warns_when_the_margins_were_relaxed(tmp_path):
    m = _reproduce(tmp_path, "tests.plants:DelayPlant")
    assert m["loop_design"]["relaxation_step"] == 1
    assert any("margins were relaxed to step 1" in w for w in m["warnings"])
