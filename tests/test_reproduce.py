import json
import re

import numpy as np
import pytest

from piezo_opt.cli import main
from piezo_opt.closed_loop import simulate
from piezo_opt.models.memory import MemoryRBFNetwork
from piezo_opt.models.network import RBFNetwork
from piezo_opt.studies import reproduce as rp
from piezo_opt.studies.reproduce import report

USER_PLANT = '''
"""A user's own stage: one play operator, a first-order lag and a 1.5 kHz mode."""
import math


class UserStage:
    fs = 20_000.0

    def __init__(self):
        w = 2 * math.pi * 1500.0
        dt = 1.0 / self.fs
        self.a = math.exp(-2 * math.pi * 3000.0 * dt)
        self.w, self.dt, self.z = w, dt, 0.08
        self.reset()

    def reset(self, seed=None):
        self.v = 0.0
        self.play = 0.3
        self.x = [0.0, 0.0]

    def step(self, u):
        u = min(max(u, 0.0), 10.0)
        self.v = self.a * self.v + (1 - self.a) * u
        self.play = max(self.v - 0.3, min(self.v + 0.3, self.play))
        f = 8.0 * (0.7 * self.v + 0.3 * self.play)
        x, xd = self.x
        for _ in range(4):  # semi-implicit Euler substeps of the mode
            h = self.dt / 4
            xd += h * (self.w ** 2 * (f - x) - 2 * self.z * self.w * xd)
            x += h * xd
        self.x = [x, xd]
        return x
'''

KEYS = (
    "table3",
    "online_100hz",
    "unknown_trajectory",
    "online_100hz_paper",
    "ilc_100hz",
    "generalisation",
)
CONTROLLERS = (
    "PID",
    "IFF",
    "IFF+FB",
    "OfflineRBFNN+FB",
    "OfflineRBFNN(4-15-1)+FB",
    "OfflineMemoryFF+FB",
    "ILC+FB",
    "OnlineRBFNN+FB",
)


def _run(out, *extra):
    assert main(["reproduce", "--quick", "--quiet", "--out", str(out), *extra]) == 0
    return json.loads((out / "metrics.json").read_text())


def _finite(obj):
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, float):
        return obj == obj and abs(obj) != float("inf")
    return True


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    return out, _run(out, "--freqs", "10,100")


