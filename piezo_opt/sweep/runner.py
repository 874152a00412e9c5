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
  params): every case runs with one OpenBLAS thread (:func:`piezo_opt.blas.single_threaded_blas`),
  because the thread count changes the last bits of BLAS/LAPACK results and differs between
  executors (a dask nanny starts its workers with ``OPENBLAS_NUM_THREADS=1``, a spawned
  local process with one thread per core).
* **Failures.** A case whose function raises gives one row with ``status="failed"`` and
  ``error="ExcType: message"``; the sweep goes on. A local worker process that dies
  (killed by a signal, a crash in compiled code) costs at most its case: the cases that
  were in the broken pool run again, each alone, and the one whose worker dies again is
  recorded as failed (``error="WorkerDied: ..."``); on dask a case that kills every worker
  it is given to is recorded as failed (``KilledWorker``).
* **Journal.** Every finished case (ok or failed) is appended to a JSON-lines journal as
  soon as it finishes (written, flushed and ``fsync``-ed), so a crashed or interrupted sweep
  loses at most the cases that were running. ``resume=True`` reads the journal back, checks
  that it was written by the same configuration, skips the cases it holds and runs the
  rest. Failed cases are *not* run again on resume (they are deterministic failures as far
  as the sweep can tell); ``retry_failed=True`` runs them again.

The journal is :mod:`piezo_opt.sweep.journal`, the table :mod:`piezo_opt.sweep.results`.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import numbers
import os
import pickle
import sys
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, TextIO

from piezo_opt.blas import single_threaded_blas
from piezo_opt.sweep.journal import (
    RESERVED_COLUMNS,
    Case,
    JournalWriter,
    open_journal,
    plain_json,
)
from piezo_opt.sweep.results import SweepResult, columns_of

__all__ = ["ProgressBar", "run_sweep"]


ProgressCallback = Callable[[int, int, str, str], None]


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
        clash = [k for k in RESERVED_COLUMNS if k in row]
        if clash:
            raise ValueError(f"row {i} returned by func uses the reserved key(s) {clash}")
        plain = {}
        for k, v in row.items():
            if not isinstance(k, str):
                raise TypeError(f"row {i} returned by func has a non-string key {k!r}")
            plain[k] = plain_json(v, f"row {i}[{k!r}]", scalar_only=True)
        out.append({"case_id": case.case_id, "status": "ok", "error": "", **case.params, **plain})
    return out


def _run_case(func: Callable[[Case], list[dict[str, Any]]], case: Case) -> dict[str, Any]:
    """Run ``func(case)`` where the sweep runs it; return the journal entry of the case.

    ``func`` runs with one OpenBLAS thread, whatever the process was started with, so that
    a case gives the same bits on every executor. Any exception of ``func`` (or a malformed
    return value) becomes a failed case.
    """
    try:
        with single_threaded_blas():
            rows = func(case)
        rows = _case_rows(case, rows)
    except Exception as exc:
        return {
            "case_id": case.case_id,
            "status": "failed",
            "params": case.params,
            "rows": [_error_row(case, f"{type(exc).__name__}: {exc}")],
            "traceback": traceback.format_exc(),
        }
    return {"case_id": case.case_id, "status": "ok", "params": case.params, "rows": rows}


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
    """Run the cases in this process (``workers == 1``) or in a pool of spawned processes.

    A pool's workers receive ``func`` once, when they start (:func:`_init_worker`), and
    then only the cases; each worker keeps one case queued behind the running one, so it
    starts the next case without waiting for this process to journal the last.

    When a worker process dies (a signal, a crash in compiled code) the pool breaks: the
    cases that were in it are run again one at a time, each alone in a new one-process
    pool, so that only the case that kills its worker again is recorded as failed; then a
    new pool takes the remaining cases.
    """
    if workers == 1:
        for case in todo:
            on_done(_run_case(func, case))
        return
    order = {case.case_id: i for i, case in enumerate(todo)}
    queue = deque(todo)
    func_bytes = pickle.dumps(func)
    while queue:
        for case in _run_pool(func_bytes, queue, workers, on_done, order):
            _run_alone(func_bytes, case, on_done)


#: The sweep function of this worker process: its pickle (set when the worker starts) and,
#: after the first case, the function itself.
_WORKER: dict[str, Any] = {}


def _init_worker(func_bytes: bytes) -> None:
    """Keep the pickled sweep function in this worker process (sent once per worker)."""
    _WORKER.clear()
    _WORKER["func_bytes"] = func_bytes


def _run_worker_case(case: Case) -> _Entry:
    """Run one case in a pool worker with the function it was started with.

    The function is unpickled on the first case, so a module that cannot be imported in
    the worker raises here, in the case's future, and is reported as such.
    """
    func = _WORKER.get("func")
    if func is None:
        func = _WORKER["func"] = pickle.loads(_WORKER["func_bytes"])
    return _run_case(func, case)


def _new_pool(func_bytes: bytes, workers: int) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(func_bytes,),
    )


