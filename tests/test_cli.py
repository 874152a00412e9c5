import json
import re

import pytest

from piezo_opt.cli import main


@pytest.fixture(scope="module")
def simulate_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    assert (
        main(["simulate", "--freq", "10", "--controller", "pid", "--out", str(out), "--quiet"]) == 0
    )
    return out


def test_simulate_writes_metrics_and_figures(simulate_out):
    m = json.loads((simulate_out / "metrics.json").read_text())
    assert m["schema_version"] == 1
    for key in (
        "e_max_um",
        "e_rms_um",
        "bandwidth_hz",
        "gain_margin_db",
        "phase_margin_deg",
        "n_saturated",
    ):
        assert key in m
    assert 0 < m["e_rms_um"] <= m["e_max_um"] < 5.0
    assert m["gain_margin_db"] >= 6.0 and m["phase_margin_deg"] >= 45.0
    assert m["n_saturated"] == 0
    for name in ("tracking.png", "loop.png"):
        data = (simulate_out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert not [p for p in simulate_out.iterdir() if p.name.endswith(".tmp")]


def test_bad_arguments_exit_with_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--freq", "-3"])
    assert exc.value.code == 2
    assert "must be > 0" in capsys.readouterr().err


def test_out_of_range_frequency_is_a_clear_error(tmp_path, capsys):
    code = main(["simulate", "--freq", "15000", "--out", str(tmp_path), "--quiet"])
    assert code == 2
    assert "Nyquist" in capsys.readouterr().err
    assert not (tmp_path / "metrics.json").exists()


def test_timestamped_progress_prefixes_seconds_and_can_be_quiet():
    import io

    from piezo_opt.progress import timestamped

    buf = io.StringIO()
    timestamped(stream=buf)("training the network")
    assert re.fullmatch(r"\[ +\d+\.\d s\] training the network\n", buf.getvalue())
    quiet = io.StringIO()
    timestamped(stream=quiet, quiet=True)("nothing")
    assert quiet.getvalue() == ""


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == "piezo-opt 0.3.0\n"


def test_python_dash_m_runs_the_command_line():
    import os
    import subprocess
    import sys
    from pathlib import Path

    import piezo_opt

    root = str(Path(piezo_opt.__file__).parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-m", "piezo_opt", "--version"], capture_output=True, text=True, env=env
    )
    assert proc.returncode == 0 and proc.stdout == f"piezo-opt {piezo_opt.__version__}\n"


def test_every_command_module_registers_its_parser():
    import argparse

    from piezo_opt.cli import COMMANDS

    for module in COMMANDS:
        sub = argparse.ArgumentParser().add_subparsers()
        parser = module.register(sub)
        assert isinstance(parser, argparse.ArgumentParser), module.__name__
        assert set(sub.choices) == {parser.prog.split()[-1]}, module.__name__


def test_identify_recorded_refuses_an_unknown_model(tmp_path):
    from piezo_opt.baselines.recorded import identify_recorded

    with pytest.raises(ValueError, match="model must be one of"):
        identify_recorded(tmp_path / "run.csv", model="arx")