def test_reproduce_quick_writes_report_metrics_and_figures(quick):
    out, m = quick
    for key in KEYS:
        assert m[key], key
    assert set(m["table3"]) == set(CONTROLLERS)
    for per in m["table3"].values():
        assert set(per) == {"10", "100"}
        for cell in per.values():
            assert set(cell) == {"e_max_um", "e_rms_um"}
            assert 0 < cell["e_rms_um"] <= cell["e_max_um"]
    assert _finite(m)
    report = (out / "report.md").read_text()
    assert "Table III" in report and "paper e_max" in report
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert "fig3_tracking.png" in pngs and "fig8_online_learning.png" in pngs
    assert any(p.startswith("fig9_") for p in pngs)
    assert len(pngs) >= 6
    for p in out.glob("*.png"):
        assert p.read_bytes()[:4] == b"\x89PNG"
    assert "bandwidth_hz" in m["feedback"]
    # one learning filter per Table III frequency, its check met (docs/design.md §8)
    assert set(m["learning_filter"]) == {"10", "100"}
    for filt in m["learning_filter"].values():
        assert filt["max_contraction"] <= 0.9 and filt["gamma"] > 0 and filt["q_cutoff_hz"] > 0
    assert "Learning filter" in report and "ILC+FB" in report
    # ILC+FB with fresh noise every run, beside the floor |T|·σ: the noise-aware rule stays
    # above the floor it cannot beat and below the fixed filter, which learns every run's
    # noise (full run, 10 runs: 2.5 / 6.7 nm at 100 Hz, 0.89 / 19 nm at 10 Hz)
    fresh = m["table3_fresh_noise"]
    assert set(fresh["rows"]) == {"10", "100"} and fresh["noise_um"] == 0.0025
    for key, row in fresh["rows"].items():
        assert 0.3e-3 < row["floor_um"] < 0.4e-3, key
        assert row["harmonic_e_rms_um"] > 0.8 * row["floor_um"], key
    assert fresh["rows"]["10"]["harmonic_e_rms_um"] < 0.5 * fresh["rows"]["10"]["filter_e_rms_um"]
    assert "## ILC+FB with fresh noise every run" in report
    # the offline network: refined data, its size chosen from the grid by held-out frequencies
    tr = m["training"]
    cap = tr["capacity"]
    assert tr["n_hidden"] in (7, 15) and tr["compress"] == "asinh"
    assert (cap["best_n_hidden"], cap["best_compress"]) == (tr["n_hidden"], tr["compress"])
    # 100 Hz reaches beyond 10 Hz's features: only 10 Hz is held out (interpolation)
    assert cap["held_out_rule"] == "interior" and cap["held_out_groups"] == ["10"]
    assert len(cap["curve"]) == 2
    for row in cap["curve"]:
        assert set(row["fold_val_sse_per_sample_v2"]) == {"10"}
    assert set(cap["held_out_e_rms_um"]["chosen"]) == {"10"}
    for f, curve in tr["refined_data"]["e_rms_um_per_iteration"].items():
        assert curve[-1] < 0.1 * curve[0], f
    assert tr["paper_network"]["n_hidden"] == 15
    assert "leave-one-frequency-out" in report
    # the memory feedforward: residual size chosen by the held-out frequency in closed loop
    mem = tr["memory_network"]
    sel = mem["selection"]
    assert sel["criterion"] == "closed-loop" and sel["held_out_names"] == ["10"]
    assert sel["candidates"] == [0, 7] and mem["n_hidden"] in (0, 7)
    assert mem["n_hidden"] == sel["candidates"][sel["scores"].index(min(sel["scores"]))]
    assert all(0 < e for row in sel["held_out_e_rms_um"] for e in row)
    assert mem["n_tail_coefficients"] == 7 + 3 * len(mem["thresholds_um"])
    assert "Memory feedforward (OfflineMemoryFF+FB" in report
    # the offline models are saved for codegen and memory play
    assert m["models"]["OfflineMemoryFF+FB"] == "memory_feedforward.json"
    memory = MemoryRBFNetwork.load(out / "memory_feedforward.json")
    assert memory.n_hidden == mem["n_hidden"]
    net = RBFNetwork.load(out / "offline_network.json")
    assert net.n_hidden == tr["n_hidden"]

    # the filtered learners at 100 Hz (quick: 4 runs; the paper's target is reported beside
    # them). Measured (seed 0, the same under OPENBLAS_CORETYPE = default / Sandybridge):
    # ILC+FB 17.2 → 0.934 µm (0.054 of run 1), the network from PID only 17.2 → 0.942
    # (0.055, 1.01× ILC+FB), from the memory tail 0.291 → 0.0218 (0.075). Bounds at ~2×.
    def curve(key):
        return [r["e_rms_um"] for r in m[key].values()]

    ilc, from_pid, from_tail = (
        curve(k) for k in ("ilc_100hz", "online_100hz_from_pid_only", "online_100hz")
    )
    assert ilc[-1] < 0.11 * ilc[0]
    assert from_pid[-1] < 0.11 * from_pid[0]
    assert from_tail[-1] < 0.15 * from_tail[0]
    # against the strongest alternative: the network follows plain ILC from the same start,
    # and the memory tail's start is ahead of both after the same runs
    assert from_pid[-1] < 1.25 * ilc[-1]
    assert from_tail[-1] < 0.5 * ilc[-1]
    # the generalisation study: references absent from the training (quick: three)
    gen = m["generalisation"]
    assert list(gen["trajectories"]) == [
        "sine 70 Hz",
        "sine 100 Hz, amplitude ×0.5, offset +50 %",
        "raster 50 Hz lines",
    ]
    for e in gen["trajectories"].values():
        assert set(e["controllers"]) == {
            "PID",
            "IFF+FB",
            "OfflineRBFNN+FB",
            "OfflineMemoryFF+FB",
            "ILC+FB",
            "ILC+FB learned",
        }
        assert set(e["verdicts"]) == {
            "offline_le_iff_fb",
            "offline_le_half_pid",
            "memory_le_iff_fb",
            "memory_le_half_pid",
        }
    assert "## Generalisation" in report and "| raster 50 Hz lines |" in report


