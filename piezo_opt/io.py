"""Files: atomic writes, plain-data (JSON) results with a schema version, recorded runs.

:func:`write_json` and :func:`read_json` write and read a JSON object with ``schema_version``
and ``kind`` keys; :func:`json_ready` turns results (numpy scalars and arrays, NaN, inf)
into the plain data JSON holds. Nothing here unpickles: loading a file never runs code.
"""

from __future__ import annotations

import csv
import io
import json
import math
import numbers
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from piezo_opt.paper import U_RANGE_V
from piezo_opt.sampling import JITTER_RTOL, SampleClock

__all__ = [
    "RUN_COLUMNS",
    "SCHEMA_VERSION",
    "RecordedRun",
    "atomic_write",
    "csv_number",
    "json_ready",
    "load_json",
    "read_json",
    "read_run_csv",
    "save_figure",
    "write_json",
    "write_run_csv",
    "write_table_csv",
]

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


def json_ready(value: Any) -> Any:
    """Return ``value`` as plain JSON data; NaN and ±inf become None.

    Dicts (keys kept), lists and tuples are converted item by item (tuples become lists),
    numpy arrays become nested lists, numpy scalars Python ones; a bool stays a bool, an
    integer an int, a real number a float (None if not finite), a complex number
    ``[re, im]``. Anything else (str, None, …) is returned unchanged.

    Parameters
    ----------
    value : Any
        Data to convert.

    Returns
    -------
    Any
        The converted data.
    """
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, numbers.Complex):
        return [json_ready(value.real), json_ready(value.imag)]
    return value


def load_json(
    path: str | os.PathLike,
    kind: str | Sequence[str],
    build: Callable[[dict[str, Any]], Any],
    *,
    what: str | None = None,
    writer: str | None = None,
) -> Any:
    """Read a file of :func:`write_json` (:func:`read_json`) and build an object from it.

    ``build(data)`` gets the file's content (``schema_version`` and ``kind`` included); a
    ``ValueError`` it raises is raised again with the file's path in front.
    """
    data = read_json(path, kind, what=what, writer=writer)
    try:
        return build(data)
    except ValueError as exc:
        raise ValueError(f"{Path(path)}: {exc}") from None


def read_json(
    path: str | os.PathLike,
    kind: str | Sequence[str],
    *,
    what: str | None = None,
    writer: str | None = None,
) -> dict[str, Any]:
    """Read a JSON object written by :func:`write_json` and check its kind and schema version.

    Parameters
    ----------
    path : str or os.PathLike
        JSON file.
    kind : str or sequence of str
        The ``kind`` (or kinds) the file must hold.
    what : str, optional
        What the file should be, for messages (e.g. ``'an RBF network model'``); default
        ``'a <kind> file'``.
    writer : str, optional
        What writes such files, for messages (e.g. ``'`piezo-opt identify`'``).

    Returns
    -------
    dict
        The file's content, ``schema_version`` and ``kind`` included.

    Raises
    ------
    ValueError
        Naming the file: not JSON, not a JSON object, another kind, another schema version.
    OSError
        If the file cannot be read.
    """
    path = Path(path)
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, found {type(data).__name__}")
    found = data.get("kind")
    if found not in kinds:
        expected = " or ".join(repr(k) for k in kinds)
        if writer is not None:
            expected += f", as written by {writer}"
        raise ValueError(
            f"{path}: holds kind {found!r}, not {what or f'a {kinds[0]} file'} "
            f"(expected {expected})"
        )
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema_version {version!r} is not supported (expected {SCHEMA_VERSION})"
        )
    return data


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


# -- recorded closed-loop runs (CSV) ------------------------------------------------------

#: Columns of a recorded run, in file order, with their units.
RUN_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_s", "s"),
    ("r_um", "µm"),
    ("u_ff_v", "V"),
    ("u_fb_v", "V"),
    ("y_um", "µm"),
)
_UNIT_SUFFIXES = {
    "s": "s",
    "ms": "ms",
    "us": "µs",
    "um": "µm",
    "nm": "nm",
    "mm": "mm",
    "m": "m",
    "v": "V",
    "mv": "mV",
}


