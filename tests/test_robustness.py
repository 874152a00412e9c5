import json
import math

import numpy as np
import pytest

from piezo_opt.plant.variation import StageVariation
from piezo_opt.studies.robustness import (
    CONFUSION_CONTROLLERS,
    CONTROLLERS,
    ILC_CONTROLLER,
    ONLINE_CONTROLLER,
    PAPER_CONTROLLER,
    REJECTED_CONTROLLER,
    REJECTED_GAMMA,
    RobustnessConfig,
    evaluate_stage,
    nominal_bundle,
    run_robustness,
    stage_cases,
)
from piezo_opt.sweep.results import read_sweep_csv

FREQS = (10.0, 100.0)


@pytest.fixture(scope="module")
def config():
    return RobustnessConfig(
        n_stages=3, freqs_hz=FREQS, online_runs=2, online_freqs_hz=(50.0,), quick=True
    )


@pytest.fixture(scope="module")
def bundle(config):
    return nominal_bundle(config)


def test_unperturbed_stage_reproduces_the_nominal_errors(bundle, config):
    """With no variation every drawn stage is the nominal one: Table III exactly."""
    flat = RobustnessConfig(**{**config.__dict__, "variation": StageVariation.none()})
    rows = evaluate_stage(stage_cases(flat)[1], bundle, flat)
    tracking = [r for r in rows if r["controller"] in CONTROLLERS]
    assert len(tracking) == len(FREQS) * len(CONTROLLERS)
    learning = {r["controller"]: r for r in rows if r["controller"] not in CONTROLLERS}
    assert set(learning) == {
        ONLINE_CONTROLLER,
        ILC_CONTROLLER,
        PAPER_CONTROLLER,
        REJECTED_CONTROLLER,
    }
    filt = bundle.learning_filter(50.0)
    for name in (ONLINE_CONTROLLER, ILC_CONTROLLER):
        assert learning[name]["filter_gamma"] == filt.gamma
        assert learning[name]["filter_q_cutoff_hz"] == filt.q_cutoff_hz
        # the nominal unit's slope extremes lie inside the model set the filter is robust to
        assert learning[name]["predicted_verdict"] == "contracts"
        assert learning[name]["predicted_contraction"] < 1.0
    assert learning[REJECTED_CONTROLLER]["filter_gamma"] == REJECTED_GAMMA
    assert learning[REJECTED_CONTROLLER]["filter_q_cutoff_hz"] == filt.q_cutoff_hz
    assert math.isnan(learning[PAPER_CONTROLLER]["filter_gamma"])
    for r in tracking:
        ref = bundle.nominal_metrics[r["controller"]][f"{r['freq_hz']:g}"]
        assert r["e_rms_um"] == pytest.approx(ref["e_rms_um"], rel=1e-12)
        assert r["e_max_um"] == pytest.approx(ref["e_max_um"], rel=1e-12)
        assert r["mode_freq_hz"] == bundle.nominal.mode_freq_hz