def test_same_seed_gives_identical_metrics(quick, tmp_path):
    _, first = quick
    # one process here, the idle CPUs in the fixture: the same results
    # (bit for bit: the same machine and inputs, every fit and session single-threaded BLAS)
    again = _run(tmp_path, "--freqs", "10,100", "--workers", "1")
    for key in KEYS:
        assert again[key] == first[key]
    assert (
        again["training"]["memory_network"]["selection"]["scores"]
        == (first["training"]["memory_network"]["selection"]["scores"])
    )


def test_workers_must_be_a_positive_count(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["reproduce", "--quick", "--out", str(tmp_path), "--workers", "0"])
    assert "--workers" in capsys.readouterr().err


def test_reproduce_runs_on_a_user_plant(tmp_path, monkeypatch):
    (tmp_path / "user_stage.py").write_text(USER_PLANT)
    monkeypatch.syspath_prepend(str(tmp_path))
    m = _run(tmp_path / "out", "--plant", "user_stage:UserStage", "--freqs", "20,100")
    assert set(m["table3"]) == set(CONTROLLERS)
    assert _finite(m)
    # the loop was designed on identified models of the user's plant, not the built-in stage
    assert m["feedback"]["bandwidth_hz"] > 0
    pid = m["table3"]["PID"]["20"]["e_rms_um"]
    assert m["table3"]["IFF+FB"]["20"]["e_rms_um"] < pid
    # the learning filter was designed over the identified models of the user's plant (its
    # 8 µm/V reach only 80 µm at 10 V: the 90 µm peak saturates, learning cannot remove that)
    assert set(m["learning_filter"]) == {"20", "100"}
    assert all(f["max_contraction"] <= 0.9 for f in m["learning_filter"].values())


def test_bad_plant_spec_is_a_clear_error(tmp_path, capsys):
    code = main(["reproduce", "--quick", "--quiet", "--out", str(tmp_path), "--plant", "nope"])
    assert code == 2
    assert "module:attr" in capsys.readouterr().err
    code = main(
        [
            "reproduce",
            "--quick",
            "--quiet",
            "--out",
            str(tmp_path),
            "--plant",
            "no_such_module_xyz:Plant",
        ]
    )
    assert code == 2
    assert "cannot import" in capsys.readouterr().err


def test_load_plant_from_a_module_and_from_a_file(tmp_path, monkeypatch):
    """'module:attr' imports an importable module; 'file.py:attr' loads the file; neither
    changes sys.path."""
    import sys

    from piezo_opt.plant import load_plant

    (tmp_path / "user_stage_mod.py").write_text(USER_PLANT)
    monkeypatch.syspath_prepend(str(tmp_path))
    before = list(sys.path)
    plant = load_plant("user_stage_mod:UserStage")
    assert plant.fs == 20_000.0 and sys.path == before
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "my_plant.py").write_text(USER_PLANT + "\nINSTANCE = UserStage()\n")
    plant = load_plant(f"{other / 'my_plant.py'}:INSTANCE")
    assert plant.fs == 20_000.0 and hasattr(plant, "step")
    assert sys.path == before
    assert str(other) not in sys.path


