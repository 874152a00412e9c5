"""The journal of a sweep: its cases and an append-only record of the finished ones.

A sweep is a list of :class:`Case` (an id and the params that define it) and a
configuration (study settings, code version, …). Every finished case (ok or failed) is
appended to a JSON-lines journal as soon as it finishes (written, flushed and
``fsync``-ed), so a crashed or interrupted sweep loses at most the cases that were running.
:func:`open_journal` starts a journal or, on resume, reads it back, checks that it was
written by the same configuration and returns the cases it holds.

Journal layout (one JSON document per line)::

    {"schema_version": 1, "kind": "sweep_journal", "config": {...}}
    {"case_id": "stage-0000", "status": "ok", "params": {...}, "rows": [{...}, ...]}
    {"case_id": "stage-0001", "status": "failed", "params": {...}, "rows": [{...}],
     "traceback": "..."}

Later lines for the same case win (a retried failure). Non-finite floats are written as
Python's JSON extensions ``NaN`` / ``Infinity``, which :mod:`json` reads back.
"""

from __future__ import annotations

import hashlib
import json
import numbers
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from piezo_opt.io import atomic_write

__all__ = [
    "JOURNAL_SCHEMA_VERSION",
    "RESERVED_COLUMNS",
    "Case",
    "JournalWriter",
    "code_fingerprint",
    "open_journal",
    "plain_json",
    "read_journal",
]


def code_fingerprint() -> str:
    """SHA-256 of the piezo_opt package's source files (first 16 hex digits).

    Studies put it in their sweep configuration, so ``resume`` refuses to mix rows computed
    by different code.
    """
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


#: Version of the journal layout.
JOURNAL_SCHEMA_VERSION = 1


_JOURNAL_KIND = "sweep_journal"


#: Columns every row of a sweep has, first in the table.
RESERVED_COLUMNS = ("case_id", "status", "error")


def plain_json(value: Any, where: str, *, scalar_only: bool) -> Any:
    """Return ``value`` as plain JSON data (numpy scalars converted) or raise naming it."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    if not scalar_only:
        if isinstance(value, dict):
            out = {}
            for k, v in value.items():
                if not isinstance(k, str):
                    raise TypeError(f"{where}: key {k!r} is not a string")
                out[k] = plain_json(v, f"{where}[{k!r}]", scalar_only=False)
            return out
        if isinstance(value, (list, tuple)):
            return [plain_json(v, f"{where}[{i}]", scalar_only=False) for i, v in enumerate(value)]
    allowed = "None, bool, int, float or str" if scalar_only else "JSON data"
    raise TypeError(f"{where} = {value!r} ({type(value).__name__}) is not {allowed}")


@dataclass(frozen=True)
class Case:
    """One case of a sweep: an identifier and the parameters that define it.

    Parameters
    ----------
    case_id : str
        Unique, stable identifier, sortable (e.g. ``"stage-0007"``); the journal and the
        table refer to the case by it.
    params : dict of str to Any
        JSON data (numbers, strings, lists, dicts; numpy scalars are converted) defining the
        case; copied into every row of the case, before the row's own keys. Keys must not
        be ``case_id``, ``status`` or ``error``.

    Raises
    ------
    TypeError, ValueError
        For an empty or non-string ``case_id``, non-JSON params or a reserved key.
    """

    case_id: str
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.case_id, str) or not self.case_id.strip():
            raise ValueError(f"Case.case_id must be a non-empty string, got {self.case_id!r}")
        if not isinstance(self.params, dict):
            raise TypeError(
                f"Case {self.case_id!r}: params must be a dict, got {type(self.params).__name__}"
            )
        params = plain_json(self.params, f"Case {self.case_id!r} params", scalar_only=False)
        clash = [k for k in RESERVED_COLUMNS if k in params]
        if clash:
            raise ValueError(
                f"Case {self.case_id!r}: params use the reserved key(s) {', '.join(clash)}"
            )
        object.__setattr__(self, "params", params)


@dataclass(frozen=True)
class _Journal:
    config: Any
    entries: dict[str, dict[str, Any]]
    good_bytes: int
    torn: bool


def _parse_journal(path: Path) -> _Journal:
    data = path.read_bytes()
    pos, number, header, entries, torn = 0, 0, None, {}, False
    while pos < len(data):
        number += 1
        nl = data.find(b"\n", pos)
        if nl == -1:  # no line end: a write interrupted by a crash
            torn = bool(data[pos:].strip())
            break
        line = data[pos:nl]
        try:
            doc = json.loads(line)
            if not isinstance(doc, dict):
                raise ValueError("not a JSON object")
            if header is not None and (
                not isinstance(doc.get("case_id"), str) or not isinstance(doc.get("rows"), list)
            ):
                raise ValueError("no case_id or rows")
        except ValueError as exc:
            if header is not None and not data[nl + 1 :].strip():  # the last line
                torn = True
                break
            raise ValueError(
                f"{path}: line {number} is corrupt ({exc}); only the last line of a journal "
                "may be damaged (by a crash while writing it)"
            ) from None
        if header is None:
            if doc.get("kind") != _JOURNAL_KIND:
                raise ValueError(f"{path}: not a sweep journal (first line: {line[:80]!r})")
            if doc.get("schema_version") != JOURNAL_SCHEMA_VERSION:
                raise ValueError(
                    f"{path}: journal schema_version {doc.get('schema_version')!r}, this "
                    f"piezo_opt reads {JOURNAL_SCHEMA_VERSION}"
                )
            header = doc
        else:
            entries[doc["case_id"]] = doc
        pos = nl + 1
    if header is None:
        raise ValueError(
            f"{path}: the journal has no complete header line (no case finished): "
            "delete it and start the sweep again"
        )
    return _Journal(header.get("config"), entries, pos, torn)


def read_journal(path: str | os.PathLike) -> tuple[Any, dict[str, dict[str, Any]]]:
    """Read a sweep journal: its configuration and the last entry of every finished case.

    A damaged last line (a crash while writing it) is ignored.

    Parameters
    ----------
    path : str or os.PathLike
        Journal file written by :func:`run_sweep`.

    Returns
    -------
    config : Any
        The ``config`` the sweep was started with.
    entries : dict of str to dict
        Case id → ``{"case_id", "status", "params", "rows", ...}``, in journal order.

    Raises
    ------
    ValueError
        If the file is not a sweep journal or a line other than the last is corrupt.
    """
    journal = _parse_journal(Path(path))
    return journal.config, journal.entries


def _same_json(a: Any, b: Any) -> bool:
    """Compare two JSON values as written (NaN equals NaN, key order ignored)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _describe_difference(old: Any, new: Any) -> str:
    """Say how two configurations differ (the first few top-level keys)."""
    if isinstance(old, dict) and isinstance(new, dict):
        absent = "<absent>"
        diff = [
            k
            for k in sorted(set(old) | set(new))
            if k not in old or k not in new or not _same_json(old[k], new[k])
        ]
        parts = [
            f"{k}: journal {old.get(k, absent)!r}, now {new.get(k, absent)!r}" for k in diff[:5]
        ]
        more = f" (and {len(diff) - 5} more)" if len(diff) > 5 else ""
        return "; ".join(parts) + more
    return f"journal {old!r}, now {new!r}"