def test_sweep_writes_table_summary_and_figures(bundle, config, tmp_path, monkeypatch):
    import piezo_opt.studies.robustness.run as rob

    monkeypatch.setattr(rob, "nominal_bundle", lambda cfg, progress=None: bundle)
    result, summary = run_robustness(tmp_path, config, workers=1)
    rows = read_sweep_csv(tmp_path / "robustness.csv")
    per_stage = len(FREQS) * len(CONTROLLERS) + 4  # filtered, γ=2, ILC+FB, paper at 50 Hz
    assert result.n_ok == 3 and result.n_failed == 0 and len(rows) == 3 * per_stage
    assert {r["case_id"] for r in rows} == {"stage-0000", "stage-0001", "stage-0002"}
    for r in rows:
        assert r["status"] == "ok"
        assert 0 < r["e_rms_um"] <= r["e_max_um"] and math.isfinite(r["e_max_um"])
        assert 0.8 * 2100 / math.sqrt(1.3) <= r["mode_freq_hz"] <= 1.2 * 2100
    online = [r for r in rows if r["controller"] not in CONTROLLERS]
    assert len(online) == 3 * 4
    for r in online:
        assert r["freq_hz"] == 50.0 and r["online_runs"] == 2
        assert r["e_rms_best_um"] <= min(r["e_rms_first_um"], r["e_rms_um"])
        assert r["predicted_verdict"] in ("contracts", "diverges")
        assert r["measured_verdict"] in ("contracts", "diverges")
        assert r["halved"] == (r["e_rms_um"] <= 0.5 * r["e_rms_first_um"])
        ratio = r["e_rms_um"] / r["e_rms_first_um"]
        assert r["measured_first_ratio"] == pytest.approx(ratio)  # two runs: one ratio
        assert r["max_run_ratio"] == pytest.approx(ratio)
        assert r["measured_verdict"] == (
            "contracts" if r["halved"] and ratio <= 1.02 else "diverges"
        )
        assert math.isfinite(r["predicted_contraction"]) and r["predicted_contraction"] > 0
    paper = [r for r in online if r["controller"] == PAPER_CONTROLLER]
    d = [abs(r["predicted_first_ratio"] - r["measured_first_ratio"]) for r in paper]
    d = [v for v in d if math.isfinite(v)]
    if d:
        assert summary.online["50"][PAPER_CONTROLLER]["first_ratio_abs_error_median"] == (
            pytest.approx(float(np.median(d)))
        )
    for name in (ONLINE_CONTROLLER, ILC_CONTROLLER, PAPER_CONTROLLER, REJECTED_CONTROLLER):
        s = summary.online["50"][name]
        sel = [r for r in online if r["controller"] == name]
        stable = [r for r in sel if r["loop_stable"]]
        assert s["n"] == 3 and s["n_stable_loop"] == len(stable)
        if stable:
            assert s["halved_fraction"] == pytest.approx(np.mean([r["halved"] for r in stable]))
    conf = summary.confusion
    cases = [r for r in online if r["controller"] in CONFUSION_CONTROLLERS]
    assert conf.n + conf.n_excluded == len(cases) == 9
    assert sum(v for row in conf.matrix.values() for v in row.values()) == conf.n
    assert set(conf.per_controller) <= set(CONFUSION_CONTROLLERS)
    assert summary.learning_filter["50"]["gamma"] == bundle.learning_filter(50.0).gamma
    pid = [r["e_rms_um"] for r in rows if r["controller"] == "PID" and r["freq_hz"] == 100.0]
    s = summary.controllers["PID"]["100"]
    assert s["n"] == 3 and s["e_rms_um_median"] == pytest.approx(np.median(pid))
    assert s["e_rms_um_max"] == pytest.approx(max(pid))
    saved = json.loads((tmp_path / "robustness_summary.json").read_text())
    assert saved["kind"] == "robustness_summary" and saved["n_stages"] == 3
    for name in ("robustness_errors.png", "robustness_vs_parameter.png", "robustness_online.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_a_stage_that_cannot_be_built_is_a_failed_row(bundle, monkeypatch, tmp_path):
    """A mode above fs/2 is not a valid stage: that case fails, the sweep completes."""
    import piezo_opt.studies.robustness.run as rob

    monkeypatch.setattr(rob, "nominal_bundle", lambda cfg, progress=None: bundle)
    bad = RobustnessConfig(
        n_stages=2,
        freqs_hz=FREQS,
        online_runs=0,
        quick=True,
        variation=StageVariation(resonance_factor=(1.0, 6.0)),
    )
    result, summary = run_robustness(tmp_path, bad, workers=1)
    status = {r["case_id"]: r for r in result.rows}
    failed = [r for r in result.rows if r["status"] == "failed"]
    assert failed and summary.n_failed == len({r["case_id"] for r in failed})
    assert all("mode" in r["error"] for r in failed)
    assert result.n_ok + result.n_failed == 2 and len(status) == 2


def test_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="n_stages"):
        RobustnessConfig(n_stages=0)
    with pytest.raises(ValueError, match="online_runs"):
        RobustnessConfig(online_runs=1)
    with pytest.raises(ValueError, match="freqs_hz"):
        RobustnessConfig(freqs_hz=(10.0, -1.0))
    with pytest.raises(TypeError, match="StageVariation"):
        RobustnessConfig(variation={"resonance_factor": (1, 1)})


def test_two_local_workers_and_a_dask_cluster_give_the_same_table(bundle, monkeypatch, tmp_path):
    """The robustness sweep itself: process pool (2 workers) and LocalCluster, same seed."""
    import distributed

    import piezo_opt.studies.robustness.run as rob

    monkeypatch.setattr(rob, "nominal_bundle", lambda cfg, progress=None: bundle)
    cfg = RobustnessConfig(n_stages=3, freqs_hz=FREQS, online_runs=0, quick=True)
    pool, _ = run_robustness(tmp_path / "pool", cfg, workers=2)
    with distributed.LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        dask, _ = run_robustness(tmp_path / "dask", cfg, scheduler=cluster.scheduler_address)
    assert pool.n_ok == dask.n_ok == 3
    assert pool.rows == dask.rows
    a = (tmp_path / "pool" / "robustness.csv").read_bytes()
    assert a == (tmp_path / "dask" / "robustness.csv").read_bytes()


