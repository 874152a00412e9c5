"""Robustness study of the learners: verdict rules, confusion matrix and the filter as data.

Hand-made rows check the arithmetic; the learning filter of the built-in stage checks
``predicted_contraction`` against the design report and the plain-data round trip the
study's bundle relies on.
"""

import math

import numpy as np
import pytest

from piezo_opt.cli import build_parser
from piezo_opt.control.design import design_for_stage, stage_model_set
from piezo_opt.control.robust import slope_extreme_models
from piezo_opt.learning.filter import LearningFilter
from piezo_opt.learning.ilc import filter_for_trajectory, predicted_contraction
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories
from piezo_opt.studies.robustness import (
    ONLINE_CONTROLLER,
    PAPER_CONTROLLER,
    REJECTED_CONTROLLER,
    NominalBundle,
    RobustnessConfig,
    confusion_matrix,
    learning_verdict,
    markdown_summary,
)


@pytest.fixture(scope="module")
def loop_filter():
    stage = PiezoStage(seed=0)
    design = design_for_stage(stage)
    traj = trajectories.sine(100.0, n_periods=5, fs_hz=stage.fs)
    models = list(stage_model_set(stage).values())
    filt, report = filter_for_trajectory(traj, models, design.controller())
    return stage, design, models, filt, report


# -- measured verdict ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("e_rms", "verdict"),
    [
        ([1.0, 0.6, 0.4], "contracts"),
        ([1.0, 0.5], "contracts"),  # exactly halved
        ([1.0, 0.45, 0.454], "contracts"),  # a 0.9 % rise is within the 2 % tolerance
        ([1.0, 0.4, 0.42], "diverges"),  # a 5 % rise
        ([1.0, 0.8, 0.7], "diverges"),  # monotone but not halved
        ([1.0, 1.2, 0.3], "diverges"),  # halved after a rise
    ],
)
def test_learning_verdict_halved_and_monotone(e_rms, verdict):
    assert learning_verdict(e_rms) == verdict


def test_learning_verdict_settings_and_errors():
    assert learning_verdict([1.0, 0.8, 0.7], cut=0.75) == "contracts"
    assert learning_verdict([1.0, 0.4, 0.42], rise_tol=0.1) == "contracts"
    with pytest.raises(ValueError, match="at least 2 runs"):
        learning_verdict([1.0])
    with pytest.raises(ValueError, match="finite and > 0"):
        learning_verdict([1.0, math.nan])
    with pytest.raises(ValueError, match="finite and > 0"):
        learning_verdict([1.0, 0.0])


# -- confusion matrix ----------------------------------------------------------------------------
def _rows(name, predicted, measured, n, **extra):
    return [
        {"controller": name, "predicted_verdict": predicted, "measured_verdict": measured, **extra}
        for _ in range(n)
    ]


@pytest.fixture
def hand_rows():
    return [
        *_rows(ONLINE_CONTROLLER, "contracts", "contracts", 5, loop_stable=True),
        *_rows(ONLINE_CONTROLLER, "contracts", "diverges", 1, loop_stable=True),
        *_rows(PAPER_CONTROLLER, "diverges", "diverges", 4, loop_stable=True),
        *_rows(PAPER_CONTROLLER, "diverges", "contracts", 1, loop_stable=True),
        *_rows(REJECTED_CONTROLLER, "diverges", "diverges", 3, loop_stable=True),
        # left out: an unstable loop, and a unit the check could not predict
        *_rows(REJECTED_CONTROLLER, "contracts", "contracts", 1, loop_stable=False),
        *_rows(PAPER_CONTROLLER, "not predicted: unstable", "diverges", 1, loop_stable=True),
    ]


