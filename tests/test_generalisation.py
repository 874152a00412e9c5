"""Tests of the generalisation study: raster scans, the central-line mask, supercycles and the
study on the quick context (units: µm, s, Hz)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_opt import signals as tr
from piezo_opt.learning.ilc import PeriodicILC, filter_for_trajectory
from piezo_opt.learning.periodic import period_samples
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.studies import generalisation as gen
from piezo_opt.studies.reproduce import generalisation_study

FS_FINE = 1e6  # high rate for the finite-difference cross-checks


# --------------------------------------------------------------------------------------
# raster
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("turnaround", [0.05, 0.1, 0.5, 1.0])
def test_raster_shape_and_line_speed(turnaround):
    traj = tr.raster(10.0, offset_um=40.0, amplitude_um=30.0, turnaround=turnaround, n_periods=2)
    assert traj.period_s == pytest.approx(0.1)
    assert traj.n_samples == 4000
    # starts at rest at the bottom turning point, the top is reached at half a period
    assert traj.r[0] == pytest.approx(10.0) and traj.v[0] == pytest.approx(0.0, abs=1e-9)
    assert traj.r.min() == pytest.approx(10.0) and traj.r.max() == pytest.approx(70.0)
    assert traj.r[1000] == pytest.approx(70.0)
    # trace up, retrace down, mirror images of each other
    np.testing.assert_allclose(traj.r[1000:2000], 80.0 - traj.r[:1000], atol=1e-9)
    np.testing.assert_allclose(traj.v[1000:2000], -traj.v[:1000], atol=1e-6)
    # the constant-velocity part of each line: the central 1 - turnaround
    speed = 2 * 30.0 / (0.05 * (1 - 0.3 * turnaround))
    assert np.max(np.abs(traj.v)) == pytest.approx(speed)
    tl = np.mod(traj.t, 0.05) / 0.05
    linear = np.abs(tl - 0.5) < 0.5 * (1 - turnaround) - 1e-3
    if turnaround < 1.0:
        np.testing.assert_allclose(np.abs(traj.v[linear]), speed)
        np.testing.assert_allclose(traj.a[linear], 0.0, atol=1e-6)
        assert not linear.all()
    # peak acceleration 4 v / T_turn, at the turning points
    assert np.max(np.abs(traj.a)) == pytest.approx(4 * speed / (turnaround * 0.05), rel=1e-3)
    assert traj.name == "raster 10 Hz lines"


@pytest.mark.parametrize("turnaround", [0.1, 1.0])
def test_raster_derivatives_match_finite_differences_and_are_continuous(turnaround):
    traj = tr.raster(50.0, turnaround=turnaround, fs_hz=FS_FINE, n_periods=2)
    dt = traj.dt_s
    for prev, deriv in ((traj.r, traj.v), (traj.v, traj.a), (traj.a, traj.jerk)):
        fd = np.gradient(prev, dt, edge_order=2)
        scale = np.max(np.abs(deriv))
        assert np.max(np.abs(fd - deriv)) <= 2e-3 * scale
    # r, v, a and jerk continuous (C³): no jump between samples beyond the slope of the signal
    for prev, sig in ((traj.v, traj.r), (traj.a, traj.v), (traj.jerk, traj.a)):
        assert np.max(np.abs(np.diff(sig))) <= 1.01 * np.max(np.abs(prev)) * dt
    assert np.max(np.abs(np.diff(traj.jerk))) <= 1e-2 * np.max(np.abs(traj.jerk))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"amplitude_um": 0.0}, "amplitude_um must be positive"),
        ({"turnaround": 0.0}, r"turnaround must lie in \(0, 1\]"),
        ({"turnaround": 1.5}, r"turnaround must lie in \(0, 1\]"),
        ({"offset_um": 80.0}, "raster reference spans"),
        ({"line_rate_hz": 10_000.0}, "line_rate_hz"),
        ({"line_rate_hz": -1.0}, "line_rate_hz must be positive"),
        ({"turnaround": float("nan")}, "turnaround must be finite"),
        ({"n_periods": 2, "duration_s": 0.1}, "either n_periods or duration_s"),
    ],
)
def test_raster_errors(kwargs, match):
    args = {"line_rate_hz": 10.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        tr.raster(args.pop("line_rate_hz"), **args)


def test_central_line_mask():
    traj = tr.raster(10.0, turnaround=0.1, n_periods=2)
    mask = tr.central_line_mask(traj)
    assert mask.shape == (traj.n_samples,)
    assert mask.mean() == pytest.approx(0.8, abs=2e-3)
    # with 10 % turnarounds the scored 80 % is inside the constant-velocity part
    speed = np.max(np.abs(traj.v))
    np.testing.assert_allclose(np.abs(traj.v[mask]), speed)
    # first line: samples 100 … 900 of 1000 (10 % left out at each end)
    first = np.flatnonzero(mask[:1000])
    assert first[0] == 100 and first[-1] == 900
    assert tr.central_line_mask(traj, 1.0).all()
    with pytest.raises(ValueError, match=r"fraction must lie in \(0, 1\]"):
        tr.central_line_mask(traj, 0.0)
    with pytest.raises(ValueError, match=r"fraction must lie in \(0, 1\]"):
        tr.central_line_mask(traj, 1.2)
    with pytest.raises(ValueError, match="not periodic"):
        tr.central_line_mask(tr.from_samples(traj.t, traj.r))


# --------------------------------------------------------------------------------------
# supercycle
# --------------------------------------------------------------------------------------
def test_supercycle_of_70_hz_at_20_khz_is_7_periods():
    assert tr.supercycle_periods(1 / 70.0, 20_000.0) == 7
    assert tr.supercycle_periods(1 / 50.0, 20_000.0) == 1
    assert tr.supercycle_periods(1 / 30.0, 20_000.0) == 3
    sine = tr.sine(70.0, n_periods=14)
    with pytest.raises(ValueError, match="supercycle"):
        period_samples(sine)
    cycle = tr.supercycle(sine)
    assert period_samples(cycle) == 2000
    assert cycle.period_s == pytest.approx(0.1)
    np.testing.assert_array_equal(cycle.r, sine.r)
    assert cycle.last_period_mask().sum() == 2000
    whole = tr.sine(50.0)
    assert tr.supercycle(whole) is whole


def test_supercycle_errors():
    with pytest.raises(ValueError, match="fewer than its supercycle of 7 periods"):
        tr.supercycle(tr.sine(70.0, n_periods=3))
    with pytest.raises(ValueError, match="needs a periodic trajectory"):
        tr.supercycle(tr.from_samples(np.arange(10) / 20_000.0, np.zeros(10)))
    with pytest.raises(ValueError, match="no whole number of samples within 5 periods"):
        tr.supercycle_periods(1 / 70.0, 20_000.0, max_periods=5)
    with pytest.raises(ValueError, match="period_s must be positive"):
        tr.supercycle_periods(0.0, 20_000.0)
    with pytest.raises(ValueError, match="max_periods"):
        tr.supercycle_periods(0.01, 20_000.0, max_periods=0)


def test_ilc_learns_on_a_supercycle(quick_context):
    ctx = quick_context
    cycle = tr.supercycle(tr.sine(70.0, n_periods=14, fs_hz=ctx.plant.fs))
    filt, _ = filter_for_trajectory(cycle, ctx.learning_models, ctx.pid())
    assert filt.n_period == 2000
    curve = PeriodicILC(3, learning_filter=filt).run(ctx.plant, cycle, ctx.pid(), seed=0)
    # measured 14.1 → 5.98 → 2.42 µm (0.17 of run 1, γ = 0.5 halving it per run): bound at 2×
    assert curve.e_rms_um[-1] < 0.35 * curve.e_rms_um[0]


# --------------------------------------------------------------------------------------
# the set of unseen references
# --------------------------------------------------------------------------------------
def test_mid_frequency():
    assert gen.mid_frequency((1.0, 10.0, 50.0, 100.0)) == 50.0
    assert gen.mid_frequency((100.0, 20.0, 5.0)) == 20.0
    with pytest.raises(ValueError, match="at least one frequency"):
        gen.mid_frequency(())


def test_sine_variants_stay_in_the_reference_range():
    kept, skipped = gen.sine_variants(PiezoStage(seed=0), 50.0)
    spans = sorted((o - a, o + a) for _, o, a, _ in kept)
    assert spans == [(10.0, 50.0), (30.0, 70.0), (50.0, 90.0)]
    # ×1.5 of the Table III amplitude needs 120 µm of the 80 µm range: left out, with the reason
    assert len(skipped) == 3 and all("×1.5" in k for k in skipped)
    assert all("outside the reference range 10–90 µm" in r for r in skipped.values())

    class Small:
        fs = 20_000.0
        reference_range_um = (2.0, 8.0)

    kept, _ = gen.sine_variants(Small(), 10.0, amplitude_scales=(0.5,), offset_shifts=(0.0,))
    assert [(o, a) for _, o, a, _ in kept] == [(5.0, 1.5)]


@pytest.mark.parametrize("quick", [False, True])
def test_unseen_trajectories(quick):
    plant = PiezoStage(seed=0)
    cases, skipped = gen.unseen_trajectories(plant, quick=quick)
    keys = [c.key for c in cases]
    if quick:
        assert keys == [
            "sine 70 Hz",
            "sine 50 Hz, amplitude ×0.5, offset +50 %",
            "raster 50 Hz lines",
        ]
    else:
        assert keys == [
            "sine 3 Hz",
            "sine 30 Hz",
            "sine 70 Hz",
            "sine 50 Hz, amplitude ×0.5, offset -50 %",
            "sine 50 Hz, amplitude ×0.5",
            "sine 50 Hz, amplitude ×0.5, offset +50 %",
            "polynomial T = 0.02 s",
            "raster 10 Hz lines",
            "raster 50 Hz lines",
        ]
    assert len(skipped) == 3
    for case in cases:
        traj = case.trajectory
        assert traj.fs_hz == plant.fs
        assert 10.0 - 1e-9 <= traj.r.min() and traj.r.max() <= 90.0 + 1e-9
        n = period_samples(traj)  # every cycle is a whole number of samples
        assert traj.n_samples >= 2 * n  # at least one settling cycle before the scored one
        assert case.window.any() and not case.window[: traj.n_samples - n].any()
    by_key = {c.key: c for c in cases}
    assert by_key["sine 70 Hz"].periods_per_cycle == 7
    raster = by_key["raster 50 Hz lines"]
    assert raster.window.sum() == pytest.approx(0.8 * period_samples(raster.trajectory), abs=2)


def test_check_set_is_disjoint_from_the_design_set_and_the_training():
    stage = PiezoStage(seed=0)
    check, skipped = gen.check_trajectories(stage)
    design, _ = gen.unseen_trajectories(stage)
    keys = [c.key for c in check]
    assert not set(keys) & {c.key for c in design}
    assert keys == [
        "sine 5 Hz",
        "sine 20 Hz",
        "sine 80 Hz",
        "sine 20 Hz, amplitude ×0.75, offset -25 %",
        "sine 20 Hz, amplitude ×0.75",
        "sine 20 Hz, amplitude ×0.75, offset +25 %",
        "sine 10 Hz, amplitude ×0.25",
        "polynomial T = 0.05 s",
        "raster 25 Hz lines",
    ]
    assert skipped == {}
    lo, hi = 10.0, 90.0
    for case in check:
        r = case.trajectory.r
        assert r.min() >= lo - 1e-9 and r.max() <= hi + 1e-9, case.key
        assert case.window.any()
    quarter = check[6].trajectory.r
    assert quarter.max() - quarter.min() == pytest.approx(20.0, rel=1e-3)


def test_unseen_trajectories_leave_out_the_trained_frequencies():
    cases, _ = gen.unseen_trajectories(PiezoStage(seed=0), freqs_hz=(3.0, 100.0))
    keys = [c.key for c in cases]
    assert "sine 3 Hz" not in keys and "sine 30 Hz" in keys
    assert "sine 100 Hz, amplitude ×0.5" in keys and "polynomial T = 0.02 s" in keys


# --------------------------------------------------------------------------------------
# the study on the quick context
# --------------------------------------------------------------------------------------
def test_generalisation_on_the_quick_context(quick_context):
    m = generalisation_study(quick_context, n_runs=2).to_dict()
    assert set(m) == {"trajectories", "targets", "ilc_runs", "line_fraction", "skipped"}
    assert m["ilc_runs"] == 2
    assert list(m["trajectories"]) == [
        c.key for c in gen.unseen_trajectories(quick_context.plant, quick=True)[0]
    ]
    for key, e in m["trajectories"].items():
        cells = e["controllers"]
        assert set(cells) == {*gen.CONTROLLERS, gen.ILC_LEARNED}, key
        for cell in cells.values():
            assert set(cell) == {"e_rms_um", "e_max_um", "saturated_fraction"}
            assert all(math.isfinite(v) for v in cell.values())
            assert 0 < cell["e_rms_um"] <= cell["e_max_um"]
            assert 0.0 <= cell["saturated_fraction"] <= 1.0
        # run 1 of ILC+FB has no feedforward: the PID alone
        assert cells["ILC+FB"] == cells["PID"]
        assert cells[gen.ILC_LEARNED]["e_rms_um"] < cells["PID"]["e_rms_um"]
        offline = cells["OfflineRBFNN+FB"]["e_rms_um"]
        memory = cells[gen.MEMORY_ROW]["e_rms_um"]
        assert e["verdicts"] == {
            "offline_le_iff_fb": offline <= cells["IFF+FB"]["e_rms_um"],
            "offline_le_half_pid": offline <= 0.5 * cells["PID"]["e_rms_um"],
            "memory_le_iff_fb": memory <= cells["IFF+FB"]["e_rms_um"],
            "memory_le_half_pid": memory <= 0.5 * cells["PID"]["e_rms_um"],
        }
    for name in ("offline_le_iff_fb", "memory_le_iff_fb", "memory_le_half_pid"):
        assert m["targets"][name] == all(e["verdicts"][name] for e in m["trajectories"].values())
    # the targets of docs/design.md §9 met, not only consistent. Measured (quick context,
    # seed 0), OfflineMemoryFF+FB / IFF+FB: 70 Hz 0.1135 / 0.298 µm, 50 Hz ×0.5 +50 %
    # 0.139 / 0.178 (the thinnest, 0.78), raster 50 Hz 0.118 / 0.254; / PID at most 0.023.
    # OfflineRBFNN+FB is at most 0.23× PID (raster) and misses IFF+FB on all three (§9: the
    # paper's features carry no memory), which is reported, not a target it meets.
    assert m["targets"]["memory_le_iff_fb"] and m["targets"]["memory_le_half_pid"]
    assert m["targets"]["offline_le_half_pid"]
    for key, e in m["trajectories"].items():
        cells = {c: v["e_rms_um"] for c, v in e["controllers"].items()}
        assert cells[gen.MEMORY_ROW] < 0.9 * cells["IFF+FB"], key
        assert cells[gen.MEMORY_ROW] < 0.05 * cells["PID"], key
        assert cells["OfflineRBFNN+FB"] < 0.45 * cells["PID"], key
    table = gen.markdown_generalisation(m)
    assert "ILC+FB after 2 runs" in table and "| raster 50 Hz lines |" in table
    assert "Memory ≤ IFF+FB" in table
    text = gen.format_generalisation(m)
    assert "targets: OfflineRBFNN+FB ≤ IFF+FB" in text and "not run: sine 50 Hz" in text
    assert f"targets: {gen.MEMORY_ROW} ≤ IFF+FB" in text
    with pytest.raises(ValueError, match="n_runs must be a positive integer"):
        gen.evaluate_unseen(quick_context, [], n_runs=0)


def test_ilc_that_cannot_run_is_reported_not_applicable(quick_context):
    # a period of 246.9… samples given as it is (no supercycle taken): the ILC refuses it
    traj = tr.sine(1 / 0.0123456789, n_periods=3, fs_hz=quick_context.plant.fs)
    case = gen.UnseenCase("odd", traj, traj.last_period_mask(), 1, "odd period")
    m = gen.evaluate_unseen(quick_context, [case], n_runs=2)
    e = m.trajectories["odd"]
    assert e["controllers"][gen.ILC_LEARNED] is None
    assert e["ilc_note"].startswith("n/a: ") and "not a whole number" in e["ilc_note"]
    assert "n/a" in gen.markdown_generalisation(m)


def test_tables_show_verdicts_saturation_and_what_was_not_run():
    cell = {"e_rms_um": 1.0, "e_max_um": 2.0, "saturated_fraction": 0.0}
    sat = {"e_rms_um": 0.4, "e_max_um": 0.9, "saturated_fraction": 0.125}
    m = {
        "trajectories": {
            "a": {
                "controllers": {
                    "PID": cell,
                    "IFF+FB": cell,
                    "OfflineRBFNN+FB": sat,
                    "ILC+FB": cell,
                    gen.ILC_LEARNED: None,
                },
                "verdicts": {"offline_le_iff_fb": True, "offline_le_half_pid": True},
                "ilc_note": "n/a: no supercycle",
            }
        },
        "targets": {"offline_le_iff_fb": True, "offline_le_half_pid": True},
        "ilc_runs": 3,
        "line_fraction": 0.8,
        "skipped": {"b": "too wide"},
    }
    text = gen.format_generalisation(m)
    assert "a: saturated OfflineRBFNN+FB 12.5%" in text
    assert "a: ILC+FB n/a: no supercycle" in text and "not run: b: too wide" in text
    assert "NOT met" not in text and "every trajectory met" in text
    table = gen.markdown_generalisation(m)
    assert "| a | 1.0000 | 1.0000 | 0.4000 | 1.0000 | n/a | yes | yes |" in table
    assert gen.MEMORY_ROW not in table and "Memory ≤" not in table  # no memory row: no column
