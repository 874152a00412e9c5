import json

import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.io import RecordedRun, read_run_csv, write_json, write_run_csv
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories

HEADER = "t_s,r_um,u_ff_v,u_fb_v,y_um\n"


def _write(tmp_path, text, name="run.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _rows(n=5):
    return "".join(f"{k * 5e-5:.6g},{10 + k},1.0,0.1,{10 + k}\n" for k in range(n))


def test_round_trip_of_a_simulated_run(tmp_path):
    stage = PiezoStage()
    traj = trajectories.sine(50.0, n_periods=2)
    res = simulate(stage, traj, feedback=DiscretePID(PIDGains(kp=0.005, ki=12.0)))
    run = RecordedRun.from_result(res)
    path = write_run_csv(tmp_path / "sim.csv", run)
    back = read_run_csv(path)
    for name in ("t_s", "r_um", "u_ff_v", "u_fb_v", "y_um"):
        np.testing.assert_array_equal(getattr(back, name), getattr(run, name))
    np.testing.assert_array_equal(back.y_um, res.y)  # the measured position, as a stage gives
    assert back.fs_hz == pytest.approx(20_000.0)
    assert back.name == "sim"


def test_extra_columns_and_any_order(tmp_path):
    text = "y_um,note,t_s,u_fb_v,r_um,u_ff_v\n" + "".join(
        f"{k},x,{k * 0.001},0,{k},1\n" for k in range(4)
    )
    run = read_run_csv(_write(tmp_path, text))
    np.testing.assert_array_equal(run.y_um, [0, 1, 2, 3])
    assert run.fs_hz == pytest.approx(1000.0)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("t_s,r_um,u_ff_v,y_um\n" + "0,1,1,1\n" * 3, "missing column 'u_fb_v'"),
        ("t_ms,r_um,u_ff_v,u_fb_v,y_um\n" + _rows(), "'t_ms' is in ms, expected 't_s'"),
        ("t_s,r_um,u_ff_v,u_fb_v,y_nm\n" + _rows(), "'y_nm' is in nm"),
        (HEADER + _rows(2) + "1e-4,nan,1,0,1\n", r"row 3, column 'r_um': value is nan"),
        (HEADER + _rows(2) + "1e-4,1,inf,0,1\n", r"row 3, column 'u_ff_v': value is inf"),
        (HEADER + _rows(2) + "1e-4,1,abc,0,1\n", r"row 3, column 'u_ff_v': 'abc' is not"),
        (HEADER + "0,1,1,0,1\n0.1,1,1,0,1\n0.1,1,1,0,1\n", r"row 3, column 't_s': time does"),
        (HEADER + "0,1,1,0,1\n0.1,1,1,0,1\n0.3,1,1,0,1\n0.4,1,1,0,1\n", "uniformly sampled"),
        (HEADER + "0,1,9,2,1\n0.1,1,1,0,1\n0.2,1,1,0,1\n", r"row 1.*11 V is outside"),
        (HEADER + "0,1,1,0,1\n", "at least 3 data rows"),
        ("", "empty"),
    ],
)
def test_bad_csv_names_row_and_column(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        read_run_csv(_write(tmp_path, text))


def test_write_refuses_nan_and_leaves_nothing(tmp_path):
    run = RecordedRun(*(np.arange(4.0) for _ in range(5)))
    bad = RecordedRun(run.t_s, run.r_um, run.u_ff_v, np.array([0, np.nan, 0, 0]), run.y_um)
    with pytest.raises(ValueError, match="NaN"):
        write_run_csv(tmp_path / "bad.csv", bad)
    assert list(tmp_path.iterdir()) == []


def test_write_json_has_schema_and_refuses_nan(tmp_path):
    p = write_json(tmp_path / "m.json", {"a": 1.5}, kind="metrics")
    assert json.loads(p.read_text()) == {"schema_version": 1, "kind": "metrics", "a": 1.5}
    with pytest.raises(ValueError):
        write_json(tmp_path / "n.json", {"a": float("nan")}, kind="metrics")
    assert not (tmp_path / "n.json").exists()
    assert [f.name for f in tmp_path.iterdir()] == ["m.json"]


def test_saturated_run_round_trips(tmp_path):
    """The recorded feedback is the applied one: u_ff + u_fb stays within [0, 10] V."""
    stage = PiezoStage()
    traj = trajectories.sine(10.0, n_periods=2)
    u_ff = np.where(traj.t < 0.05, 12.0, traj.r / 10.0)  # 12 V for the first 50 ms
    res = simulate(stage, traj, u_ff, DiscretePID(PIDGains(kp=0.005, ki=12.0)))
    assert res.n_saturated > 0
    run = RecordedRun.from_result(res)
    np.testing.assert_allclose(run.u_v, res.u)
    back = read_run_csv(write_run_csv(tmp_path / "sat.csv", run))
    np.testing.assert_allclose(back.u_v, res.u, atol=1e-12)
