"""Map a study over its cases: local processes or a dask cluster, journalled and resumable.

A *study* (robustness over drawn stages, a hyper-parameter grid, …) is a function
``func(case) -> list of rows`` and a list of :class:`Case`. :func:`run_sweep` runs the
function on every case, in parallel, and collects a tidy table (:class:`SweepResult`, one
row per dictionary returned, written as CSV by :meth:`SweepResult.write_csv`).

* **Where it runs.** A local pool of ``workers`` processes (started with the ``spawn``
  method, safe with CasADi and threaded libraries; ``workers=1`` runs in this process) or,
  with ``scheduler="tcp://host:port"``, the workers of a running dask.distributed cluster
  (``pip install 'piezo-opt[cluster]'``). Either way ``func`` and everything it refers to
  must be importable where it runs: a top-level function of an installed module (or a
  ``functools.partial`` of one with picklable arguments). The numbers do not depend on where
  a case runs, provided ``func`` is deterministic per case (seed it from the case's
  params).
* **Failures.** A case whose function raises gives one row with ``status="failed"`` and
  ``error="ExcType: message"``; the sweep goes on.
* **Journal.** Every finished case (ok or failed) is appended to a JSON-lines journal as
  soon as it finishes (written, flushed and ``fsync``-ed), so a crashed or interrupted sweep
  loses at most the cases that were running. ``resume=True`` reads the journal back, checks
  that it was written by the same configuration, skips the cases it holds and runs the
  rest. Failed cases are *not* run again on resume (they are deterministic failures as far
  as the sweep can tell); ``retry_failed=True`` runs them again.

Journal layout (one JSON document per line)::

    {"schema_version": 1, "kind": "sweep_journal", "config": {...}}
    {"case_id": "stage-0000", "status": "ok", "params": {...}, "rows": [{...}, ...]}
    {"case_id": "stage-0001", "status": "failed", "params": {...}, "rows": [{...}],
     "traceback": "..."}

Later lines for the same case win (a retried failure). Non-finite floats are written as
Python's JSON extensions ``NaN`` / ``Infinity``, which :mod:`json` reads back.
"""

from __future__ import annotations

import csv
import io
import json
import math
import multiprocessing
import numbers
import os
import pickle
import re
import sys
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TextIO

import numpy as np

from piezo_opt.io import atomic_write

__all__ = [
    "JOURNAL_SCHEMA_VERSION",
    "Case",
    "ProgressBar",
    "SweepResult",
    "code_fingerprint",
    "read_journal",
    "read_sweep_csv",
    "run_sweep",
]


def code_fingerprint() -> str:
    """SHA-256 of the piezo_opt package's source files (first 16 hex digits).

    Studies put it in their sweep configuration, so ``resume`` refuses to mix rows computed
    by different code.
    """
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


#: Version of the journal layout.
JOURNAL_SCHEMA_VERSION = 1


_JOURNAL_KIND = "sweep_journal"


#: Columns every row of a sweep has, first in the table.
_RESERVED = ("case_id", "status", "error")


_INT = re.compile(r"[+-]?[0-9]+")


ProgressCallback = Callable[[int, int, str, str], None]


def _plain(value: Any, where: str, *, scalar_only: bool) -> Any:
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
                out[k] = _plain(v, f"{where}[{k!r}]", scalar_only=False)
            return out
        if isinstance(value, (list, tuple)):
            return [_plain(v, f"{where}[{i}]", scalar_only=False) for i, v in enumerate(value)]
    allowed = "None, bool, int, float or str" if scalar_only else "JSON data"
    raise TypeError(f"{where} = {value!r} ({type(value).__name__}) is not {allowed}")


def _json_canonical(value: Any) -> Any:
    """Return ``value`` as it reads back from JSON (tuples become lists, …)."""
    return json.loads(json.dumps(value))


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
        params = _plain(self.params, f"Case {self.case_id!r} params", scalar_only=False)
        clash = [k for k in _RESERVED if k in params]
        if clash:
            raise ValueError(
                f"Case {self.case_id!r}: params use the reserved key(s) {', '.join(clash)}"
            )
        object.__setattr__(self, "params", params)


def _error_row(case: Case, error: str) -> dict[str, Any]:
    return {"case_id": case.case_id, "status": "failed", "error": error, **case.params}


