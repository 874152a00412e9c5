"""Files: atomic writes and plain-data (JSON) results with a schema version.

Nothing here unpickles: loading a file never runs code.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["SCHEMA_VERSION", "atomic_write", "save_figure", "write_json"]

#: Version of the JSON layouts written by piezo_opt.
SCHEMA_VERSION = 1


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file atomically: into a temporary file in the same folder, then rename.

    A reader never sees a half-written file, and a failure leaves any previous file intact.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; its folder is created if missing.
    write : callable
        ``write(fh)`` writes the content to the binary file object ``fh``.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json(path: str | os.PathLike, data: dict[str, Any], *, kind: str) -> Path:
    """Write ``data`` as JSON with ``schema_version`` and ``kind`` keys, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination file.
    data : dict
        Plain data (numbers, strings, lists, dicts); NaN and inf are refused.
    kind : str
        What the file holds (e.g. ``'metrics'``), checked when it is read back.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    payload = {"schema_version": SCHEMA_VERSION, "kind": kind, **data}
    text = json.dumps(payload, indent=2, allow_nan=False) + "\n"
    return atomic_write(path, lambda fh: fh.write(text.encode()))


def save_figure(fig: Any, path: str | os.PathLike, **kwargs: Any) -> Path:
    """Save a matplotlib figure atomically; the format follows the file suffix.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        Figure to save.
    path : str or os.PathLike
        Destination (``.png``, ``.pdf``, ``.svg``).
    **kwargs
        Passed to ``Figure.savefig`` (default ``dpi=200``, ``bbox_inches='tight'``).

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    fmt = Path(path).suffix.lstrip(".") or "png"
    opts = {"dpi": 200, "bbox_inches": "tight", **kwargs}
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, **opts))