def _run_pool(
    func_bytes: bytes,
    queue: deque[Case],
    workers: int,
    on_done: _OnDone,
    order: dict[str, int],
) -> list[Case]:
    """Run queued cases in a pool, two per worker in flight; return those lost if it breaks."""
    pool = _new_pool(func_bytes, workers)
    pending: dict[Any, Case] = {}
    lost: list[Case] = []
    try:
        while (queue or pending) and not lost:
            broken = _submit(pool, queue, pending, 2 * workers)
            if broken and not pending:
                raise RuntimeError("the process pool broke before any case ran in it")
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            if broken or any(isinstance(f.exception(), BrokenProcessPool) for f in finished):
                finished, _ = wait(pending)  # the others fail or finish at once
            for fut in sorted(finished, key=lambda f: order[pending[f].case_id]):
                case = pending.pop(fut)
                try:
                    entry = fut.result()
                except BrokenProcessPool:
                    lost.append(case)
                    continue
                except Exception as exc:
                    raise _not_run(case, exc, "a worker process") from exc
                on_done(entry)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return lost


def _submit(
    pool: ProcessPoolExecutor,
    queue: deque[Case],
    pending: dict[Any, Case],
    depth: int,
) -> bool:
    """Submit queued cases until ``depth`` are in flight; return True if the pool broke.

    The pool can break between two submissions (a worker died after the last wait): the
    case that could not be submitted goes back to the front of the queue.
    """
    while queue and len(pending) < depth:
        case = queue.popleft()
        try:
            pending[pool.submit(_run_worker_case, case)] = case
        except BrokenProcessPool:
            queue.appendleft(case)
            return True
    return False


def _run_alone(func_bytes: bytes, case: Case, on_done: _OnDone) -> None:
    """Run one case alone in a new one-process pool; a dead worker fails the case."""
    pool = _new_pool(func_bytes, 1)
    try:
        entry = pool.submit(_run_worker_case, case).result()
    except BrokenProcessPool:
        entry = _failed_entry(
            case,
            "WorkerDied: the worker process running this case died (killed by a signal or "
            "a crash in compiled code), twice: in the pool and when run alone",
        )
    except Exception as exc:
        pool.shutdown(wait=False, cancel_futures=True)
        raise _not_run(case, exc, "a worker process") from exc
    pool.shutdown(wait=True)
    on_done(entry)


def _failed_entry(case: Case, error: str) -> _Entry:
    """Journal entry of a case that failed outside ``func`` (no traceback)."""
    return {
        "case_id": case.case_id,
        "status": "failed",
        "params": case.params,
        "rows": [_error_row(case, error)],
    }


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
                entry = _failed_entry(case, f"{type(exc).__name__}: {exc}")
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
        If a case cannot be started where it should run (e.g. its module is not
        importable there) or another sweep is writing the journal. The journal keeps the
        finished cases.

    Warns
    -----
    UserWarning
        On resume, when the journal's last line is damaged (a crash while writing it): it is
        cut off and its case runs again.
    """
    t0 = time.perf_counter()
    cases, config = _checked_arguments(func, cases, workers, scheduler, config)
    path = Path(journal_path)
    done, good_bytes = open_journal(path, cases, config, resume=resume, retry_failed=retry_failed)
    todo = [c for c in cases if c.case_id not in done]
    recorder = _Recorder(JournalWriter(path, good_bytes), done, len(cases), progress)
    try:
        if todo:
            _execute(func, todo, workers, scheduler, recorder)
    finally:
        recorder.writer.close()
    return _result(cases, done, len(cases) - len(todo), time.perf_counter() - t0, path)


def _checked_arguments(
    func: _Func, cases: Iterable[Case], workers: int | None, scheduler: Any, config: Any
) -> tuple[list[Case], Any]:
    """Check the arguments of :func:`run_sweep`; return the cases and the canonical config."""
    _check_picklable(func)
    cases = _check_cases(cases)
    if scheduler is not None and workers is not None:
        raise ValueError("give either workers (local processes) or scheduler (dask), not both")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, numbers.Integral) or workers < 1
    ):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    try:
        config = _json_canonical(plain_json(config, "config", scalar_only=False))
    except TypeError as exc:
        raise TypeError(f"config must be JSON data: {exc}") from None
    return cases, config


def _json_canonical(value: Any) -> Any:
    """Return ``value`` as it reads back from JSON (tuples become lists, …)."""
    return json.loads(json.dumps(value))


class _Recorder:
    """Journal each finished case, keep its entry and report progress."""

    def __init__(
        self,
        writer: JournalWriter,
        done: dict[str, _Entry],
        total: int,
        progress: ProgressCallback | None,
    ) -> None:
        self.writer, self.done, self.total, self.progress = writer, done, total, progress

    def __call__(self, entry: _Entry) -> None:
        self.writer.append(entry)
        self.done[entry["case_id"]] = entry
        if self.progress is not None:
            self.progress(len(self.done), self.total, entry["case_id"], entry["status"])


def _execute(
    func: _Func, todo: list[Case], workers: int | None, scheduler: Any, on_done: _OnDone
) -> None:
    """Run the cases still to do where the sweep runs them (dask, a local pool or here)."""
    if scheduler is not None:
        _run_dask(func, todo, scheduler, on_done)
    else:
        n = _default_workers() if workers is None else int(workers)
        _run_local(func, todo, max(1, min(n, len(todo))), on_done)


def _result(
    cases: list[Case], done: dict[str, _Entry], n_skipped: int, wall_time_s: float, path: Path
) -> SweepResult:
    """Assemble the table of the sweep from the journal entries, in case order."""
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
        wall_time_s=wall_time_s,
        journal_path=path,
        columns=columns_of(rows, param_keys),
    )