def _case_rows(case: Case, rows: Any) -> list[dict[str, Any]]:
    """Check what ``func`` returned and build the table rows of a finished case."""
    if isinstance(rows, dict) or not isinstance(rows, (list, tuple)):
        raise TypeError(
            f"func must return a list of dicts (one per row), got {type(rows).__name__}"
        )
    out = []
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise TypeError(f"row {i} returned by func is a {type(row).__name__}, not a dict")
        clash = [k for k in _RESERVED if k in row]
        if clash:
            raise ValueError(f"row {i} returned by func uses the reserved key(s) {clash}")
        plain = {}
        for k, v in row.items():
            if not isinstance(k, str):
                raise TypeError(f"row {i} returned by func has a non-string key {k!r}")
            plain[k] = _plain(v, f"row {i}[{k!r}]", scalar_only=True)
        out.append({"case_id": case.case_id, "status": "ok", "error": "", **case.params, **plain})
    return out


def _run_case(func: Callable[[Case], list[dict[str, Any]]], case: Case) -> dict[str, Any]:
    """Run ``func(case)`` where the sweep runs it; return the journal entry of the case.

    Any exception of ``func`` (or a malformed return value) becomes a failed case.
    """
    try:
        rows = _case_rows(case, func(case))
    except Exception as exc:
        return {
            "case_id": case.case_id,
            "status": "failed",
            "params": case.params,
            "rows": [_error_row(case, f"{type(exc).__name__}: {exc}")],
            "traceback": traceback.format_exc(),
        }
    return {"case_id": case.case_id, "status": "ok", "params": case.params, "rows": rows}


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


class _JournalWriter:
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
        self._fh.write((json.dumps(entry, separators=(",", ":")) + "\n").encode())
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def _columns(rows: Sequence[dict[str, Any]], param_keys: Sequence[str]) -> list[str]:
    cols = list(_RESERVED)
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
        missing = [c for c in _RESERVED if c not in header]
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
    for c in _RESERVED:  # always text, even when every cell looks like a number
        typed[c] = [r[header.index(c)] for r in raw]
    return [{c: typed[c][i] for c in header} for i in range(len(raw))]


class ProgressBar:
    """Progress of a sweep on standard error: ``[#####.....] 12/200 stage-0011 ok  ETA 30 s``.

    Pass an instance as ``progress`` to :func:`run_sweep`. On a terminal the bar is
    redrawn in place; otherwise (a log file) one line is printed per finished case.

    Parameters
    ----------
    stream : file-like, optional
        Where to print; default standard error.
    width : int, default 30
        Characters of the bar.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.width = int(width)
        self._t0 = time.perf_counter()
        self._done0: int | None = None
        self._n_failed = 0
        isatty = getattr(self.stream, "isatty", None)
        self._tty = bool(isatty()) if callable(isatty) else False

    def __call__(self, done: int, total: int, case_id: str, status: str) -> None:
        """Report that ``case_id`` finished with ``status``: ``done`` of ``total`` cases."""
        if self._done0 is None:  # cases before the first report came from the journal
            self._done0 = done - 1
        self._n_failed += status == "failed"
        frac = done / total if total else 1.0
        n_hash = round(self.width * frac)
        bar = "#" * n_hash + "." * (self.width - n_hash)
        ran = done - self._done0
        elapsed = time.perf_counter() - self._t0
        eta = elapsed / ran * (total - done) if ran > 0 else math.nan
        eta_text = "" if done >= total or not math.isfinite(eta) else f"  ETA {eta:.0f} s"
        failed = f"  ({self._n_failed} failed)" if self._n_failed else ""
        line = f"[{bar}] {done}/{total} {case_id} {status}{eta_text}{failed}"
        if self._tty:
            end = "\n" if done >= total else ""
            print(f"\r{line}\x1b[K", end=end, file=self.stream, flush=True)
        else:
            print(line, file=self.stream, flush=True)


def _check_picklable(func: Callable[..., Any]) -> None:
    if not callable(func):
        raise TypeError(f"func must be callable, got {type(func).__name__}")
    try:
        pickle.dumps(func)
    except Exception as exc:
        raise TypeError(
            f"func {func!r} cannot be pickled ({type(exc).__name__}: {exc}); the sweep runs it "
            "in other processes: use a top-level function of an importable module, or a "
            "functools.partial of one with picklable arguments (no lambda or nested function)"
        ) from None


def _check_cases(cases: Iterable[Case]) -> list[Case]:
    cases = list(cases)
    seen: set[str] = set()
    for i, case in enumerate(cases):
        if not isinstance(case, Case):
            raise TypeError(f"cases[{i}] is a {type(case).__name__}, not a piezo_opt.sweep.Case")
        if case.case_id in seen:
            raise ValueError(f"case_id {case.case_id!r} appears more than once; ids must be unique")
        seen.add(case.case_id)
    return cases


def _default_workers() -> int:
    """CPUs this process may use (``os.cpu_count()`` where the affinity is unknown)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _not_run(case: Case, exc: BaseException, where: str) -> RuntimeError:
    return RuntimeError(
        f"case {case.case_id!r} could not run on {where} ({type(exc).__name__}: {exc}); "
        "func and the module that defines it must be importable there. The finished cases "
        "are in the journal: fix the problem and run again with resume=True (--resume)"
    )