@dataclass(frozen=True, eq=False)
class RecordedRun:
    """One closed-loop run as recorded on a stage (or exported from a simulation).

    Attributes
    ----------
    t_s : numpy.ndarray
        Sample times (s), uniformly spaced.
    r_um : numpy.ndarray
        Reference position (µm).
    u_ff_v, u_fb_v : numpy.ndarray
        Feedforward and feedback control (V); the applied control is their sum.
    y_um : numpy.ndarray
        Measured position (µm).
    name : str
        Label (e.g. the file name).
    """

    t_s: np.ndarray
    r_um: np.ndarray
    u_ff_v: np.ndarray
    u_fb_v: np.ndarray
    y_um: np.ndarray
    name: str = "run"

    @property
    def u_v(self) -> np.ndarray:
        """Total control ``u_ff + u_fb`` (V)."""
        return self.u_ff_v + self.u_fb_v

    @property
    def clock(self) -> SampleClock:
        """Sample rate and timestamp jitter of the time column (:mod:`piezo_opt.sampling`)."""
        return SampleClock.from_times(self.t_s)

    @property
    def fs_hz(self) -> float:
        """Sample rate (Hz): 1 / the median spacing of the time column."""
        return self.clock.fs_hz

    @classmethod
    def from_result(cls, result: Any, name: str = "simulated") -> RecordedRun:
        """Record a ``TrackingResult`` as a real stage would: measured y, not true y.

        ``u_fb_v`` is the feedback actually applied, ``u − u_ff`` with u the saturated total
        control, so that ``u_ff + u_fb`` is the voltage the stage received.
        """
        u_ff = np.asarray(result.u_ff, dtype=float)
        return cls(
            t_s=np.asarray(result.t, dtype=float),
            r_um=np.asarray(result.r, dtype=float),
            u_ff_v=u_ff,
            u_fb_v=np.asarray(result.u, dtype=float) - u_ff,
            y_um=np.asarray(result.y, dtype=float),
            name=name,
        )


def _unit_mismatch(name: str) -> str | None:
    """Explain why a header column looks like an expected one with another unit."""
    if "_" not in name:
        return None
    stem, suffix = name.rsplit("_", 1)
    for col, unit in RUN_COLUMNS:
        col_stem, col_suffix = col.rsplit("_", 1)
        if stem == col_stem and suffix.lower() != col_suffix and suffix.lower() in _UNIT_SUFFIXES:
            return (
                f"column {name!r} is in {_UNIT_SUFFIXES[suffix.lower()]}, expected {col!r} "
                f"in {unit}: convert the data"
            )
    return None


