"""One rule for recorded times: fs from the median spacing, jitter reported, 0.1 % at most."""

import numpy as np
import pytest

from piezo_opt.cli import main
from piezo_opt.io import read_run_csv
from piezo_opt.models.network import RBFNetwork
from piezo_opt.sampling import JITTER_RTOL, SampleClock
from piezo_opt.signals import trajectories
from piezo_opt.training.dataset import Dataset

FS = 5_000.0


def _jittered_times(n, rel, seed=0):
    """5 kHz stamps with a spacing jitter of ``rel`` of the spacing (0.19998 ms vs 0.2 ms)."""
    rng = np.random.default_rng(seed)
    dt = (1.0 + rel * rng.choice([-1.0, 0.0, 1.0], size=n - 1)) / FS
    return np.concatenate([[0.0], np.cumsum(dt)])


def _write_run(path, t):
    r = 50.0 - 40.0 * np.cos(2 * np.pi * 10.0 * t)
    u_ff = r / 10.0
    u_fb = 0.01 * np.sin(2 * np.pi * 10.0 * t)
    y = r + 0.01 * np.cos(2 * np.pi * 10.0 * t)
    rows = "".join(
        ",".join(f"{v:.17g}" for v in row) + "\n" for row in zip(t, r, u_ff, u_fb, y, strict=True)
    )
    path.write_text("t_s,r_um,u_ff_v,u_fb_v,y_um\n" + rows)
    return path


def test_clock_of_jittered_stamps():
    t = _jittered_times(2001, 1e-4)
    clock = SampleClock.from_times(t).check()
    assert clock.fs_hz == pytest.approx(FS, rel=1e-12)  # the median spacing is the nominal one
    assert clock.jitter_max == pytest.approx(1e-4, rel=1e-6)
    assert 0 < clock.jitter_rms < clock.jitter_max
    grid = clock.grid()
    assert grid.shape == t.shape and grid[0] == t[0]
    np.testing.assert_allclose(np.diff(grid), 1 / FS, rtol=1e-9)
    assert "5000 Hz" in clock.describe() and "jitter" in clock.describe()


def test_clock_refuses_beyond_the_tolerance_naming_the_spacing():
    t = np.arange(100) / FS
    t[40:] += 0.01 / FS  # one spacing 1 % long
    with pytest.raises(ValueError, match=r"t\[40\] - t\[39\] deviates by 1 %.*0\.1 %"):
        SampleClock.from_times(t).check()
    SampleClock.from_times(t).check(rtol=0.02)  # a stated, larger tolerance accepts it
    with pytest.raises(ValueError, match="strictly increasing"):
        SampleClock.from_times([0.0, 1e-3, 1e-3])


def test_read_run_csv_accepts_jitter_and_reports_the_median_rate(tmp_path):
    run = read_run_csv(_write_run(tmp_path / "jitter.csv", _jittered_times(2001, 1e-4)))
    assert run.fs_hz == pytest.approx(FS, rel=1e-12)
    assert run.clock.jitter_max == pytest.approx(1e-4, rel=1e-6)


def test_read_run_csv_refuses_beyond_the_tolerance_with_the_row(tmp_path):
    t = _jittered_times(200, 1e-4)
    t[150:] += 2 * JITTER_RTOL / FS
    with pytest.raises(ValueError, match=r"row 151, column 't_s'.*differs by 0\.2 %"):
        read_run_csv(_write_run(tmp_path / "bad.csv", t))


def test_from_samples_regrids_jittered_times():
    t = _jittered_times(501, 1e-4)
    r = 50.0 - 40.0 * np.cos(2 * np.pi * 10.0 * t)
    traj = trajectories.from_samples(t, r)
    assert traj.fs_hz == pytest.approx(FS, rel=1e-12)
    np.testing.assert_allclose(np.diff(traj.t), 1 / FS, rtol=1e-9)
    with pytest.raises(ValueError, match="uniformly spaced"):
        trajectories.from_samples(t, r, jitter_rtol=1e-5)


def test_dataset_and_train_accept_a_jittered_recording(tmp_path):
    """The case that failed: ``piezo-opt train --data`` with reference features."""
    path = _write_run(tmp_path / "jitter.csv", _jittered_times(2001, 1e-4))
    data = Dataset.from_recorded(read_run_csv(path), features="reference")
    assert data.X.shape == (2001, 4) and np.all(np.isfinite(data.X))
    out = tmp_path / "model.json"
    code = main(
        [
            "train",
            "--data",
            str(path),
            "--out",
            str(out),
            "--hidden",
            "5",
            "--max-iter",
            "20",
            "--quiet",
        ]
    )
    assert code == 0
    assert RBFNetwork.load(out).n_hidden == 5
