import json
import math
from typing import Any

import numpy as np
import pytest

from piezo_opt.closed_loop import simulate
from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.io import (
    RecordedRun,
    json_ready,
    read_json,
    read_run_csv,
    write_json,
    write_run_csv,
)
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


# -- json_ready against the formulas it replaces (copied from the old code) ------------------
def _old_hyper_clean(value: Any) -> Any:  # studies/hyper.py _clean
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _old_hyper_clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_old_hyper_clean(v) for v in value]
    return value


def _old_loop_json_value(value: Any) -> Any:  # control/loop.py _json_value
    if isinstance(value, bool):
        return value
    if isinstance(value, (int, float, np.floating, np.integer)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _old_json_float(v: Any) -> float | None:  # learning/convergence.py _json_float
    v = float(v)
    return v if math.isfinite(v) else None


def _old_json_list(a: Any) -> list[float | None]:  # learning/convergence.py _json_list
    return [_old_json_float(v) for v in np.asarray(a, dtype=float).ravel()]


def _same(new: Any, old: Any) -> None:
    """Equal as Python data and as the JSON text written."""
    assert new == old
    assert json.dumps(new) == json.dumps(old)


NASTY_FLOATS = [
    0.0,
    -0.0,
    1.5,
    1e-300,
    -1e308,
    math.nan,
    math.inf,
    -math.inf,
    np.float64(2.5),
    np.float64(np.nan),
    np.float64(-np.inf),
]


def test_json_ready_matches_the_old_hyper_clean():
    # what the hyper summary holds: nested dicts/lists/tuples of floats, ints, str, None, bool
    data = {
        "a": NASTY_FLOATS,
        "b": (1, 2.0, math.nan, "x", None, True),
        "c": {"d": [[math.inf, 3], {"e": -math.inf}], "f": 7},
        "g": [],
        "h": {},
    }
    _same(json_ready(data), _old_hyper_clean(data))
    for v in NASTY_FLOATS:
        _same(json_ready(v), _old_hyper_clean(v))


def test_json_ready_matches_the_old_loop_json_value():
    # LoopReport / FeedbackDesign fields: floats (Python or numpy, possibly non-finite), bools
    values = [*NASTY_FLOATS, True, False, np.float32(0.25), np.float32(np.nan), "pi_notch", None]
    for v in values:
        _same(json_ready(v), _old_loop_json_value(v))
    # the one difference: the old helper wrote an integer as a float; the fields are floats
    assert json_ready(3) == 3 and isinstance(json_ready(3), int)
    assert isinstance(_old_loop_json_value(3), float)


def test_json_ready_matches_the_old_convergence_helpers():
    for v in [*NASTY_FLOATS, 3, np.int64(-4), np.float32(1e-3)]:
        _same(json_ready(float(v)), _old_json_float(v))
    arrays = [
        np.array([1.0, np.nan, -np.inf, np.inf, 0.5]),
        np.arange(6).reshape(2, 3),
        [1, 2.5, float("nan")],
        np.float64(7.0),
        np.array([], dtype=float),
    ]
    for a in arrays:
        _same(json_ready(np.asarray(a, dtype=float).ravel()), _old_json_list(a))
    z = np.array([1 + 2j, np.nan + 1j, complex(np.inf, -np.inf)])
    old = {"re": _old_json_list(z.real), "im": _old_json_list(z.imag)}
    _same({"re": json_ready(z.real), "im": json_ready(z.imag)}, old)


def test_json_ready_converts_numpy_and_complex_values():
    data = {
        "i": np.int64(3),
        "b": np.bool_(True),
        "f": np.float32(0.5),
        "arr": np.array([[1, 2], [3, 4]]),
        "farr": np.array([np.nan, 1.0]),
        "z": 1 - 2j,
        "zn": np.complex128(complex(np.nan, 3.0)),
        "t": (np.int32(1), (2.0, np.inf)),
    }
    out = json_ready(data)
    assert out == {
        "i": 3,
        "b": True,
        "f": 0.5,
        "arr": [[1, 2], [3, 4]],
        "farr": [None, 1.0],
        "z": [1.0, -2.0],
        "zn": [None, 3.0],
        "t": [1, [2.0, None]],
    }
    assert type(out["i"]) is int and type(out["b"]) is bool and type(out["f"]) is float
    json.dumps(out, allow_nan=False)


# -- read_json -----------------------------------------------------------------------------
def test_read_json_returns_the_content_and_checks_kind(tmp_path):
    p = write_json(tmp_path / "m.json", {"a": [1, 2]}, kind="metrics")
    assert read_json(p, "metrics") == {"schema_version": 1, "kind": "metrics", "a": [1, 2]}
    assert read_json(p, ("other", "metrics"))["a"] == [1, 2]
    with pytest.raises(ValueError, match=r"m.json: holds kind 'metrics', not a report file"):
        read_json(p, "report")
    msg = r"holds kind 'metrics', not a model \(expected 'x' or 'y', as written by `fit`\)"
    with pytest.raises(ValueError, match=msg):
        read_json(p, ("x", "y"), what="a model", writer="`fit`")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("{not json", r"bad.json: not a JSON file"),
        ("[1, 2]", r"bad.json: expected a JSON object, found list"),
        ('{"kind": "metrics", "schema_version": 99}', r"bad.json: schema_version 99 is not"),
        ('{"kind": "metrics"}', r"bad.json: schema_version None is not supported"),
        ('{"schema_version": 1}', r"bad.json: holds kind None"),
    ],
)
def test_read_json_names_the_file_and_the_problem(tmp_path, text, match):
    p = _write(tmp_path, text, name="bad.json")
    with pytest.raises(ValueError, match=match):
        read_json(p, "metrics")


def test_read_json_missing_file_is_an_os_error(tmp_path):
    with pytest.raises(OSError):
        read_json(tmp_path / "missing.json", "metrics")