def test_confusion_matrix_arithmetic(hand_rows):
    c = confusion_matrix(hand_rows)
    assert c.n == 14 and c.n_excluded == 2
    assert c.matrix == {
        "contracts": {"contracts": 5, "diverges": 1},
        "diverges": {"contracts": 1, "diverges": 7},
    }
    assert c.recall == {"contracts": pytest.approx(5 / 6), "diverges": pytest.approx(7 / 8)}
    assert c.balanced_accuracy == pytest.approx((5 / 6 + 7 / 8) / 2)
    assert c.accuracy == pytest.approx(12 / 14)
    assert c.class_fractions == {
        "contracts": pytest.approx(6 / 14),
        "diverges": pytest.approx(8 / 14),
    }
    assert c.per_controller[PAPER_CONTROLLER] == {
        "contracts": {"contracts": 0, "diverges": 0},
        "diverges": {"contracts": 1, "diverges": 4},
    }
    assert c.per_controller[REJECTED_CONTROLLER]["diverges"]["diverges"] == 3


def test_confusion_matrix_with_one_measured_class_has_no_balanced_accuracy():
    c = confusion_matrix(_rows(ONLINE_CONTROLLER, "contracts", "contracts", 3))
    assert c.recall == {"contracts": 1.0, "diverges": None}
    assert c.balanced_accuracy is None and c.accuracy == 1.0
    empty = confusion_matrix([])
    assert empty.n == 0 and empty.balanced_accuracy is None and empty.accuracy is None


def test_confusion_matrix_rejects_an_unknown_measured_verdict():
    with pytest.raises(ValueError, match="measured_verdict"):
        confusion_matrix(_rows(ONLINE_CONTROLLER, "contracts", "stalls", 1))


def test_markdown_summary_prints_learning_and_confusion(hand_rows):
    online = {
        "n": 4,
        "n_stable_loop": 3,
        "halved_fraction": 2 / 3,
        "monotone_fraction": 0.75,
        "e_rms_first_um_median": 1.0,
        "e_rms_final_um_median": 0.25,
    }
    summary = {
        "controllers": {"PID": {"100": {"e_rms_um_median": 4.1, "e_rms_um_p95": 5.0}}},
        "online": {"100": {ONLINE_CONTROLLER: online}},
        "learning_filter": {"100": {"gamma": 0.5, "q_cutoff_hz": 904.7, "max_contraction": 0.8}},
        "confusion": confusion_matrix(hand_rows),
    }
    text = markdown_summary(summary)
    assert "| PID | 4.1 / 5 |" in text
    assert "| 100 | 0.5, 905 Hz | OnlineRBFNN+FB | 3 / 4 | 66.7 % | 75.0 % | 1 → 0.25 |" in text
    assert "| contracts | 5 | 1 |" in text and "| diverges | 1 | 7 |" in text
    assert "balanced accuracy 85.4 %" in text and "14 cases, 2 excluded" in text


# -- the learning filter as the study uses it ---------------------------------------------------
def test_predicted_contraction_is_the_design_check(loop_filter):
    _, design, models, filt, report = loop_filter
    per_harmonic, worst = predicted_contraction(filt, models, design.controller())
    np.testing.assert_allclose(per_harmonic, report["contraction"], rtol=1e-12)
    assert worst == pytest.approx(report["max_contraction"], rel=1e-12)
    assert per_harmonic.size == (filt.n_period - 1) // 2
    # the gains give the same loop as the controller object
    _, worst_gains = predicted_contraction(filt, models, design.gains)
    assert worst_gains == pytest.approx(worst, rel=1e-9)


def test_gamma_two_keeps_q_and_the_check_rejects_it(loop_filter):
    stage, design, _, filt, _ = loop_filter
    g2 = filt.with_gamma(2.0)
    assert g2.gamma == 2.0 and g2.q_cutoff_hz == filt.q_cutoff_hz
    np.testing.assert_array_equal(g2.q_gain, filt.q_gain)
    np.testing.assert_allclose(g2.l_gain, filt.l_gain * 2.0 / filt.gamma, rtol=1e-15)
    unit = slope_extreme_models(stage.params)
    _, ok = predicted_contraction(filt, unit, design.gains)
    _, bad = predicted_contraction(g2, unit, design.gains)
    assert ok < 1.0 < bad
    with pytest.raises(ValueError, match="gamma"):
        filt.with_gamma(0.0)


