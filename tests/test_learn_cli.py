"""``piezo-opt learn``: one learning step from a recorded run, and the record → learn → play loop.

Measured on the built-in stage (seed 0, designed loop, 100 Hz sine of 5 periods, 5 runs):
the loop through the command line gives e_rms 17.08, 6.79, 2.52, 0.917, 0.405 µm, the
in-process RunToRunLearner the same numbers (``benchmarks/bench_learn_loop.py``).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from piezo_opt.cli import main
from piezo_opt.closed_loop import simulate
from piezo_opt.control.pid import controller_tf
from piezo_opt.io import RecordedRun, read_run_csv, write_run_csv
from piezo_opt.learning import RunToRunLearner
from piezo_opt.learning.ilc import filtered_target
from piezo_opt.learning.loop_file import LearningLoop
from piezo_opt.learning.recorded import (
    FEEDFORWARD_COLUMNS,
    periodic_run,
    read_feedforward_csv,
    record_learn_play,
    reference_period,
)

N_RUNS = 5


@pytest.fixture(scope="module")
def files(tmp_path_factory, stage_loop, sine100):
    """LOOP.json of the built-in stage and a recorded PID-only run at 100 Hz."""
    stage, design = stage_loop
    work = tmp_path_factory.mktemp("learn")
    assert main(["learn", "--write-loop", str(work / "loop.json")]) == 0
    res = simulate(stage, sine100, None, design.controller(), seed=0)
    write_run_csv(work / "run.csv", RecordedRun.from_result(res))
    return work


def _learn(run: Path, loop: Path, out: Path, *extra: str) -> int:
    return main(["learn", "--run", str(run), "--loop", str(loop), "--out", str(out), *extra])


def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def _write_rows(path: Path, header: list[str], rows: list[list[str]]) -> Path:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)
    return path


# -- the loop file ------------------------------------------------------------------------------
def test_loop_file_round_trips_and_matches_the_stage(files, stage_loop):
    stage, design = stage_loop
    loop = LearningLoop.load(files / "loop.json")
    assert loop.dt_s == 1.0 / stage.fs
    assert len(loop.plant_models) >= 1 and loop.labels[0] == "model0"
    again = LearningLoop.from_dict(json.loads(json.dumps(loop.to_dict())))
    z = np.exp(2j * np.pi * np.array([10.0, 300.0, 2000.0]) / stage.fs)
    for a, b in zip(loop.plant_models, again.plant_models, strict=True):
        np.testing.assert_allclose(a(z), b(z), rtol=1e-12)
    np.testing.assert_allclose(loop.controller(z), controller_tf(design.gains)(z), rtol=1e-12)
    # a transfer-function plant model is read as well as a state-space one
    data = loop.to_dict()
    data["plant_models"] = [{"label": "gain", "type": "tf", "num": [0.0, 8.0], "den": [1.0, 0.0]}]
    tf_loop = LearningLoop.from_dict(data)
    assert tf_loop.plant_models[0](z[0]) == pytest.approx(8.0 / z[0])


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda d: d.pop("dt_s"), "lacks 'dt_s'"),
        (lambda d: d.update(dt_s=-1.0), "dt_s must be"),
        (lambda d: d.update(plant_models=[]), "non-empty list"),
        (lambda d: d["plant_models"][0].update(A=[[float("nan")]]), "NaN"),
        (
            lambda d: d.update(controller={"type": "tf", "num": [1.0, 2.0, 3.0], "den": [1.0]}),
            "not causal",
        ),
        (lambda d: d.update(controller={"type": "zpk"}), "type 'ss'"),
    ],
)
def test_bad_loop_files_name_the_entry(files, change, match):
    data = LearningLoop.load(files / "loop.json").to_dict()
    change(data)
    with pytest.raises(ValueError, match=match):
        LearningLoop.from_dict(data)


# -- the run as a periodic result -----------------------------------------------------------
def test_period_is_found_and_features_are_exact_for_a_sine(files, sine100):
    run = read_run_csv(files / "run.csv")
    assert reference_period(run.r_um, run.fs_hz) == 200
    assert reference_period(run.r_um, run.fs_hz, period_s=0.01) == 200
    res = periodic_run(run)
    assert res.trajectory.period_s == pytest.approx(0.01)
    scale = np.abs(sine100.features()).max(axis=0)
    err = np.abs(res.trajectory.features() - sine100.features()).max(axis=0)
    assert np.all(err <= 1e-8 * scale)  # measured: 1.3e-9 of the jerk (rounding)
    with pytest.raises(ValueError, match="not a whole number"):
        reference_period(run.r_um, run.fs_hz, period_s=0.01001)
    with pytest.raises(ValueError, match="constant"):
        reference_period(np.full(100, 5.0), run.fs_hz)
    with pytest.raises(ValueError, match="does not repeat"):
        reference_period(np.linspace(10.0, 20.0, 1000), run.fs_hz)
    with pytest.raises(ValueError, match="less than two periods"):
        reference_period(run.r_um[:300], run.fs_hz, period_s=0.01)


def test_one_step_is_the_in_process_learners_step(files, stage_loop, sine100, tmp_path):
    """The step from the recorded run gives the network and target the session learns."""
    stage, design = stage_loop
    loop = LearningLoop.load(files / "loop.json")
    out, table = tmp_path / "next.json", tmp_path / "next_ff.csv"
    assert _learn(files / "run.csv", files / "loop.json", out, "--table", str(table)) == 0
    # the recorded run's noise (seed 0), on purpose: the in-process run is the recorded one
    session = RunToRunLearner(
        n_runs=1, seed=0, loop_models=list(loop.plant_models), fresh_noise=False
    )
    session.run(stage, sine100, design.controller(), seed=0)
    got = read_feedforward_csv(table)
    assert _rows(table)[0] == [c for c, _ in FEEDFORWARD_COLUMNS]
    assert got.shape == (200, 4)
    np.testing.assert_allclose(got[:, 0], np.arange(200) / stage.fs, rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[:, 1], sine100.r[:200], rtol=0, atol=1e-9)
    # the table plays the session's network: the same feedforward on the reference
    ff = session.network_.feedforward(sine100)[:200]
    np.testing.assert_allclose(got[:, 2], ff, rtol=0, atol=1e-6)
    # the target is the filtered next period, row j at the samples k ≡ j (mod 200)
    res = simulate(stage, sine100, None, design.controller(), seed=0)
    filt, _ = loop.design_filter(200)
    target = filtered_target(filt, res, u_range_v=stage.u_range_v)
    np.testing.assert_allclose(got[:, 3], target, rtol=0, atol=1e-9)


# -- bad input: errors name the row and column, nothing is overwritten -------------------------
def _sentinels(tmp_path: Path) -> tuple[Path, Path]:
    out, table = tmp_path / "next.json", tmp_path / "next_ff.csv"
    out.write_text("previous network\n")
    table.write_text("previous table\n")
    return out, table


def _expect_error(capsys, tmp_path, run: Path, loop: Path, match: str, *extra: str) -> None:
    out, table = _sentinels(tmp_path)
    code = _learn(run, loop, out, "--table", str(table), *extra)
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("piezo-opt learn: error: ")
    assert match in err, err
    assert out.read_text() == "previous network\n"
    assert table.read_text() == "previous table\n"
    assert not list(tmp_path.glob(".*.tmp"))


def test_nan_names_row_and_column(files, tmp_path, capsys):
    header, rows = _rows(files / "run.csv")
    rows[811][header.index("y_um")] = "nan"
    bad = _write_rows(tmp_path / "nan.csv", header, rows)
    _expect_error(capsys, tmp_path, bad, files / "loop.json", "row 812, column 'y_um'")


def test_missing_column_and_wrong_unit(files, tmp_path, capsys):
    header, rows = _rows(files / "run.csv")
    k = header.index("u_fb_v")
    short = _write_rows(
        tmp_path / "short.csv",
        [h for i, h in enumerate(header) if i != k],
        [[c for i, c in enumerate(r) if i != k] for r in rows],
    )
    _expect_error(capsys, tmp_path, short, files / "loop.json", "missing column 'u_fb_v'")
    renamed = [("y_nm" if h == "y_um" else h) for h in header]
    nm = _write_rows(tmp_path / "nm.csv", renamed, rows)
    _expect_error(capsys, tmp_path, nm, files / "loop.json", "in nm")


def test_voltage_out_of_range(files, tmp_path, capsys):
    header, rows = _rows(files / "run.csv")
    rows[99][header.index("u_ff_v")] = "12.0"
    bad = _write_rows(tmp_path / "volt.csv", header, rows)
    _expect_error(
        capsys, tmp_path, bad, files / "loop.json", "row 100, columns 'u_ff_v' + 'u_fb_v'"
    )


def test_sample_period_must_be_the_loops(files, tmp_path, capsys):
    header, rows = _rows(files / "run.csv")
    k = header.index("t_s")
    for row in rows:
        row[k] = repr(2.0 * float(row[k]))
    slow = _write_rows(tmp_path / "slow.csv", header, rows)
    _expect_error(capsys, tmp_path, slow, files / "loop.json", "dt_s = 5e-05 s")


def test_reference_must_repeat_in_whole_samples(files, tmp_path, capsys):
    run = files / "run.csv"
    _expect_error(
        capsys, tmp_path, run, files / "loop.json", "not a whole number", "--period-s", "0.01001"
    )
    header, rows = _rows(run)
    rows[449][header.index("r_um")] = repr(float(rows[449][header.index("r_um")]) + 0.5)
    bent = _write_rows(tmp_path / "bent.csv", header, rows)
    _expect_error(
        capsys, tmp_path, bent, files / "loop.json", "row 450, column 'r_um'", "--period-s", "0.01"
    )
    _expect_error(capsys, tmp_path, bent, files / "loop.json", "does not repeat")


def test_wrong_files_and_missing_arguments(files, tmp_path, capsys):
    run, loop = files / "run.csv", files / "loop.json"
    _expect_error(capsys, tmp_path, run, run, "not a JSON file")
    _expect_error(capsys, tmp_path, run, loop, "not an RBF network model", "--model", str(loop))
    _expect_error(capsys, tmp_path, run, tmp_path / "absent.json", "absent.json")
    assert main(["learn", "--run", str(run)]) == 2
    assert "--loop, --out required" in capsys.readouterr().err


# -- the loop: record → learn → play through the command line --------------------------------------
def test_record_learn_play_converges_like_the_in_process_learner(
    files, stage_loop, sine100, tmp_path
):
    stage, design = stage_loop
    loop_file = files / "loop.json"

    def learn(run: Path, model: Path | None, out: Path, table: Path) -> None:
        extra = [] if model is None else ["--model", str(model)]
        assert _learn(run, loop_file, out, "--table", str(table), *extra) == 0

    runs = record_learn_play(
        stage, sine100, design.controller(), learn, tmp_path, n_runs=N_RUNS, seed=0
    )
    cli = np.array([r.e_rms_um for r in runs])
    loop = LearningLoop.load(loop_file)
    learner = RunToRunLearner(n_runs=N_RUNS, seed=0, loop_models=list(loop.plant_models))
    ref = learner.run(stage, sine100, design.controller(), seed=0).e_rms_um
    print("\nrun  CLI loop  in-process (e_rms, µm)")
    for k, (a, b) in enumerate(zip(cli, ref, strict=True), start=1):
        print(f"{k:3d}  {a:8.4f}  {b:8.4f}")
    assert np.all(np.diff(cli) < 0)
    assert cli[-1] < 0.05 * cli[0]
    assert cli[-1] <= 1.1 * ref[-1]  # the target: within 10 % after the same runs
    # the same maths: the two agree at every run (measured: to 4 significant digits)
    np.testing.assert_allclose(cli, ref, rtol=1e-3)
    assert (tmp_path / f"net{N_RUNS}.json").is_file()


def test_learn_step_checks_its_filter_and_the_table_reader_its_file(files, tmp_path):
    run = read_run_csv(files / "run.csv")
    res = periodic_run(run)
    with pytest.raises(ValueError, match="needs the learning filter"):
        RunToRunLearner().learn_step(res)
    other, _ = LearningLoop.load(files / "loop.json").design_filter(400)
    with pytest.raises(ValueError, match="400 samples per period"):
        RunToRunLearner().learn_step(res, learning_filter=other)
    bad = tmp_path / "ff.csv"
    bad.write_text("t_s,u_ff_v\n0,1\n")
    with pytest.raises(ValueError, match="header"):
        read_feedforward_csv(bad)
    bad.write_text("t_s,r_um,u_ff_v,u_target_v\n" + "0,1,2,3\n" * 3 + "0,1,x,3\n")
    with pytest.raises(ValueError, match="row 4, column 'u_ff_v'"):
        read_feedforward_csv(bad)


def test_without_table_only_the_network_is_written(files, tmp_path):
    out = tmp_path / "next.json"
    assert _learn(files / "run.csv", files / "loop.json", out, "--epochs", "20") == 0
    assert out.is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["next.json"]