class JournalWriter:
    """Append-only journal: one line per finished case, flushed and fsync-ed."""

    def __init__(self, path: Path, good_bytes: int | None) -> None:
        self.path = path
        self._fh: IO[bytes] = open(path, "r+b" if good_bytes is not None else "ab")
        try:
            self._lock()
            if good_bytes is not None:  # drop a torn last line before appending
                self._fh.truncate(good_bytes)
                self._fh.seek(good_bytes)
        except BaseException:
            self._fh.close()
            raise

    def _lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            return
        try:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise RuntimeError(
                f"{self.path} is in use by another running sweep; wait for it to finish"
            ) from None

    def append(self, entry: dict[str, Any]) -> None:
        """Write one entry as a line, flush it and ``fsync`` the file."""
        self._fh.write((json.dumps(entry, separators=(",", ":")) + "\n").encode())
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        """Close the file (and release its lock)."""
        self._fh.close()


def _start_journal(path: Path, config: Any) -> None:
    """Write a new journal holding only its header line."""
    header = {"schema_version": JOURNAL_SCHEMA_VERSION, "kind": _JOURNAL_KIND, "config": config}
    line = (json.dumps(header, separators=(",", ":")) + "\n").encode()
    atomic_write(path, lambda fh: fh.write(line))


def _resumed_entries(
    path: Path, journal: _Journal, cases: list[Case], retry_failed: bool
) -> dict[str, dict[str, Any]]:
    """Entries of the journal that stand for cases asked for now (params checked)."""
    done: dict[str, dict[str, Any]] = {}
    by_id = {c.case_id: c for c in cases}
    for cid, entry in journal.entries.items():
        if cid not in by_id:
            continue  # a case of this configuration not asked for this time
        if not _same_json(entry.get("params"), by_id[cid].params):
            raise ValueError(
                f"{path}: case {cid!r} was journalled with params {entry.get('params')!r}, "
                f"now it has {by_id[cid].params!r}; use a new journal for new cases"
            )
        if retry_failed and entry.get("status") == "failed":
            continue
        done[cid] = entry
    return done


def open_journal(
    path: Path, cases: list[Case], config: Any, *, resume: bool, retry_failed: bool
) -> tuple[dict[str, dict[str, Any]], int | None]:
    """Start a journal, or read an existing one back for resume.

    Parameters
    ----------
    path : pathlib.Path
        The journal file.
    cases : list of Case
        The cases of the sweep.
    config : JSON data
        The sweep configuration (canonical JSON form); compared with the journal's.
    resume, retry_failed : bool
        As in :func:`piezo_opt.sweep.runner.run_sweep`.

    Returns
    -------
    done : dict of str to dict
        Case id → journal entry of the cases not to run again.
    good_bytes : int or None
        Length of the valid part of an existing journal (a torn last line is cut there), or
        None for a new journal.

    Raises
    ------
    FileExistsError, ValueError
        See :func:`piezo_opt.sweep.runner.run_sweep`.
    """
    exists = path.exists() and path.stat().st_size > 0
    if exists and not resume:
        raise FileExistsError(
            f"sweep journal {path} already exists; pass resume=True (--resume) to continue "
            "that sweep, or choose another journal path (it is never overwritten)"
        )
    if not exists:
        _start_journal(path, config)
        return {}, None
    journal = _parse_journal(path)
    if not _same_json(journal.config, config):
        raise ValueError(
            f"{path}: journal was written by a different sweep configuration: "
            f"{_describe_difference(journal.config, config)}"
        )
    if journal.torn:
        warnings.warn(
            f"{path}: ignoring a damaged last line (a crash while writing it); its case runs again",
            UserWarning,
            stacklevel=3,
        )
    return _resumed_entries(path, journal, cases, retry_failed), journal.good_bytes
