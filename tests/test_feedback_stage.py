"""The feedback design on the built-in stage's own linear models, checked with python-control."""

import control
import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.control.pid import controller_tf
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories


@pytest.fixture(scope="module")
def stage():
    return PiezoStage()


@pytest.fixture(scope="module")
def design(stage):
    return design_for_stage(stage)


def test_margins_hold_on_every_design_model(stage, design):
    c = controller_tf(design.gains)
    f = np.geomspace(0.1, 0.4999 * stage.fs, 20_000)
    w = 2 * np.pi * f
    for label, g in stage.design_models().items():
        loop = control.series(c, g)
        resp = control.frequency_response(loop, w)
        gm, pm, *_ = control.stability_margins(control.frd(resp.complex.ravel(), w))
        assert 20 * np.log10(gm) >= 6.0 - 0.05, label
        assert pm >= 45.0 - 0.1, label
        s = control.frequency_response(control.feedback(1, loop), w)
        assert 20 * np.log10(np.max(np.abs(s.complex))) <= 6.0 + 0.05, label
        poles = control.feedback(loop, 1).poles()
        assert np.max(np.abs(poles)) < 1.0, label


def test_design_reports_python_control_figures(design):
    assert design.stable
    assert design.gain_margin_db >= 6.0
    assert design.phase_margin_deg >= 45.0
    assert design.sensitivity_peak_db <= 6.0
    assert design.bandwidth_hz > 60.0  # well above the ≈ 30 Hz pure-integrator limit


def test_designed_loop_is_stable_on_the_nonlinear_stage(stage, design):
    """Tracking error stays small and bounded over many periods at 100 Hz."""
    res = simulate(
        stage, trajectories.sine(100.0, n_periods=20), feedback=design.controller(), window="all"
    )
    late = res.e[res.t > 0.15]
    assert np.max(np.abs(late)) < 10.0
    assert res.n_saturated == 0


def test_design_written_by_0_1_loads_and_matches_a_fresh_design(design):
    """``piezo-opt design-pid`` of 0.1 wrote tests/data/feedback_v0_1.json."""
    from pathlib import Path

    from piezo_opt.control.design import FeedbackDesign

    loaded = FeedbackDesign.load(Path(__file__).parent / "data" / "feedback_v0_1.json")
    assert loaded.gains == design.gains
    assert loaded.structure == design.structure
    assert loaded.to_dict() == design.to_dict()
    e = 0.5 * np.sin(2 * np.pi * 50.0 * np.arange(2000) / 20_000.0)
    u_ff = np.full(e.size, 5.0)
    np.testing.assert_array_equal(
        loaded.controller().run(e, u_ff), design.controller().run(e, u_ff)
    )