@pytest.fixture
def separate_cluster(tmp_path):
    """A hand-started cluster: ``dask scheduler`` and ``dask worker --nworkers 2 --nthreads 1``.

    Separate processes started from the command line, as a user starts them (their nannies
    give the workers ``OPENBLAS_NUM_THREADS=1``); yields the scheduler address.
    """
    import os
    import signal
    import subprocess
    import sys
    import time

    from distributed import Client

    env = _cli_env()
    env.pop("OPENBLAS_NUM_THREADS", None)
    sched_file = tmp_path / "scheduler.json"
    commands = [  # `dask scheduler …` and `dask worker …` of this Python
        ["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0"],
        ["distributed.cli.dask_worker", "--nworkers", "2", "--nthreads", "1"],
    ]
    procs = []
    try:
        for cmd in commands:
            cmd = [
                sys.executable,
                "-m",
                *cmd,
                "--no-dashboard",
                "--scheduler-file",
                str(sched_file),
            ]
            procs.append(
                subprocess.Popen(
                    cmd,
                    env=env,
                    cwd=tmp_path,
                    start_new_session=True,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
            deadline = time.monotonic() + 60
            while not sched_file.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
        with Client(scheduler_file=str(sched_file), timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            address = client.scheduler.address
        yield address
    finally:
        for proc in reversed(procs):  # workers first, then the scheduler
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def test_separate_dask_cluster_and_local_workers_give_the_same_bytes(
    bundle, monkeypatch, tmp_path, separate_cluster
):
    """Online rows (SVD, lstsq, complex matmul) on a hand-started cluster and a 2-process pool.

    The pool's processes start with two OpenBLAS threads, the cluster's workers with one:
    the sweep runs every case single-threaded, so the CSV bytes agree.
    """
    import piezo_opt.studies.robustness.run as rob

    monkeypatch.setattr(rob, "nominal_bundle", lambda cfg, progress=None: bundle)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")  # inherited by the spawned pool
    cfg = RobustnessConfig(
        n_stages=2, freqs_hz=(100.0,), online_runs=2, online_freqs_hz=(50.0,), quick=True
    )
    pool, _ = run_robustness(tmp_path / "pool", cfg, workers=2)
    dask, _ = run_robustness(tmp_path / "dask", cfg, scheduler=separate_cluster)
    assert pool.n_ok == dask.n_ok == 2
    assert sum(r["controller"] == ONLINE_CONTROLLER for r in dask.rows) == 2
    a = (tmp_path / "pool" / "robustness.csv").read_bytes()
    assert a == (tmp_path / "dask" / "robustness.csv").read_bytes()


def test_fingerprint_ignores_the_fit_report(bundle):
    """The training's fit report (wall time) does not determine results: not fingerprinted."""
    import dataclasses

    report = dict(bundle.network["fit_report"] or {})
    report["wall_time_s"] = -1.0
    other = dataclasses.replace(bundle, network={**bundle.network, "fit_report": report})
    assert other.fingerprint() == bundle.fingerprint()
    weights = np.asarray(bundle.network["weights_v"], dtype=float) + 1e-9
    changed = dataclasses.replace(bundle, network={**bundle.network, "weights_v": weights.tolist()})
    assert changed.fingerprint() != bundle.fingerprint()


def _cli(out, *extra):
    """Command line of a small quick robustness sweep through the CLI."""
    import sys

    code = "import sys; from piezo_opt.cli import main; sys.exit(main(sys.argv[1:]))"
    args = ["sweep", "robustness", "--n", "5", "--workers", "2", "--quick", "--quiet"]
    args += ["--online-runs", "0", "--freqs", "10,100", "--out", str(out)]
    return [sys.executable, "-c", code, *args, *extra]


def _cli_env():
    import os
    from pathlib import Path

    import piezo_opt

    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(piezo_opt.__file__).resolve().parents[1])
    return env


def test_killed_sweep_resumes_to_the_same_table(tmp_path):
    """SIGKILL mid-sweep, tear the journal's last line, ``--resume``: the same CSV bytes."""
    import os
    import signal
    import subprocess
    import time

    env = _cli_env()
    full = tmp_path / "full"
    subprocess.run(_cli(full), env=env, check=True, timeout=600, capture_output=True)

    part = tmp_path / "part"
    journal = part / "robustness_journal.jsonl"
    proc = subprocess.Popen(
        _cli(part),
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            if journal.exists() and journal.read_bytes().count(b"\n") >= 3:  # header + 2 cases
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the sweep finished before it could be killed"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its pool workers
        proc.wait()
    data = journal.read_bytes()
    n_cases = data.count(b"\n") - 1
    assert 2 <= n_cases < 5
    journal.write_bytes(data[:-7])  # a write torn by the crash
    done = subprocess.run(
        _cli(part, "--resume"), env=env, timeout=600, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert (part / "robustness.csv").read_bytes() == (full / "robustness.csv").read_bytes()
    summary = json.loads((part / "robustness_summary.json").read_text())
    assert summary["n_resumed"] == n_cases - 1