def test_load_plant_errors_name_the_problem(tmp_path):
    from piezo_opt.plant import load_plant

    (tmp_path / "plants.py").write_text(USER_PLANT + "\nNOT_A_PLANT = 3\n")
    file = tmp_path / "plants.py"
    cases = {
        "nope": "module:attr",
        "no_such_module_xyz:Plant": "cannot import plant module 'no_such_module_xyz'",
        f"{tmp_path / 'missing.py'}:UserStage": "no file",
        f"{file}:Missing": "has no attribute 'Missing'",
        f"{file}:NOT_A_PLANT": "'NOT_A_PLANT' is not a Plant",
    }
    for spec, message in cases.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            load_plant(spec)


def test_a_reference_beyond_the_slew_the_input_range_allows_is_warned():
    """A 10 Hz lag of 10 µm/V cannot follow ±40 µm at 100 Hz with ±5 V of input."""
    import control

    from piezo_opt.studies.reproduce import slew_warnings

    fs = 1000.0
    lag = control.c2d(control.tf([10.0 * 2 * np.pi * 10.0], [1.0, 2 * np.pi * 10.0]), 1 / fs)
    warnings = slew_warnings(lag, fs, (1.0, 100.0), (0.0, 10.0), 10.0)
    assert len(warnings) == 1
    assert warnings[0].startswith("the 100 Hz reference (±40 µm) needs about ±")
    assert "more than the ±5 V the input range allows" in warnings[0]
    assert slew_warnings(lag, fs, (1.0,), (0.0, 10.0), 10.0) == []


def test_a_plant_declares_the_span_of_its_references():
    from piezo_opt.plant.protocol import reference_range_um
    from piezo_opt.studies.reproduce import reference_polynomial, reference_sine

    class Small:
        fs = 50_000.0
        reference_range_um = (1.0, 9.0)

    class Default:
        fs = 20_000.0

    sine = reference_sine(Small(), 100.0, n_periods=2)
    assert sine.r.min() == pytest.approx(1.0) and sine.r.max() == pytest.approx(9.0, rel=1e-6)
    assert sine.fs_hz == 50_000.0
    poly = reference_polynomial(Small(), 0.02, 2)
    assert poly.r.min() == pytest.approx(1.0) and poly.r.max() == pytest.approx(9.0)
    # without a declaration: the paper's 50 − 40·cos(2πft), bit for bit
    from piezo_opt.signals import trajectories

    np.testing.assert_array_equal(reference_sine(Default(), 10.0).r, trajectories.sine(10.0).r)
    assert reference_range_um(Default()) == (10.0, 90.0)
    for bad in ((9.0, 1.0), (0.0, float("nan")), "wide"):
        Small.reference_range_um = bad
        with pytest.raises(ValueError, match="reference_range_um"):
            reference_range_um(Small())


def test_saturation_everywhere_is_a_warning_not_a_result():
    from piezo_opt.studies.reproduce import saturation_warnings

    sat = {
        "PID": {"10": 0.0, "100": 0.21},
        "IFF": {"10": 0.5, "100": 0.5},  # open loop: not counted
        "IFF+FB": {"10": 0.0, "100": 0.20},
        "OnlineRBFNN+FB": {"10": 0.01, "100": 0.30},
    }
    (text,) = saturation_warnings(sat)
    assert text.startswith("at 100 Hz every controller saturates on at least 20%")
    sat["IFF+FB"]["100"] = 0.01  # one controller stays in range: the control is the limit
    assert saturation_warnings(sat) == []


def test_online_table3_sessions_keep_the_exact_frequency(quick_context):
    # 200/3 Hz is 300 samples at 20 kHz, but its key "66.6667" is not a whole number of them
    ctx = quick_context
    f = 200.0 / 3.0
    traj = rp.table3_reference(ctx, f)
    filters = {f"{f:g}": rp.learning_filter(ctx, traj)}
    result = rp.online_then_track(ctx, filters, (f,))(traj)
    pid = simulate(ctx.plant, traj, None, ctx.pid(), seed=ctx.seed)
    assert 0 < result.e_rms_um < pid.e_rms_um