_Entry = dict[str, Any]


_OnDone = Callable[[_Entry], None]


_Func = Callable[[Case], list[dict[str, Any]]]


def _run_local(func: _Func, todo: list[Case], workers: int, on_done: _OnDone) -> None:
    """Run the cases in this process (``workers == 1``) or in a pool of spawned processes."""
    if workers == 1:
        for case in todo:
            on_done(_run_case(func, case))
        return
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    try:
        order = {case.case_id: i for i, case in enumerate(todo)}
        pending = {pool.submit(_run_case, func, case): case for case in todo}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in sorted(finished, key=lambda f: order[pending[f].case_id]):
                case = pending.pop(fut)
                try:
                    entry = fut.result()
                except BrokenProcessPool:
                    raise RuntimeError(
                        f"a worker process died (e.g. a crash in compiled code) while cases "
                        f"such as {case.case_id!r} were running; the finished cases are in the "
                        "journal: run again with resume=True (--resume) to continue"
                    ) from None
                except Exception as exc:
                    raise _not_run(case, exc, "a worker process") from exc
                on_done(entry)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _run_dask(func: _Func, todo: list[Case], scheduler: Any, on_done: _OnDone) -> None:
    """Run the cases on a dask.distributed cluster (a scheduler address or a Client)."""
    try:
        from dask.distributed import Client, as_completed
        from distributed.scheduler import KilledWorker
    except ImportError as exc:
        raise ImportError(
            "running a sweep on a dask cluster needs dask.distributed: "
            "pip install 'piezo-opt[cluster]'"
        ) from exc
    own_client = not isinstance(scheduler, Client)
    if own_client and not isinstance(scheduler, str):
        raise TypeError(
            "scheduler must be a dask scheduler address such as 'tcp://host:8786' or a "
            f"dask.distributed.Client, got {type(scheduler).__name__}"
        )
    client = Client(scheduler) if own_client else scheduler
    futures = {}
    try:
        tag = uuid.uuid4().hex[:8]
        for case in todo:
            key = f"piezo-sweep-{tag}-{case.case_id}"
            futures[client.submit(_run_case, func, case, pure=False, key=key)] = case
        for fut in as_completed(list(futures)):
            case = futures.pop(fut)
            try:
                entry = fut.result()
            except KilledWorker as exc:  # the case crashed every worker it was given to
                entry = {
                    "case_id": case.case_id,
                    "status": "failed",
                    "params": case.params,
                    "rows": [_error_row(case, f"{type(exc).__name__}: {exc}")],
                }
            except Exception as exc:
                raise _not_run(case, exc, "the dask cluster") from exc
            fut.release()
            on_done(entry)
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    finally:
        if own_client:
            client.close()