def read_run_csv(
    path: str | os.PathLike,
    *,
    u_limits_v: tuple[float, float] = U_RANGE_V,
    jitter_rtol: float = JITTER_RTOL,
) -> RecordedRun:
    """Read and validate a recorded run from CSV.

    The file has a header line with the columns ``t_s, r_um, u_ff_v, u_fb_v, y_um`` (any
    order; extra columns are ignored) and one row per sample.

    Parameters
    ----------
    path : str or os.PathLike
        CSV file.
    u_limits_v : tuple of float, default (0.0, 10.0)
        Admissible range of the total control ``u_ff + u_fb`` (V).
    jitter_rtol : float, default 1e-3
        Largest timestamp jitter accepted, relative to the median sample spacing (see
        :mod:`piezo_opt.sampling`: the sample rate is 1 / median spacing and the samples are
        taken as uniformly spaced).

    Returns
    -------
    RecordedRun
        The validated run.

    Raises
    ------
    ValueError
        Naming the row (1-based data row, the header is row 0) and column: a missing column
        or one in another unit, a value that is not a number, NaN or inf, time that does not
        increase or is not uniformly sampled, total control outside ``u_limits_v``.
    """
    path = Path(path)
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"{path}: the file is empty (expected a header line)") from None
        rows = [row for row in reader if row and any(c.strip() for c in row)]
    index = {}
    for col, _unit in RUN_COLUMNS:
        if col in header:
            index[col] = header.index(col)
            continue
        for h in header:
            why = _unit_mismatch(h)
            if why and h.rsplit("_", 1)[0] == col.rsplit("_", 1)[0]:
                raise ValueError(f"{path}: {why}")
        raise ValueError(
            f"{path}: missing column {col!r}; the header must contain "
            f"{', '.join(c for c, _ in RUN_COLUMNS)} (found: {', '.join(header)})"
        )
    if len(rows) < 3:
        raise ValueError(f"{path}: needs at least 3 data rows, found {len(rows)}")
    data = np.empty((len(rows), len(RUN_COLUMNS)))
    for i, row in enumerate(rows, start=1):
        for j, (col, _unit) in enumerate(RUN_COLUMNS):
            k = index[col]
            data[i - 1, j] = csv_number(path, i, col, row[k] if k < len(row) else "<missing>")
    t = data[:, 0]
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 2
        raise ValueError(f"{path}: row {i}, column 't_s': time does not increase ({t[i - 1]} s)")
    clock = SampleClock.from_times(t)
    if not clock.jitter_max <= jitter_rtol:
        k = clock.worst_index
        raise ValueError(
            f"{path}: row {k + 2}, column 't_s': sample spacing {dt[k]:.6g} s differs by "
            f"{100 * clock.jitter_max:.3g} % from the median {clock.dt_s:.6g} s (at most "
            f"{100 * jitter_rtol:.3g} % is accepted); the data must be uniformly sampled"
        )
    u = data[:, 2] + data[:, 3]
    lo, hi = u_limits_v
    out = np.flatnonzero((u < lo - 1e-9) | (u > hi + 1e-9))
    if out.size:
        i = int(out[0]) + 1
        raise ValueError(
            f"{path}: row {i}, columns 'u_ff_v' + 'u_fb_v' = {u[out[0]]:.6g} V is outside "
            f"[{lo}, {hi}] V ({out.size} rows); record the applied (saturated) control"
        )
    return RecordedRun(*(data[:, j].copy() for j in range(len(RUN_COLUMNS))), name=path.stem)


def csv_number(path: str | os.PathLike, row: int, column: str, cell: str) -> float:
    """Return a CSV cell as a finite float, or raise ``ValueError`` naming file, row and column.

    ``row`` is the 1-based data row (after the header), ``column`` the column's name.
    """
    try:
        value = float(cell)
    except ValueError:
        raise ValueError(
            f"{path}: row {row}, column {column!r}: {cell!r} is not a number"
        ) from None
    if not math.isfinite(value):
        raise ValueError(f"{path}: row {row}, column {column!r}: value is {value}")
    return value


def write_table_csv(
    path: str | os.PathLike, columns: Sequence[str], values: np.ndarray, *, what: str = "table"
) -> Path:
    """Write a numeric table as CSV with a header, atomically (17 significant digits).

    Raises
    ------
    ValueError
        If the table does not have one column per name or holds NaN or inf (nothing written).
    """
    a = np.asarray(values, dtype=float)
    if a.ndim != 2 or a.shape[1] != len(columns):
        raise ValueError(f"the {what} must have {len(columns)} columns, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"the {what} contains NaN or inf; nothing written")

    def write(fh: IO[bytes]) -> None:
        text = io.StringIO()
        text.write(",".join(columns) + "\n")
        np.savetxt(text, a, delimiter=",", fmt="%.17g")
        fh.write(text.getvalue().encode())

    return atomic_write(path, write)


def write_run_csv(path: str | os.PathLike, run: RecordedRun) -> Path:
    """Write a recorded run as CSV (header ``t_s,r_um,u_ff_v,u_fb_v,y_um``), atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination file.
    run : RecordedRun
        The run; use ``RecordedRun.from_result`` for a simulated ``TrackingResult``.

    Returns
    -------
    pathlib.Path
        The destination path.
    """
    cols = np.column_stack([run.t_s, run.r_um, run.u_ff_v, run.u_fb_v, run.y_um])
    return write_table_csv(path, [c for c, _ in RUN_COLUMNS], cols, what="run")
