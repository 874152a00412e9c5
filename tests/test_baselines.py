"""Model-based baselines: MPI model and inverse, identification, Hammerstein, CLI, stage."""

import argparse
import json
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezo_opt.baselines.feedforward import HammersteinFeedforward, MPIFeedforward
from piezo_opt.baselines.hammerstein import (
    HammersteinModel,
    LinearDynamics,
    identify_linear_dynamics,
)
from piezo_opt.baselines.identification import (
    _signal_trajectory,
    dynamic_excitation,
    identify_baselines,
)
from piezo_opt.baselines.mpi import MPIModel, check_invertible, mpi_forward_step
from piezo_opt.baselines.mpi_fit import identify_mpi
from piezo_opt.baselines.recorded import load_model
from piezo_opt.cli.identify import register as register_identify
from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.control.pid import DiscretePID, PIDGains
from piezo_opt.io import RecordedRun, write_json, write_run_csv
from piezo_opt.plant.dynamics import mode_zoh
from piezo_opt.plant.hysteresis import mpi_response
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.protocol import FunctionPlant
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.signals import trajectories

FS = 20_000.0


# -- random admissible MPI models ------------------------------------------------------------
@st.composite
def mpi_models(draw):
    n = draw(st.integers(1, 6))
    m = draw(st.integers(1, 4))
    floats = st.floats
    gaps = draw(st.lists(floats(0.05, 2.0), min_size=n - 1, max_size=n - 1))
    r = np.concatenate([[0.0], np.cumsum(gaps)])
    s = draw(st.lists(floats(0.05, 3.0), min_size=n, max_size=n))  # play partial sums
    w = np.diff(np.concatenate([[0.0], s]))
    d0 = draw(floats(-2.0, 2.0))
    dgaps = draw(st.lists(floats(0.1, 3.0), min_size=m - 1, max_size=m - 1))
    d = d0 + np.concatenate([[0.0], np.cumsum(dgaps)])
    sd = draw(st.lists(floats(0.05, 3.0), min_size=m, max_size=m))  # dead-zone partial sums
    ws = np.diff(np.concatenate([[0.0], sd]))
    return MPIModel(r, w, d, ws, draw(floats(0.5, 20.0)), draw(floats(-50.0, 50.0)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(model=mpi_models(), u=st.lists(st.floats(-1.0, 11.0), min_size=1, max_size=80))
def test_inverse_of_forward_is_identity(model, u):
    u = np.asarray(u)
    np.testing.assert_allclose(model.inverse(model.forward(u)), u, rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(model=mpi_models(), y=st.lists(st.floats(-100.0, 200.0), min_size=1, max_size=80))
def test_forward_of_inverse_is_identity(model, y):
    y = np.asarray(y)
    np.testing.assert_allclose(model.forward(model.inverse(y)), y, rtol=0, atol=1e-9)


def test_stage_hysteresis_is_an_mpi_model_and_normalising_keeps_the_map():
    prm = StageParams()
    model = MPIModel.from_stage_params(prm)
    u = 5 - 4.5 * np.cos(np.linspace(0, 6 * np.pi, 600)) * np.linspace(1, 0.3, 600)
    ref = prm.output_gain_um * (
        mpi_response(
            u,
            prm.play_thresholds_v,
            prm.play_weights,
            prm.deadzone_thresholds_v,
            prm.deadzone_weights,
        )
        - prm.gamma0()
    )
    np.testing.assert_allclose(model.forward(u), ref, atol=1e-12)
    assert model.forward([0.0])[0] == pytest.approx(0.0, abs=1e-12)  # relaxed stage at 0 µm
    odd = MPIModel([0, 0.5, 1.5], [2.0, -0.3, 0.5], [-1.0, 2.0], [3.0, -1.0], 4.0, 1.0)
    norm = odd.normalized()
    assert sum(norm.weights) == pytest.approx(1.0) and norm.dz_weights[0] == 1.0
    np.testing.assert_allclose(norm.forward(u), odd.forward(u), atol=1e-12)
    assert MPIModel.from_dict(json.loads(json.dumps(odd.to_dict()))) == odd


def test_casadi_forward_and_inverse_equal_numpy():
    model = MPIModel([0, 0.4, 1.1, 2.0], [0.6, 0.2, -0.1, 0.15], [0.3, 2.5, 6.0], [1.0, 0.1, -0.05])
    rng = np.random.default_rng(1)
    u = np.clip(np.cumsum(rng.normal(0, 0.4, 300)) + 3, -1, 11)
    fwd = model.casadi_forward()
    assert fwd.name() == "mpi_forward_step" and fwd.name_out() == ["z_next", "y"]
    _, y_sym = fwd.mapaccum("fwd", u.size)(model.relaxed_state(), u.reshape(1, -1))
    np.testing.assert_allclose(np.asarray(y_sym).ravel(), model.forward(u), rtol=0, atol=1e-12)
    y = model.forward(u)
    inv = model.casadi_inverse()
    zi0 = model.inverse_state(model.relaxed_state())
    _, u_sym = inv.mapaccum("inv", y.size)(zi0, y.reshape(1, -1))
    np.testing.assert_allclose(np.asarray(u_sym).ravel(), model.inverse(y), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(u_sym).ravel(), u, rtol=0, atol=1e-9)
    # the step also builds SX expressions directly (usable inside a larger compiled loop)
    z = ca.SX.sym("z", model.n_play)
    z_next, y_expr = mpi_forward_step(z, ca.SX.sym("u"), model)
    assert isinstance(z_next, ca.SX) and isinstance(y_expr, ca.SX)


# -- invertibility -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("weights", "dz_weights", "match"),
    [
        ([0.0, 0.5], [1.0], r"first play weight w_0 = 0 must be > 0"),
        ([0.5, -0.7, 0.1], [1.0], r"partial sum w_0 \+ … \+ w_1 = -0.2 must be > 0"),
        ([0.5, 0.2, 0.1], [-1.0], r"first dead-zone weight ws_0 = -1 must be > 0"),
        ([0.5, 0.2, 0.1], [1.0, -1.5], r"dead-zone partial sum ws_0 \+ … \+ ws_1 = -0.5"),
    ],
)
def test_non_invertible_parameters_are_rejected(weights, dz_weights, match):
    r = np.arange(len(weights)) * 0.5
    d = np.arange(len(dz_weights)) * 2.0
    with pytest.raises(ValueError, match=match):
        MPIModel(r, weights, d, dz_weights)
    with pytest.raises(ValueError, match="not invertible"):
        check_invertible(r, weights, d, dz_weights)


def test_bad_thresholds_and_gain_are_rejected():
    with pytest.raises(ValueError, match="start at r_0 = 0"):
        MPIModel([0.1, 0.5], [1.0, 0.1])
    with pytest.raises(ValueError, match="increase strictly"):
        MPIModel([0.0, 0.5, 0.5], [1.0, 0.1, 0.1])
    with pytest.raises(ValueError, match="output gain must be > 0"):
        MPIModel([0.0], [1.0], gain_um=-2.0)


# -- identification ----------------------------------------------------------------------------
def _identification_input(n=40_000):
    t = np.arange(n) / FS
    amp = np.where(t < 1.0, 4.9, 4.9 - 3.0 * (t - 1.0))
    return 5.0 - amp * np.cos(2 * np.pi * 2.0 * t)  # starts at 0.1 V, 2 Hz, shrinking loops


KNOWN = MPIModel(
    [0.0, 0.6, 1.3, 2.2, 3.1], [0.7, 0.15, -0.05, 0.1, 0.08], [0.4, 3.0, 6.5], [1.3, 0.2, -0.1]
)
KNOWN = MPIModel(
    KNOWN.thresholds_v, KNOWN.weights, KNOWN.dz_thresholds_v, KNOWN.dz_weights, 7.5, -3
)


def test_noise_free_identification_recovers_the_weights():
    u = _identification_input()
    y = KNOWN.forward(u)
    fit = identify_mpi(
        u,
        y,
        thresholds_v=KNOWN.thresholds_v,
        output_thresholds_um=KNOWN.output_thresholds_um(),
        delay_samples=0,
    )
    truth = KNOWN.normalized()
    for name in ("weights", "dz_weights", "dz_thresholds_v"):
        np.testing.assert_allclose(getattr(fit.model, name), getattr(truth, name), rtol=1e-6)
    assert fit.model.gain_um == pytest.approx(truth.gain_um, rel=1e-6)
    assert fit.model.offset_um == pytest.approx(truth.offset_um, abs=1e-6)
    assert fit.fit_rmse_um < 1e-9
    assert fit.active_constraints == 0


def test_noisy_identification_reproduces_the_output():
    u = _identification_input()
    y_true = KNOWN.forward(u)
    sigma = 0.05  # µm, 20× the stage's sensor noise
    y = y_true + np.random.default_rng(5).normal(0.0, sigma, u.size)
    same = identify_mpi(
        u,
        y,
        thresholds_v=KNOWN.thresholds_v,
        output_thresholds_um=KNOWN.output_thresholds_um(),
        delay_samples=0,
    )
    # measured: model output vs noise-free truth 0.0011 µm RMS; fit RMSE = the noise
    assert np.sqrt(np.mean((same.model.forward(u) - y_true) ** 2)) < 0.005
    assert same.fit_rmse_um == pytest.approx(sigma, rel=0.05)
    # thresholds from the data range, fewer dead zones than the truth (measured 0.17 µm)
    coarse = identify_mpi(u, y, delay_samples=0)
    assert coarse.model.n_play == 7 and coarse.model.n_dz == 3
    assert coarse.fit_rmse_um < 0.3
    assert np.sqrt(np.mean((coarse.model.forward(u) - y_true) ** 2)) < 0.3
    # an offset and a one-sample delay (the closed-loop record convention) are absorbed
    shifted = np.concatenate([[0.0], y[:-1]]) + 17.0
    fit = identify_mpi(u, shifted, delay_samples=1)
    assert fit.fit_rmse_um < 0.3
    assert fit.model.offset_um == pytest.approx(coarse.model.offset_um + 17.0, abs=0.2)


def test_identified_model_is_invertible_even_when_the_data_is_not():
    """Data from a non-monotone (non-invertible) play sum: the bounds become active."""
    r = np.array([0.0, 0.8, 1.6])
    w = np.array([0.5, -0.8, 0.6])  # partial sum w_0 + w_1 < 0, rising overall
    with pytest.raises(ValueError, match="not invertible"):
        check_invertible(r, w, [0.0], [1.0])
    u = _identification_input(20_000)
    z = np.empty((u.size, r.size))
    zk = r.copy()
    for k, uk in enumerate(u):
        zk = np.maximum(uk - r, np.minimum(uk + r, zk))
        z[k] = zk
    y = 10.0 * z @ w
    fit = identify_mpi(u, y, thresholds_v=r, n_dz=1, delay_samples=0)
    assert fit.active_constraints >= 1
    s = np.cumsum(fit.model.weights)
    assert fit.model.weights[0] > 0 and np.all(s > 0)
    check_invertible(
        fit.model.thresholds_v, fit.model.weights, fit.model.dz_thresholds_v, fit.model.dz_weights
    )
    np.testing.assert_allclose(fit.model.inverse(fit.model.forward(u)), u, atol=1e-9)


# -- Hammerstein on a plant of exactly that structure ------------------------------------------
FN_HZ, ZETA = 500.0, 0.1


def _exact_plant():
    """Known MPI (the stage's hysteresis) then a ZOH-sampled 500 Hz mode, noise free."""
    mpi = MPIModel.from_stage_params(StageParams())
    a_m, b_m = mode_zoh(FN_HZ, ZETA, FS)
    state = {}

    def reset(seed=None):
        state["z"], state["m"] = mpi.relaxed_state(), np.zeros(2)

    def step(u):
        state["z"], x = mpi_forward_step(state["z"], u, mpi)
        state["m"] = a_m @ state["m"] + b_m * x
        return float(state["m"][0])

    reset()
    return FunctionPlant(step, FS, reset), mpi


def test_hammerstein_inverse_of_the_exact_structure_tracks_tightly():
    plant, mpi = _exact_plant()
    # the ZOH plus "position after the sample" is a half-sample lead: T = −Ts/2
    model = HammersteinModel(mpi, LinearDynamics(FN_HZ, ZETA, -0.5 / FS), delay_samples=1)
    for freq, bound in ((10.0, 1e-4), (100.0, 5e-3)):  # measured 1.2e-5 and 1.3e-3 µm RMS
        traj = trajectories.sine(freq)
        res = simulate(plant, traj, HammersteinFeedforward(model))
        assert res.e_rms_um < bound
        static_only = simulate(plant, traj, MPIFeedforward(mpi))
        assert static_only.e_rms_um > 20 * res.e_rms_um
    assert res.e_max_um < 3e-3


def test_linear_part_is_identified_from_a_multisine():
    plant, mpi = _exact_plant()
    u, skip, period = dynamic_excitation(FS, seed=4)
    res = simulate(plant, _signal_trajectory(u, FS, "multisine"), u)
    fit = identify_linear_dynamics(res.u, res.y, FS, mpi, skip_samples=skip, period_samples=period)
    assert fit.linear.freq_hz == pytest.approx(FN_HZ, rel=0.01)
    assert fit.linear.damping == pytest.approx(ZETA, rel=0.03)
    assert fit.linear.delay_s * FS == pytest.approx(-0.5, abs=0.1)
    assert fit.frf_gain == pytest.approx(1.0, abs=0.01)


# -- CLI ---------------------------------------------------------------------------------------
def _parser():
    parser = argparse.ArgumentParser(prog="piezo-opt")
    sub = parser.add_subparsers(dest="command", required=True)
    register_identify(sub)
    return parser


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two open-loop runs of the built-in stage exported as CSV, as a real stage records."""
    stage = PiezoStage(seed=0)
    folder = tmp_path_factory.mktemp("runs")
    t = np.arange(round(1.0 * FS)) / FS
    rng = np.random.default_rng(0)
    tones = np.unique(np.round(np.logspace(0, np.log10(200), 30)))
    ms = sum(0.03 * np.sin(2 * np.pi * 20 * k * t + rng.uniform(0, 2 * np.pi)) for k in tones)
    signals = {
        "slow": 5 - 4.5 * np.cos(2 * np.pi * 2 * t),
        "other": 5 - 3.5 * np.cos(2 * np.pi * 3 * t),
        "mixed": 5 - 4.5 * np.cos(2 * np.pi * 2 * t) + ms,
    }
    paths = {}
    for i, (name, u) in enumerate(signals.items()):
        res = simulate(stage, _signal_trajectory(u, FS, name), u, seed=10 + i)
        paths[name] = write_run_csv(folder / f"{name}.csv", RecordedRun.from_result(res))
    return paths


@pytest.mark.parametrize(
    ("model", "data", "fit_max", "val_max"),
    # measured: mpi 0.18 / 0.39 µm, hammerstein (one mixed record) 0.39 / 0.47 µm
    [("mpi", "slow", 0.3, 0.6), ("hammerstein", "mixed", 0.6, 0.7)],
)
def test_cli_identify_writes_model_with_rmse(
    recorded, tmp_path, capsys, model, data, fit_max, val_max
):
    out = tmp_path / f"{model}.json"
    args = _parser().parse_args(
        [
            "identify",
            "--data",
            str(recorded[data]),
            "--model",
            model,
            "--out",
            str(out),
            "--validate",
            str(recorded["other"]),
            "--quiet",
        ]
    )
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "fit RMSE" in printed and "validation RMSE" in printed
    payload = json.loads(out.read_text())
    assert payload["schema_version"] == 1
    assert payload["kind"] == f"{model}_model"
    assert 0 < payload["fit_rmse_um"] < fit_max
    assert 0 < payload["validation_rmse_um"] < val_max
    loaded = load_model(out)
    assert isinstance(loaded, MPIModel if model == "mpi" else HammersteinModel)
    assert loaded.to_dict() == payload["model"]
    if model == "hammerstein":
        assert loaded.linear.freq_hz == pytest.approx(2100.0, rel=0.05)


def test_identify_recorded_returns_the_model_and_its_payload(recorded, tmp_path):
    """The result object holds the model; ``to_dict()`` is the file ``identify`` writes."""
    from piezo_opt.baselines.recorded import RecordedIdentification, identify_recorded

    result = identify_recorded(recorded["slow"], quiet=True)
    assert isinstance(result, RecordedIdentification) and isinstance(result.model, MPIModel)
    assert result.validation_rmse_um is None and result.validation is None
    plain = result.to_dict()
    assert list(plain) == ["model_type", "data", "fit_rmse_um", "identification", "model"]
    assert plain["model"] == result.model.to_dict() and plain["fit_rmse_um"] > 0
    out = write_json(tmp_path / "mpi.json", plain, kind="mpi_model")
    assert load_model(out).to_dict() == result.model.to_dict()


def test_cli_bad_csv_gives_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,r_um,u_ff_v,u_fb_v,y_um\n0,1,1,0,1\n5e-5,1,x,0,1\n1e-4,1,1,0,1\n")
    args = _parser().parse_args(["identify", "--data", str(bad), "--out", str(tmp_path / "m")])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "piezo-opt identify: error:" in err and "row 2, column 'u_ff_v'" in err
    assert not (tmp_path / "m").exists()
    args = _parser().parse_args(
        ["identify", "--data", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "m")]
    )
    assert args.func(args) == 2
    assert "missing.csv" in capsys.readouterr().err


def test_load_model_rejects_other_files(tmp_path):
    other = write_json(tmp_path / "bench.json", {"a": 1}, kind="benchmark")
    with pytest.raises(ValueError, match="holds kind 'benchmark', not a baseline model"):
        load_model(other)
    (tmp_path / "text.json").write_text("not json")
    with pytest.raises(ValueError, match="not a JSON file"):
        load_model(tmp_path / "text.json")
    (tmp_path / "old.json").write_text(json.dumps({"schema_version": 99, "kind": "mpi_model"}))
    with pytest.raises(ValueError, match="schema_version 99"):
        load_model(tmp_path / "old.json")
    broken = KNOWN.to_dict() | {"weights": [-1.0, 0.1, 0.1, 0.1, 0.1]}
    write_json(tmp_path / "broken.json", {"model": broken}, kind="mpi_model")
    with pytest.raises(ValueError, match="invalid mpi_model: not invertible"):
        load_model(tmp_path / "broken.json")


# -- the baselines on the built-in stage and on another plant ----------------------------------
@pytest.fixture(scope="module")
def stage():
    return PiezoStage(seed=0)


@pytest.fixture(scope="module")
def baselines(stage):
    return identify_baselines(stage, seed=0, feedback=design_for_stage(stage))


def test_baselines_are_identified_from_data_with_fewer_operators(baselines, stage):
    rep = baselines.report
    assert rep["static_experiment"]["n_samples"] == 80_000
    assert rep["dynamic_experiment"]["n_samples"] == 12_000
    assert "2.5 nm" in rep["static_experiment"]["noise"]
    assert baselines.mpi.n_play == 7 < len(stage.params.play_thresholds_v)
    assert baselines.mpi.n_dz == 3 < len(stage.params.deadzone_thresholds_v)
    assert rep["mpi"]["fit_rmse_um"] < 0.3  # measured 0.20 µm (creep, rate dependence)
    assert baselines.hammerstein.linear.freq_hz == pytest.approx(2100.0, rel=0.03)
    json.dumps(rep)  # plain data


def test_iff_fb_beats_pid_and_iff_is_accurate_at_1hz(baselines, stage):
    ctl = baselines.controllers()
    assert set(ctl) == {"IFF", "IFF+FB", "PID"}
    traj10 = trajectories.sine(10.0)
    pid = ctl["PID"].simulate(stage, traj10)
    # the feedforward object runs in closed_loop.simulate directly, beside its feedback
    iff_fb = simulate(stage, traj10, baselines.iff_fb, baselines.iff_fb.fb)
    assert iff_fb.n_saturated == 0
    # measured (default loop, seed 0; the same under OPENBLAS_CORETYPE = default /
    # Sandybridge): IFF+FB 0.0651 µm, PID 2.514 µm RMS at 10 Hz (0.026×): bound at 2×
    assert iff_fb.e_rms_um < 0.052 * pid.e_rms_um
    iff = simulate(stage, trajectories.sine(1.0), baselines.iff)
    assert iff.u_fb.max() == 0.0
    assert iff.e_rms_um < 0.3  # measured 0.19 µm RMS (creep is not modelled)
    assert iff.e_max_um < 0.6  # measured 0.39 µm


def test_pipeline_runs_on_any_plant_with_a_given_feedback():
    plant, _ = _exact_plant()
    with pytest.raises(ValueError, match="pass feedback="):
        identify_baselines(plant)
    pid = DiscretePID(PIDGains(kp=0.005, ki=12.0))
    b = identify_baselines(plant, seed=1, feedback=pid, static_duration_s=2.0)
    assert b.hammerstein.linear.freq_hz == pytest.approx(FN_HZ, rel=0.02)
    res = b.iff.simulate(plant, trajectories.sine(100.0))
    assert res.e_rms_um < 0.5  # 7 plays and 3 dead zones for 10 and 4: measured 0.26 µm


@pytest.mark.parametrize(
    ("name", "cls"), [("mpi_v0_1.json", MPIModel), ("ham_v0_1.json", HammersteinModel)]
)
def test_load_model_reads_files_written_by_0_1(name, cls):
    path = Path(__file__).parent / "data" / name
    loaded = load_model(path)
    assert isinstance(loaded, cls)
    assert loaded.to_dict() == json.loads(path.read_text())["model"]
