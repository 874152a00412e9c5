"""``piezo-opt memory fit|play``: the memory feedforward from feedforward tables, on the stage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezo_opt.baselines.identification import identify_baselines
from piezo_opt.cli import main
from piezo_opt.closed_loop import simulate
from piezo_opt.learning.ilc import identified_loop_models
from piezo_opt.learning.recorded import FEEDFORWARD_COLUMNS, play_table
from piezo_opt.learning.refined import refined_training_data
from piezo_opt.learning.tables import (
    fit_memory_tables,
    memory_feedforward_table,
    read_reference_csv,
    table_trajectory,
)
from piezo_opt.models.memory import MemoryRBFNetwork
from piezo_opt.signals import trajectories

TRAIN_HZ = (10.0, 50.0, 100.0)


def _write_table(path, traj, u):
    """A feedforward table CSV of the last period of ``traj`` with ``u`` as both columns."""
    n = u.size
    t = np.arange(n) / traj.fs_hz
    rows = np.column_stack((t, traj.r[-n:], u, u))
    header = ",".join(c for c, _ in FEEDFORWARD_COLUMNS)
    np.savetxt(path, rows, delimiter=",", fmt="%.17g", header=header, comments="")
    return path


@pytest.fixture(scope="module")
def tables(tmp_path_factory, stage_loop):
    """Converged filtered-learning tables of three sines on the built-in stage, as CSV."""
    stage, design = stage_loop
    trajs = [trajectories.sine(f, n_periods=5, fs_hz=stage.fs) for f in TRAIN_HZ]
    refined = refined_training_data(
        stage, trajs, design.controller(), identified_loop_models(stage, seed=0), seed=0
    )
    work = tmp_path_factory.mktemp("memory")
    paths = [
        _write_table(work / f"ff_{f:g}hz.csv", t, u)
        for f, t, u in zip(TRAIN_HZ, trajs, refined.feedforward_v, strict=True)
    ]
    return work, trajs, refined, paths


def test_table_trajectory_has_the_analytic_derivatives_of_a_sine():
    sine = trajectories.sine(50.0, n_periods=1, fs_hz=20_000.0)
    traj = table_trajectory(sine.t, sine.r)
    assert traj.n_samples == 3 * sine.n_samples and traj.period_s == pytest.approx(0.02)
    n = sine.n_samples
    for got, want in ((traj.v, sine.v), (traj.a, sine.a), (traj.jerk, sine.jerk)):
        np.testing.assert_allclose(got[-n:], want, rtol=0, atol=1e-6 * np.abs(want).max())


def test_fit_from_tables_is_the_fit_on_the_trajectories(tables):
    _, trajs, refined, paths = tables
    from_csv = fit_memory_tables([np.loadtxt(p, delimiter=",", skiprows=1) for p in paths])
    direct = MemoryRBFNetwork(0).fit(trajs, refined.feedforward_v)
    probe = trajectories.sine(30.0, n_periods=3, fs_hz=trajs[0].fs_hz)
    np.testing.assert_allclose(
        from_csv.feedforward(probe), direct.feedforward(probe), rtol=0, atol=1e-6
    )


def test_fit_then_play_tracks_an_unseen_sine_on_the_stage(tables, stage_loop, tmp_path, capsys):
    stage, design = stage_loop
    _, _, _, paths = tables
    model = tmp_path / "memory.json"
    args = ["memory", "fit", "--out", str(model)]
    for p in paths:
        args += ["--table", str(p)]
    assert main(args) == 0
    assert "tail coefficients" in capsys.readouterr().out
    data = json.loads(model.read_text())
    assert data["kind"] == "memory_rbf_network" and data["network"] is None
    # one period of a 30 Hz sine (never learned), played as a table on the stage
    unseen = trajectories.sine(30.0, n_periods=6, fs_hz=stage.fs)
    n = round(unseen.period_s * unseen.fs_hz)
    ref = tmp_path / "ref.csv"
    np.savetxt(
        ref,
        np.column_stack((np.arange(n) / stage.fs, unseen.r[:n])),
        delimiter=",",
        header="t_s,r_um",
        comments="",
    )
    ff = tmp_path / "ff.csv"
    assert (
        main(["memory", "play", "--model", str(model), "--reference", str(ref), "--out", str(ff)])
        == 0
    )
    table = np.loadtxt(ff, delimiter=",", skiprows=1)
    assert table.shape == (n, 3)
    assert table[:, 2].min() >= 0.0 and table[:, 2].max() <= 10.0
    # the played table is the model's feedforward of the repeated reference
    again = memory_feedforward_table(MemoryRBFNetwork.load(model), *read_reference_csv(ref))
    np.testing.assert_array_equal(again, table)  # the same model and inputs, this process
    played = simulate(
        stage,
        unseen,
        play_table(np.column_stack((table, table[:, 2])), unseen.n_samples),
        design.controller(),
        seed=0,
    )
    pid = simulate(stage, unseen, None, design.controller(), seed=0)
    # against the strongest alternative, the inverse-MPI feedforward IFF+FB (identified on the
    # same stage, never run on this sine either): measured 0.1205 µm against IFF+FB's 0.1385
    # and PID's 7.26 (the same under OPENBLAS_CORETYPE = default / Sandybridge). A bound on
    # the PID ratio alone (0.0166) IFF+FB would pass too (0.019).
    baselines = identify_baselines(stage, seed=0, feedback=design)
    iff_fb = simulate(stage, unseen, baselines.iff_fb, baselines.iff_fb.fb, seed=0)
    assert played.e_rms_um < iff_fb.e_rms_um
    assert played.e_rms_um < 0.033 * pid.e_rms_um


def test_errors_name_the_file_and_write_nothing(tables, tmp_path, capsys):
    _, _, _, paths = tables
    bad = tmp_path / "bad.csv"
    text = paths[0].read_text().splitlines()
    cells = text[3].split(",")
    cells[1] = "nan"
    bad.write_text("\n".join([*text[:3], ",".join(cells), *text[4:]]) + "\n")
    out = tmp_path / "m.json"
    assert main(["memory", "fit", "--table", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "row 3" in err and "r_um" in err
    assert not out.exists()
    ref = tmp_path / "ref.csv"
    ref.write_text("time,r\n0,1\n")
    model = tmp_path / "model.json"
    assert main(["memory", "fit", "--table", str(paths[0]), "--out", str(model)]) == 0
    ff = tmp_path / "ff.csv"
    assert (
        main(["memory", "play", "--model", str(model), "--reference", str(ref), "--out", str(ff)])
        == 2
    )
    assert "t_s,r_um" in capsys.readouterr().err and not ff.exists()
    with pytest.raises(ValueError, match="column must be"):
        fit_memory_tables([np.zeros((4, 4))], column="u_v")
    with pytest.raises(ValueError, match="4 columns"):
        fit_memory_tables([np.zeros((4, 3))])
    with pytest.raises(ValueError, match="uniformly sampled"):
        table_trajectory([0.0, 1.0, 2.0, 3.5, 4.0], np.arange(5.0))
