"""Shared test set-up: headless matplotlib with its cache in the temp folder, shared contexts."""

import os
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MPLCONFIGDIR", os.path.join(tempfile.gettempdir(), "piezo_opt_mpl"))


@pytest.fixture(scope="session")
def quick_context():
    """The quick-mode study context of the built-in stage at seed 0 (loop, baselines, network)."""
    from piezo_opt.studies.reproduce import prepare

    return prepare(seed=0, quick=True)


@pytest.fixture(scope="session")
def stage_loop():
    """The built-in stage at seed 0 and its default loop design (modules may override it)."""
    from piezo_opt.control.design import design_for_stage
    from piezo_opt.plant.stage import PiezoStage

    stage = PiezoStage(seed=0)
    return stage, design_for_stage(stage)


@pytest.fixture(scope="session")
def sine100(stage_loop):
    """Five periods of the 100 Hz Table III sine at the stage's sample rate."""
    from piezo_opt.signals import trajectories

    stage, _ = stage_loop
    return trajectories.sine(100.0, n_periods=5, fs_hz=stage.fs)
