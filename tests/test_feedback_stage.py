"""The feedback designs of the built-in stage, checked with python-control.

The default (``design_for_stage(stage)``) is the PI + notch + low-pass over the unit variation
model set; the near-inversion PI + notch on the stage's own ``design_models()``
(``robust=False``) is the design of 0.1.
"""

import math

import control
import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage, design_over_variation
from piezo_opt.control.pid import controller_tf
from piezo_opt.control.robust import (
    analysis_grid,
    evaluate_units,
    loop_figures,
    ss_freqresp,
    variation_model_set,
)
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories


@pytest.fixture(scope="module")
def stage():
    return PiezoStage()


@pytest.fixture(scope="module")
def design(stage):
    return design_for_stage(stage)


@pytest.fixture(scope="module")
def old_design(stage):
    return design_for_stage(stage, robust=False)


def _pc_margins(c, g, w):
    """GM [dB], PM [deg], |S| peak [dB], spectral radius from python-control on grid w."""
    loop = control.series(c, g)
    resp = control.frequency_response(loop, w)
    gm, pm, *_ = control.stability_margins(control.frd(resp.complex.ravel(), w))
    s = control.frequency_response(control.feedback(1, loop), w)
    ms = 20 * np.log10(np.max(np.abs(s.complex)))
    rho = np.max(np.abs(control.feedback(loop, 1).poles()))
    return 20 * np.log10(gm), pm, ms, rho


def test_default_is_the_notch_lowpass_over_the_variation(design):
    assert design.structure == "pi_notch_lowpass"
    assert design.gains.lowpass_hz is not None and design.gains.lowpass_order == 2
    assert design.gains.notch_hz is not None
    assert design.stable
    assert design.bandwidth_hz >= 150.0  # the loop-design target for the default
    assert design.worst_gain_margin_db >= 6.0
    assert design.worst_phase_margin_deg >= 30.0
    assert design.worst_sensitivity_peak_db <= 6.0
    assert design.gain_margin_db >= design.worst_gain_margin_db
    assert design.worst_bandwidth_hz <= design.bandwidth_hz


def test_default_reports_match_python_control_on_a_dense_grid(design):
    """The reported models (nominal and the set's binding models) on a 20 000-point grid."""
    models = variation_model_set()
    c = controller_tf(design.gains)
    w = 2 * np.pi * np.geomspace(0.1, 0.4999 * 20_000.0, 20_000)
    om = analysis_grid(20_000.0, 3000)
    ctrl = control.ss(c)
    figs = {k: loop_figures(m, ctrl, om) for k, m in models.items()}
    worst_gm = min(figs, key=lambda k: figs[k].gain_margin_db)
    for label in ("nominal", worst_gm):
        gm, pm, ms, rho = _pc_margins(c, models[label], w)
        assert gm >= 6.0 - 0.05, label
        assert pm >= 30.0 - 0.1, label
        assert ms <= 6.0 + 0.05, label
        assert rho < 1.0, label
    nom = design.reports[0]
    gm, pm, ms, _ = _pc_margins(c, models["nominal"], w)
    assert gm == pytest.approx(nom.gain_margin_db, abs=0.05)
    assert pm == pytest.approx(nom.phase_margin_deg, abs=0.1)
    assert ms == pytest.approx(nom.sensitivity_peak_db, abs=0.05)


def test_default_meets_the_margins_on_every_model_of_the_set(design):
    ctrl = control.ss(controller_tf(design.gains))
    om = analysis_grid(20_000.0, 3000)
    for label, m in variation_model_set().items():
        f = loop_figures(m, ctrl, om)
        assert f.stable, label
        assert f.gain_margin_db >= 6.0, label
        assert f.phase_margin_deg >= 30.0, label
        assert f.sensitivity_peak_db <= 6.0 + 1e-9, label


def test_default_is_stable_with_margins_on_drawn_units(design):
    """A seeded sample of units (each at both slope extremes, its own discrete model)."""
    ev = evaluate_units(controller_tf(design.gains), n_units=20, seed=7)
    summ = ev.summary()
    assert summ["n_stable"] == 20
    assert summ["n_margins_met"] == 20
    assert ev.nominal.bandwidth_hz == pytest.approx(design.bandwidth_hz, rel=0.01)


def test_default_design_is_cached_and_other_margins_are_met(stage, design):
    """The stage's design is cached; other margins give another design that meets them.

    Its time is measured by ``benchmarks/bench_loop_design.py``, not asserted here.
    """
    other = design_over_variation(stage.params, pm_min_deg=31.0)
    assert other.worst_phase_margin_deg >= 31.0
    assert design_for_stage(stage) is design


def test_variation_design_takes_other_structures():
    lp = design_over_variation(structure="pi_lowpass")
    assert lp.structure == "pi_lowpass" and lp.gains.notch_hz is None
    assert lp.bandwidth_hz >= 150.0 and lp.worst_phase_margin_deg >= 30.0
    with pytest.raises(ValueError, match="structure"):
        design_over_variation(structure="pi_ppf")


def test_margins_hold_on_every_design_model(stage, old_design):
    """The 0.1 design (robust=False) on the stage's own design models."""
    design = old_design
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


def test_design_reports_python_control_figures(old_design):
    design = old_design
    assert design.stable
    assert design.gain_margin_db >= 6.0
    assert design.phase_margin_deg >= 45.0
    assert design.sensitivity_peak_db <= 6.0
    assert design.bandwidth_hz > 60.0  # well above the ≈ 30 Hz pure-integrator limit