def run_sweep(
    func: Callable[[Case], list[dict[str, Any]]],
    cases: Iterable[Case],
    journal_path: str | os.PathLike,
    *,
    workers: int | None = None,
    scheduler: Any = None,
    resume: bool = False,
    retry_failed: bool = False,
    config: Any = None,
    progress: ProgressCallback | None = None,
) -> SweepResult:
    """Run ``func`` on every case, in parallel, journalled; return the tidy table.

    Parameters
    ----------
    func : callable
        ``func(case) -> list of dict``: the rows of one case, values None, bool, int, float
        or str (numpy scalars are converted). Must be picklable (a top-level function or a
        ``functools.partial`` of one) and importable where it runs.
    cases : iterable of Case
        The cases, ids unique; the table follows their order.
    journal_path : str or os.PathLike
        Append-only JSON-lines journal (see the module docstring); its folder is created.
    workers : int, optional
        Local processes (default: the CPUs this process may use, ``os.cpu_count()`` where
        that is unknown; never more than the cases to run); 1 runs the cases in this
        process. Not allowed with ``scheduler``.
    scheduler : str or dask.distributed.Client, optional
        Address of a dask.distributed scheduler (``"tcp://host:port"``): the cases run on
        its workers through a client that is closed afterwards (the cluster is left
        running). An existing ``Client`` is used as is and left open.
    resume : bool, default False
        Continue the sweep of an existing journal: check its configuration, take the cases
        it holds and run the others. Without a journal, start a new one.
    retry_failed : bool, default False
        On resume, run the cases the journal holds as failed again (by default they are
        kept as failed and not rerun).
    config : JSON data, optional
        Whatever defines the sweep apart from its cases (study settings, code version, …);
        written in the journal header and compared on resume.
    progress : callable, optional
        ``progress(done, total, case_id, status)`` after each case that ran (``done``
        counts the cases taken from the journal too), e.g. a :class:`ProgressBar`.

    Returns
    -------
    SweepResult
        All rows (also those of cases taken from the journal), counts and wall time (s).

    Raises
    ------
    FileExistsError
        If the journal exists and is not empty and ``resume`` is False.
    ValueError
        On resume, if the journal was written by a different configuration, holds a case
        with other params than now, or is corrupt before its last line; for bad arguments.
    TypeError
        If ``func`` cannot be pickled or a case is not a :class:`Case`.
    ImportError
        If ``scheduler`` is given and dask.distributed is not installed.
    RuntimeError
        If a local worker process dies, a case cannot be started where it should run (e.g.
        its module is not importable there), or another sweep is writing the journal. The
        journal keeps the finished cases.

    Warns
    -----
    UserWarning
        On resume, when the journal's last line is damaged (a crash while writing it): it is
        cut off and its case runs again.
    """
    t0 = time.perf_counter()
    _check_picklable(func)
    cases = _check_cases(cases)
    if scheduler is not None and workers is not None:
        raise ValueError("give either workers (local processes) or scheduler (dask), not both")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, numbers.Integral) or workers < 1
    ):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    try:
        config = _json_canonical(_plain(config, "config", scalar_only=False))
    except TypeError as exc:
        raise TypeError(f"config must be JSON data: {exc}") from None
    path = Path(journal_path)
    exists = path.exists() and path.stat().st_size > 0
    done: dict[str, dict[str, Any]] = {}
    good_bytes = None
    if exists and not resume:
        raise FileExistsError(
            f"sweep journal {path} already exists; pass resume=True (--resume) to continue "
            "that sweep, or choose another journal path (it is never overwritten)"
        )
    if exists:
        journal = _parse_journal(path)
        if not _same_json(journal.config, config):
            raise ValueError(
                f"{path}: journal was written by a different sweep configuration: "
                f"{_describe_difference(journal.config, config)}"
            )
        if journal.torn:
            warnings.warn(
                f"{path}: ignoring a damaged last line (a crash while writing it); "
                "its case runs again",
                UserWarning,
                stacklevel=2,
            )
        good_bytes = journal.good_bytes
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
    else:
        header = {
            "schema_version": JOURNAL_SCHEMA_VERSION,
            "kind": _JOURNAL_KIND,
            "config": config,
        }
        line = (json.dumps(header, separators=(",", ":")) + "\n").encode()
        atomic_write(path, lambda fh: fh.write(line))

    todo = [c for c in cases if c.case_id not in done]
    n_skipped = len(cases) - len(todo)
    total = len(cases)
    counter = {"done": n_skipped}
    writer = _JournalWriter(path, good_bytes)

    def on_done(entry: dict[str, Any]) -> None:
        writer.append(entry)
        done[entry["case_id"]] = entry
        counter["done"] += 1
        if progress is not None:
            progress(counter["done"], total, entry["case_id"], entry["status"])

    try:
        if todo:
            if scheduler is not None:
                _run_dask(func, todo, scheduler, on_done)
            else:
                n = _default_workers() if workers is None else int(workers)
                _run_local(func, todo, max(1, min(n, len(todo))), on_done)
    finally:
        writer.close()

    rows = [row for c in cases for row in done[c.case_id]["rows"]]
    statuses = [done[c.case_id].get("status", "ok") for c in cases]
    param_keys: list[str] = []
    for c in cases:
        param_keys.extend(k for k in c.params if k not in param_keys)
    return SweepResult(
        rows=rows,
        n_ok=statuses.count("ok"),
        n_failed=statuses.count("failed"),
        n_skipped=n_skipped,
        wall_time_s=time.perf_counter() - t0,
        journal_path=path,
        columns=_columns(rows, param_keys),
    )