def test_context_keeps_the_data_its_networks_were_fitted_to(quick_context):
    ctx = quick_context
    data = ctx.dataset
    settings = ctx.settings
    assert data.n_samples == ctx.training["n_samples"]
    groups, counts = np.unique(data.groups, return_counts=True)
    assert np.array_equal(groups, np.arange(4))  # one group per Table III sine
    assert np.all(counts <= settings.samples_per_freq)
    for net in (ctx.network, ctx.paper_network):
        e = data.U - net.predict(data.X)
        assert float(e @ e) == pytest.approx(net.fit_report_.sse, rel=1e-9)


def test_report_names_trajectories_trained_on_the_feedback_control():
    refined = {"table_source": {"sine 1 Hz": "feedback", "sine 10 Hz": "learned"}}
    note = report._feedback_tables_note(refined)
    assert "sine 1 Hz" in note and "sine 10 Hz" not in note
    assert report._feedback_tables_note({"table_source": {"sine 1 Hz": "learned"}}) == ""
    assert report._feedback_tables_note({}) == ""  # metrics written before the source was kept


@pytest.mark.slow
def test_full_reproduce_meets_the_generalisation_and_learning_targets(tmp_path):
    """``piezo-opt reproduce`` (the full run, seed 0) meets the targets of docs/design.md §9.

    Measured values the bounds sit on (seed 0, this machine's reference run):
    OfflineMemoryFF+FB / IFF+FB on the nine unseen references 0.41–0.98 (the thinnest the
    centred and +50 % half-amplitude 50 Hz sines, 0.1299 / 0.132 and 0.1387 / 0.1435 µm), at
    most 0.023× PID; Table III OfflineMemoryFF+FB 0.0069 / 0.032 / 0.096 / 0.248 µm against
    IFF+FB's 0.0111 / 0.065 / 0.212 / 0.554 at 1 / 10 / 50 / 100 Hz. After 10 runs at 100 Hz:
    ILC+FB 0.0107 µm, OnlineRBFNN+FB from the memory tail 0.0078, from PID only 0.0192;
    Table III after 10 runs ILC+FB 0.0022 / 0.0043 / 0.0066 / 0.0067 µm and OnlineRBFNN+FB
    0.0068 / 0.0095 / 0.018 / 0.0061. Learning bounds at ~2× those.
    """
    assert main(["reproduce", "--quiet", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    gen = m["generalisation"]
    assert len(gen["trajectories"]) == 9
    assert gen["targets"]["memory_le_iff_fb"] and gen["targets"]["memory_le_half_pid"]
    for key, e in gen["trajectories"].items():
        cells = {c: v["e_rms_um"] for c, v in e["controllers"].items() if v}
        assert cells["OfflineMemoryFF+FB"] <= cells["IFF+FB"], key
        assert cells["OfflineMemoryFF+FB"] <= 0.5 * cells["PID"], key
        # learning on the reference itself (ILC+FB after the study's runs) goes further
        assert cells["ILC+FB learned"] < cells["OfflineMemoryFF+FB"], key
    t3 = {c: {f: v["e_rms_um"] for f, v in per.items()} for c, per in m["table3"].items()}
    for f in ("1", "10", "50", "100"):
        assert t3["OfflineMemoryFF+FB"][f] < 0.8 * t3["IFF+FB"][f], f
        assert t3["OfflineRBFNN+FB"][f] < t3["IFF+FB"][f], f  # measured 0.46–0.84×
    for f, bound in (("1", 0.0045), ("10", 0.009), ("50", 0.013), ("100", 0.013)):
        assert t3["ILC+FB"][f] < bound, f
    for f, bound in (("1", 0.014), ("10", 0.019), ("50", 0.036), ("100", 0.012)):
        assert t3["OnlineRBFNN+FB"][f] < bound, f

    def last(key):
        return list(m[key].values())[-1]["e_rms_um"]

    assert last("ilc_100hz") < 0.021
    assert last("online_100hz") < 0.016
    assert last("online_100hz_from_pid_only") < 0.038
