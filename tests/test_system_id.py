import numpy as np
import pytest

from piezo_opt.control.frf import measure_response
from piezo_opt.control.loop import analyse_loop
from piezo_opt.control.loop_design import design_for_plant
from piezo_opt.control.loop_model import fit_loop_model
from piezo_opt.plant.protocol import FunctionPlant
from piezo_opt.plant.stage import PiezoStage


def test_fit_recovers_a_known_loop_model():
    from piezo_opt.control.loop_model import LoopModelFit

    true = LoopModelFit("lag+mode", 8.0, 3000.0, ((1500.0, 0.03),), 0.0, 1, 20_000.0)
    model = true.model()
    state = {"x": np.zeros(model.nstates)}
    a, b, c, d = (np.asarray(m) for m in (model.A, model.B, model.C, model.D))

    def step(u):  # returns y after the sample, as a Plant does
        state["x"] = a @ state["x"] + b.ravel() * u
        return float((c @ state["x"]).item() + d.item() * 0.0)

    plant = FunctionPlant(step, fs=20_000.0, reset=lambda: state.update(x=np.zeros(model.nstates)))
    # lines 50-6000 Hz every 50 Hz (period 400 samples), 1 V around 0 V
    r = measure_response(plant, 0.0, 1.0, 400, np.arange(1, 121))
    fit = fit_loop_model(r.f_hz, r.response, 20_000.0)
    assert fit.order == "lag+mode"
    assert fit.delay_samples == 1
    assert fit.gain_um_per_v == pytest.approx(8.0, rel=1e-3)
    assert fit.lag_hz == pytest.approx(3000.0, rel=1e-3)
    assert fit.modes[0][0] == pytest.approx(1500.0, rel=1e-3)
    assert fit.modes[0][1] == pytest.approx(0.03, rel=1e-2)
    assert fit.fit_error < 1e-3
    assert fit.at_bounds == ()


def test_black_box_design_meets_margins_on_the_true_stage():
    """The stage hidden behind a step function: identified models, then the true models."""
    stage = PiezoStage(seed=0)
    black_box = FunctionPlant(stage.step, fs=stage.fs, reset=stage.reset)
    design, models = design_for_plant(black_box)
    # nominal, two more operating points, the slope extremes, the modes shifted ±10 % (also
    # at the largest slope)
    assert len(models) == 9
    for label, g in stage.design_models().items():
        rep = analyse_loop(g, design.gains)
        assert rep.stable, label
        assert rep.gain_margin_db >= 6.0, label
        assert rep.phase_margin_deg >= 45.0, label
        assert rep.sensitivity_peak_db <= 6.0, label
    assert design.bandwidth_hz > 100.0
