"""The tidy table of a sweep (:class:`SweepResult`) and its CSV form.

One row per dictionary a case returned, cases in the order they were given; every row
starts with ``case_id``, ``status`` and ``error``. :meth:`SweepResult.write_csv` writes it
so that :func:`read_sweep_csv` reads it back bit for bit.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from piezo_opt.io import atomic_write
from piezo_opt.sweep.journal import RESERVED_COLUMNS

__all__ = ["SweepResult", "read_sweep_csv"]


_INT = re.compile(r"[+-]?[0-9]+")


def columns_of(rows: Sequence[dict[str, Any]], param_keys: Sequence[str]) -> list[str]:
    """Table columns: ``case_id, status, error``, the params keys, then the row keys."""
    cols = list(RESERVED_COLUMNS)
    seen = set(cols)
    for k in param_keys:
        if k not in seen:
            cols.append(k)
            seen.add(k)
    for row in rows:
        for k in row:
            if k not in seen:
                cols.append(k)
                seen.add(k)
    return cols


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "True" if value else "False"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (int, str)):
        return str(value)
    return json.dumps(value, separators=(",", ":"))


@dataclass(frozen=True)
class SweepResult:
    """The table of a sweep and how it went.

    Attributes
    ----------
    rows : list of dict
        Every row, cases in the order they were given, rows of a case in the order ``func``
        returned them; each row starts with ``case_id``, ``status`` (``"ok"`` or
        ``"failed"``) and ``error`` (``""`` or ``"ExcType: message"``), then the case's
        params, then the row's own keys.
    n_ok, n_failed : int
        Cases that finished ok / failed, including those read back from the journal.
    n_skipped : int
        Cases taken from the journal on resume instead of being run.
    wall_time_s : float
        Wall time of this call (s).
    journal_path : pathlib.Path
        The journal.
    columns : list of str
        Table columns: ``case_id, status, error``, the params keys, then the row keys in
        first-seen order.
    """

    rows: list[dict[str, Any]]
    n_ok: int
    n_failed: int
    n_skipped: int
    wall_time_s: float
    journal_path: Path
    columns: list[str]

    @property
    def failures(self) -> dict[str, str]:
        """Failed cases: case id → error message (``"ExcType: message"``)."""
        return {r["case_id"]: r["error"] for r in self.rows if r["status"] == "failed"}

    def write_csv(self, path: str | os.PathLike) -> Path:
        """Write the table as CSV, atomically.

        Columns are :attr:`columns`; a missing value is an empty cell, floats are written
        with ``repr`` (they read back bit for bit, ``nan`` and ``inf`` included), list or
        dict params as compact JSON.

        Parameters
        ----------
        path : str or os.PathLike
            Destination file.

        Returns
        -------
        pathlib.Path
            The destination path.
        """
        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(self.columns)
        for row in self.rows:
            writer.writerow([_cell(row.get(c)) for c in self.columns])
        data = text.getvalue().encode()
        return atomic_write(path, lambda fh: fh.write(data))


def _parse_cells(cells: list[str]) -> list[Any]:
    """Type one CSV column: int, float or bool when every non-empty cell is; else str."""
    filled = [c for c in cells if c != ""]
    if not filled:
        return list(cells)
    if all(_INT.fullmatch(c) for c in filled):
        return [int(c) if c != "" else None for c in cells]
    if all("_" not in c for c in filled):
        try:
            values = [float(c) for c in filled]
        except ValueError:
            pass
        else:
            it = iter(values)
            return [next(it) if c != "" else None for c in cells]
    if all(c in ("True", "False") for c in filled):
        return [None if c == "" else c == "True" for c in cells]
    return list(cells)


def read_sweep_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a table written by :meth:`SweepResult.write_csv` back into rows.

    Each column is typed as a whole: int if every non-empty cell is an integer, else float
    if every one is a number, else bool if every one is ``True``/``False``, else str. In a
    typed column an empty cell is None; in a str column it is ``""``. Every row has every
    column.

    Parameters
    ----------
    path : str or os.PathLike
        CSV file.

    Returns
    -------
    list of dict
        The rows, in file order.

    Raises
    ------
    ValueError
        If the file is empty, lacks the ``case_id``/``status``/``error`` columns or a row
        has the wrong number of cells (naming the line).
    """
    path = Path(path)
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: the file is empty (expected a header line)") from None
        missing = [c for c in RESERVED_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"{path}: not a sweep table, missing column(s) {', '.join(missing)}")
        raw = []
        for row in reader:
            if len(row) != len(header):
                raise ValueError(
                    f"{path}: line {reader.line_num} has {len(row)} cells, the header {len(header)}"
                )
            raw.append(row)
    typed = {c: _parse_cells([r[j] for r in raw]) for j, c in enumerate(header)}
    for c in RESERVED_COLUMNS:  # always text, even when every cell looks like a number
        typed[c] = [r[header.index(c)] for r in raw]
    return [{c: typed[c][i] for c in header} for i in range(len(raw))]
