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