def test_predicted_contraction_errors(loop_filter):
    _, design, models, filt, _ = loop_filter
    with pytest.raises(ValueError, match="at least one model"):
        predicted_contraction(filt, [], design.gains)
    with pytest.raises(ValueError, match="unstable"):
        predicted_contraction(filt, [models[0] * 50.0], design.gains)
    with pytest.raises(ValueError, match="controller"):
        predicted_contraction(filt, models, "PID")


def test_filter_round_trips_as_plain_data_in_the_bundle(loop_filter):
    _, _, _, filt, _ = loop_filter
    back = LearningFilter.from_dict(filt.to_dict())
    for name in ("freqs_hz", "l_gain", "q_gain"):
        np.testing.assert_array_equal(getattr(back, name), getattr(filt, name))
    assert (back.gamma, back.q_cutoff_hz, back.fs_hz, back.n_period) == (
        filt.gamma,
        filt.q_cutoff_hz,
        filt.fs_hz,
        filt.n_period,
    )
    data = filt.to_dict()
    del data["q_gain"]
    with pytest.raises(ValueError, match="lacks q_gain"):
        LearningFilter.from_dict(data)
    short = {**filt.to_dict(), "q_gain": [1.0, 0.5]}
    with pytest.raises(ValueError, match="q_gain"):
        LearningFilter.from_dict(short)
    bundle = NominalBundle(
        nominal=None,
        design=None,
        freqs_hz=(),
        feedforward_v={},
        network={},
        nominal_metrics={},
        seed=0,
        learning_filters={"100": filt.to_dict()},
    )
    np.testing.assert_array_equal(bundle.learning_filter(100.0).l_gain, filt.l_gain)
    with pytest.raises(ValueError, match="no learning filter for 50 Hz"):
        bundle.learning_filter(50.0)


def test_ten_runs_by_default():
    assert RobustnessConfig().online_runs == 10
    args = build_parser().parse_args(["sweep", "robustness"])
    assert args.online_runs == 10 and args.online_freqs == [50.0, 100.0]
    assert RobustnessConfig().online_freqs_hz == (50.0, 100.0)


# -- result objects ------------------------------------------------------------------------------
def test_confusion_matrix_plain_form_keeps_its_keys_in_order(hand_rows):
    c = confusion_matrix(hand_rows)
    plain = c.to_dict()
    assert list(plain) == [
        "n",
        "n_excluded",
        "matrix",
        "per_controller",
        "class_fractions",
        "recall",
        "balanced_accuracy",
        "accuracy",
    ]
    assert plain["n"] == c.n == 14 and plain["matrix"] == c.matrix


def test_summary_object_and_its_plain_form_print_the_same_markdown(hand_rows):
    from piezo_opt.studies.robustness import RobustnessSummary, summarise

    rows = [
        {**r, "case_id": f"stage-{i:04d}", "freq_hz": 100.0, "e_rms_um": 1.0, "e_max_um": 2.0}
        for i, r in enumerate(hand_rows)
    ]
    for r in rows:  # the learning columns _online_summary reads
        r.update(
            e_rms_first_um=2.0,
            max_run_ratio=0.5,
            halved=True,
            predicted_first_ratio=0.5,
            measured_first_ratio=0.5,
            loop_gain_margin_db=6.0,
            loop_phase_margin_deg=40.0,
        )
    summary = summarise(rows)
    assert isinstance(summary, RobustnessSummary)
    plain = summary.to_dict()
    # no bundle, no run: the optional entries are left out of the file, not written as null
    assert "learning_filter" not in plain and "wall_time_s" not in plain
    assert list(plain)[:5] == ["n_stages", "n_failed", "failures", "controllers", "online"]
    assert plain["loop"] == summary.loop and summary.loop["unstable_stages"] == 1
    assert plain["confusion"] == confusion_matrix(rows).to_dict()
    assert markdown_summary(summary) == markdown_summary(plain)
