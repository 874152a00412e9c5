"""Load a user's Plant from ``'module:attr'`` or ``'path/to/file.py:attr'``."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import sys
from pathlib import Path
from types import ModuleType

from piezo_opt.plant.protocol import Plant, as_plant

__all__ = [
    "load_plant",
]


def load_plant(spec: str) -> Plant:
    """Load a Plant from ``'module:attr'`` or ``'path/to/file.py:attr'``.

    ``attr`` may be a Plant instance, or a class or zero-argument factory returning one. A
    module name is imported with :func:`importlib.import_module` (it must be importable: on
    ``PYTHONPATH`` or installed); a path ending in ``.py`` is loaded from that file.
    ``sys.path`` is left as it is.

    Parameters
    ----------
    spec : str
        ``'module:attr'`` or ``'path/to/file.py:attr'``.

    Returns
    -------
    Plant
        The plant, through :func:`~piezo_opt.plant.protocol.as_plant`.

    Raises
    ------
    ValueError
        If the spec is malformed, the module or file cannot be loaded, it has no ``attr``,
        or ``attr`` does not give a Plant.
    """
    target, sep, attr = spec.rpartition(":")
    if not sep or not target or not attr:
        raise ValueError(
            f"--plant must look like 'module:attr' or 'path/to/file.py:attr', got {spec!r}"
        )
    module = _module_from_file(target) if target.endswith(".py") else _module_named(target)
    try:
        obj = getattr(module, attr)
    except AttributeError:
        raise ValueError(f"plant module {target!r} has no attribute {attr!r}") from None
    if inspect.isclass(obj) or (callable(obj) and not hasattr(obj, "step")):
        obj = obj()
    try:
        return as_plant(obj)
    except TypeError as exc:
        raise ValueError(f"{spec}: {attr!r} is not a Plant: {exc}") from None


def _module_named(name: str) -> ModuleType:
    """Import an importable module by name, or raise ValueError saying why it failed."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise ValueError(
            f"cannot import plant module {name!r} ({exc}); put it on PYTHONPATH or give "
            "the file as 'path/to/file.py:attr'"
        ) from None


def _module_from_file(path: str) -> ModuleType:
    """Load a Python file as a module (``sys.path`` untouched)."""
    file = Path(path).expanduser()
    if not file.is_file():
        raise ValueError(f"cannot import plant module: no file {str(file)!r}")
    spec = importlib.util.spec_from_file_location(f"piezo_opt_user_plant_{file.stem}", file)
    if spec is None or spec.loader is None:
        raise ValueError(f"cannot import plant module from {str(file)!r}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # as for an import: dataclasses and pickle look it up
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[spec.name]
        raise ValueError(
            f"cannot import plant module {str(file)!r}: {type(exc).__name__}: {exc}"
        ) from exc
    return module