def test_designed_loop_is_stable_on_the_nonlinear_stage(stage, old_design):
    """The 0.1 design: tracking error stays small and bounded over many periods at 100 Hz."""
    res = simulate(
        stage,
        trajectories.sine(100.0, n_periods=20),
        feedback=old_design.controller(),
        window="all",
    )
    late = res.e[res.t > 0.15]
    assert np.max(np.abs(late)) < 10.0
    assert res.n_saturated == 0


def test_default_loop_settles_on_the_nonlinear_stage_as_its_sensitivity_predicts(stage, design):
    """The default at 100 Hz: a periodic error of the size |S(j2π·100 Hz)|·amplitude.

    The PI + notch + low-pass has less gain at 100 Hz than the near-inversion design
    (|S| ≈ 0.55 against ≈ 0.2), so the feedback-only error is larger; it must settle (the
    per-period peak constant) near the linear prediction, without saturating.
    """
    traj = trajectories.sine(100.0, n_periods=20)
    res = simulate(stage, traj, feedback=design.controller(), window="all")
    n = round(stage.fs / 100.0)
    peaks = np.array([np.max(np.abs(res.e[i * n : (i + 1) * n])) for i in range(20)])
    np.testing.assert_allclose(peaks[5:], peaks[-1], rtol=0.01)
    w = np.array([2 * math.pi * 100.0])
    loop = ss_freqresp(stage.linear_model(), w) * ss_freqresp(
        control.ss(controller_tf(design.gains)), w
    )
    predicted = abs(1.0 / (1.0 + loop[0])) * 0.5 * np.ptp(traj.r)
    # the hysteresis (not in the linear model) adds ≈ 13 % at this amplitude
    assert 0.9 * predicted <= peaks[-1] <= 1.25 * predicted
    assert res.n_saturated == 0


def _float_leaves(d, path=""):
    """(path, value) of every number in a nested dict/list of a design's ``to_dict()``."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _float_leaves(v, f"{path}/{k}")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _float_leaves(v, f"{path}[{i}]")
    else:
        yield path, d


def test_design_written_by_0_1_loads_and_matches_a_fresh_design(old_design):
    """``piezo-opt design-pid`` of 0.1 wrote tests/data/feedback_v0_1.json (robust=False).

    The design is an optimisation: its result moves in the last digits with the BLAS kernel
    and CPU (measured against the file under OPENBLAS_CORETYPE = default / Haswell /
    Sandybridge / Prescott: gains up to 7.3e-12 relative, margins, bandwidths and crossovers
    up to 8.9e-11, the |S| peak's frequency up to 6.5e-9), so it is compared to 1e-8
    (1e-6 for that frequency): a changed design moves them by far more. The margins on
    python-control's default grid (``*_default_grid_*``, the diagnostic of why the design
    uses its own grid) sit on a sampling artefact and swing by 100 % between kernels; they
    are compared in kind only.
    """
    design = old_design
    from pathlib import Path

    from piezo_opt.control.design import FeedbackDesign

    loaded = FeedbackDesign.load(Path(__file__).parent / "data" / "feedback_v0_1.json")
    assert loaded.structure == design.structure
    got, want = loaded.to_dict(), design.to_dict()
    leaves_got, leaves_want = dict(_float_leaves(got)), dict(_float_leaves(want))
    assert leaves_got.keys() == leaves_want.keys()
    for path, value in leaves_want.items():
        if not isinstance(value, float) or "default_grid" in path:
            assert type(leaves_got[path]) is type(value), path
            if not isinstance(value, float):
                assert leaves_got[path] == value, path
            continue
        rel = 1e-6 if path.endswith("sensitivity_peak_hz") else 1e-8
        assert leaves_got[path] == pytest.approx(value, rel=rel), path
    e = 0.5 * np.sin(2 * np.pi * 50.0 * np.arange(2000) / 20_000.0)
    u_ff = np.full(e.size, 5.0)
    # the same law with gains 1e-11 apart: the outputs agree to far better than 1e-9 V
    np.testing.assert_allclose(
        loaded.controller().run(e, u_ff), design.controller().run(e, u_ff), rtol=0, atol=1e-9
    )


def test_default_design_saves_and_loads(design, tmp_path):
    from piezo_opt.control.design import FeedbackDesign

    loaded = FeedbackDesign.load(design.save(tmp_path / "feedback.json"))
    assert loaded.to_dict() == design.to_dict()
    e = 0.5 * np.sin(2 * np.pi * 50.0 * np.arange(2000) / 20_000.0)
    u_ff = np.full(e.size, 5.0)
    np.testing.assert_array_equal(
        loaded.controller().run(e, u_ff), design.controller().run(e, u_ff)
    )


def test_stage_model_set_is_what_each_design_covers():
    from piezo_opt.control.design import stage_model_set
    from piezo_opt.control.robust import variation_model_set
    from piezo_opt.plant.stage import PiezoStage as Stage

    stage = Stage()
    robust = stage_model_set(stage)
    assert list(robust) == list(variation_model_set(nominal=stage.params))
    assert next(iter(robust)) == "nominal" and len(robust) == 49
    assert list(stage_model_set(stage, robust=False)) == list(stage.design_models())


def test_plot_loop_draws_a_large_set_as_one_family():
    from piezo_opt.control.design import design_for_stage, stage_model_set
    from piezo_opt.plant.stage import PiezoStage as Stage
    from piezo_opt.plotting.loop import plot_loop

    stage = Stage()
    models = stage_model_set(stage)
    fig = plot_loop(design_for_stage(stage), list(models.values()), labels=list(models))
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert texts == ["nominal", f"{len(models) - 1} other models of the set"]
    assert len(fig.axes[0].get_lines()) >= len(models)  # every model is drawn
