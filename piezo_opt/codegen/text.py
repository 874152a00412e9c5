"""C literals and template text of the generated files.

The templates in ``piezo_opt/codegen/templates`` (package data) are :meth:`str.format`
strings; the literals round-trip a value in the code's precision.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from piezo_opt.io import atomic_write

__all__ = ["c_array", "c_number", "template", "write_text"]


def c_number(value: float, precision: str) -> str:
    """Return a C literal that round-trips ``value`` in the given precision."""
    text = repr(float(value))
    if "e" not in text and "." not in text and "inf" not in text and "nan" not in text:
        text += ".0"
    return text + ("f" if precision == "float" else "")


def c_array(name: str, values: np.ndarray, precision: str, per_line: int = 4) -> str:
    """Return a ``static const rbf_real name[n]`` initialiser of ``values``, ``per_line`` a row."""
    vals = [c_number(v, precision) for v in np.ravel(values)]
    rows = [", ".join(vals[i : i + per_line]) for i in range(0, len(vals), per_line)]
    body = ",\n    ".join(rows)
    return f"static const rbf_real {name}[{len(vals)}] = {{\n    {body}\n}};\n"


def write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write(path, lambda fh: fh.write(text.encode()))


def template(name: str) -> str:
    """Return the text of a template file of ``piezo_opt/codegen/templates``.

    The templates (``Makefile``, ``CMakeLists.txt``, ``main_example.c``, ``README.md``, the
    headers ``rbf_config.h``, ``rbf_params.h``, ``memory_params.h``, ``rbf_float_math.h``
    and their parts) are :meth:`str.format` strings: ``{name}`` is a field, literal braces
    are doubled.

    Parameters
    ----------
    name : str
        File name, e.g. ``'Makefile'``.

    Returns
    -------
    str
        The template text.
    """
    return resources.files(__package__).joinpath("templates", name).read_text(encoding="utf-8")
