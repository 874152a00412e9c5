"""The top-level package loads nothing on import and resolves its public names on access."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import piezo_opt

ROOT = str(Path(piezo_opt.__file__).resolve().parents[1])


def _fresh(code: str) -> str:
    """Run ``code`` in a new interpreter on this worktree; return its standard output."""
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": ROOT, "PATH": ""},
        check=True,
    )
    return proc.stdout.strip()


def test_import_loads_no_submodule_and_no_numerical_library():
    out = _fresh(
        "import sys, piezo_opt; "
        "print(sorted(m for m in sys.modules if m.startswith('piezo_opt')), "
        "'casadi' in sys.modules, 'numpy' in sys.modules)"
    )
    assert out == "['piezo_opt'] False False"


def test_from_import_works_in_a_fresh_interpreter():
    out = _fresh(
        "from piezo_opt import PiezoStage, simulate, sine; "
        "print(PiezoStage.__module__, simulate.__module__, sine.__module__)"
    )
    assert out == "piezo_opt.plant.stage piezo_opt.closed_loop piezo_opt.signals.trajectories"


def test_the_lazy_table_covers_exactly_the_public_names():
    assert set(piezo_opt._EXPORTS) == set(piezo_opt.__all__) - {"__version__"}


@pytest.mark.parametrize("name", sorted(set(piezo_opt.__all__) - {"__version__"}))
def test_every_public_name_is_the_object_of_its_module(name):
    value = getattr(piezo_opt, name)
    module = importlib.import_module(piezo_opt._EXPORTS[name])
    assert value is getattr(module, name)
    namespace: dict = {}
    exec(f"from piezo_opt import {name}", namespace)
    assert namespace[name] is value


def test_dir_lists_every_public_name_before_it_is_loaded():
    assert set(piezo_opt.__all__) <= set(dir(piezo_opt))


def test_subpackages_and_modules_are_attributes_and_unknown_names_raise():
    assert piezo_opt.plant is importlib.import_module("piezo_opt.plant")
    assert piezo_opt.metrics.e_rms is importlib.import_module("piezo_opt.metrics").e_rms
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        piezo_opt.not_a_name  # noqa: B018
