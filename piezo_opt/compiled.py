"""Compile CasADi step functions to C and run them over whole signals.

A simulation of N samples is a recursion ``x[k+1], out[k] = step(x[k], w[k], p)``. This
module turns a ``casadi.Function`` of that shape into a fast whole-run evaluator:

* with a C compiler, the step is generated as C and a loop over the whole record is
  appended to the same source (:func:`compile_record`): one call runs all N samples, the
  step inlined into the loop, the state double-buffered on the stack and the parameters
  copied once. The shared object (``-O3``) is cached on disk by the hash of its source and
  loaded with ``ctypes``;
* without a compiler (or if the build fails) the step is wrapped in ``Function.mapaccum``
  over a fixed *chunk* of samples and runs in CasADi's virtual machine, with a warning;
  data move through ``Function.buffer`` views of numpy arrays, avoiding the slow
  conversion of large ``DM`` matrices.

The C is built by :mod:`piezo_opt.toolchain`, the one toolchain of the package (also
that of :mod:`piezo_opt.codegen`): the compiler lookup, the flags (``-O3``, with CasADi's
``fmin``/``fmax`` helpers made inline comparisons with the C library's bits for every
input, signed zeros and NaN included; no ``-ffast-math`` and no ``-march``, so the objects
give the same numbers on every x86-64 machine) and the build into the cache folder, which
runs the compiler once per object even when several processes need it at the same time.

The cache folder is ``$PIEZO_OPT_CACHE_DIR`` if set, else ``~/.cache/piezo_opt``.

Loaded compiled objects are also kept for the life of the process (building one takes code
generation and hashing even when the shared object is on disk): :func:`memoize` is the one
process-wide cache, a dict per namespace (``'closed_loop'``, ``'training'``, ``'learning'``)
filled on first use. So is the pool of worker processes that independent fits and learning
sessions share (:func:`worker_pool`): its processes start once and keep what they loaded
from one task to the next.
"""

from __future__ import annotations

import ctypes
import math
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Hashable, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import casadi as ca
import numpy as np

from piezo_opt.toolchain import cached_shared_object, find_compiler, inline_minmax

__all__ = [
    "ChunkedMap",
    "ChunkedRunner",
    "RecordLoop",
    "StepEvaluator",
    "cache_dir",
    "compile_function",
    "compile_record",
    "generated_source",
    "idle_cpus",
    "memoize",
    "process_cache",
    "worker_count",
    "worker_pool",
]


def cache_dir() -> Path:
    """Return the folder that holds compiled shared objects.

    Returns
    -------
    pathlib.Path
        ``$PIEZO_OPT_CACHE_DIR`` if that variable is set, else ``~/.cache/piezo_opt``.

    """
    env = os.environ.get("PIEZO_OPT_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "piezo_opt"


_T = TypeVar("_T")


_PROCESS_CACHES: dict[str, dict[Hashable, Any]] = {}


def process_cache(namespace: str) -> dict[Hashable, Any]:
    """Return the process-wide cache dict of ``namespace`` (created empty on first use)."""
    return _PROCESS_CACHES.setdefault(namespace, {})


def memoize(namespace: str, key: Hashable, build: Callable[[], _T]) -> _T:
    """Return the object cached under ``key`` in ``namespace``, calling ``build()`` once.

    Parameters
    ----------
    namespace : str
        Cache of one module (keys of different namespaces never meet).
    key : hashable
        What the object depends on (sizes, bounds, a hash of the model structure).
    build : callable
        Builds the object when it is not cached yet.

    Returns
    -------
    object
        The cached object (the same one on every call with this key in this process).
    """
    cache = process_cache(namespace)
    if key not in cache:
        cache[key] = build()
    return cache[key]


def _cpu_times() -> tuple[float, float] | None:
    """(idle, total) CPU time of the machine so far (``/proc/stat``, clock ticks), or None."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 5:
        return None
    ticks = [float(v) for v in fields[1:9]]  # user … steal (guest time is inside user)
    return ticks[3] + (ticks[4] if len(ticks) > 4 else 0.0), sum(ticks)


def idle_cpus(interval_s: float = 0.2) -> int:
    """Return the CPUs this process may use that the other processes leave idle.

    Where ``/proc/stat`` exists (Linux): the idle share of the machine's CPU time over
    ``interval_s`` (s; this process sleeps meanwhile, so only the others count) times the
    CPUs of the process's affinity, rounded down after adding 0.25 (a core busy a quarter
    of the time still counts as free). Elsewhere ``usable − (load − 1)`` from the 1-minute
    load average, rounded down. At least 1 and at most the affinity count.
    """
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 1
    before = _cpu_times()
    if before is not None:
        time.sleep(interval_s)
        after = _cpu_times()
        if after is not None and after[1] > before[1]:
            share = (after[0] - before[0]) / (after[1] - before[1])
            return max(1, min(usable, math.floor(share * usable + 0.25)))
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return usable
    return max(1, min(usable, math.floor(usable - max(load - 1.0, 0.0) + 1e-9)))


def worker_count(workers: int | None, n_tasks: int) -> int:
    """Return the processes to run ``n_tasks`` independent tasks on.

    Parameters
    ----------
    workers : int or None
        Processes asked for (≥ 1); None takes :func:`idle_cpus` (measured now).
    n_tasks : int
        Tasks to run: never more processes than tasks.

    Raises
    ------
    ValueError
        If ``workers`` is neither a positive integer nor None.
    """
    if workers is None:
        workers = idle_cpus()
    if isinstance(workers, bool) or not (isinstance(workers, (int, np.integer)) and workers >= 1):
        raise ValueError(f"workers must be a positive integer or None, got {workers!r}")
    return int(max(1, min(workers, n_tasks)))


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """Return the process-wide pool of ``workers`` spawned processes.

    Started on first use and kept for the life of the process (its processes keep their
    imports and loaded compiled objects between tasks; they exit with the process); one pool
    per worker count. Its processes inherit the cache folder (:func:`cache_dir`) and
    ``sys.path`` of the moment it starts: when either has changed since, or a process of
    the pool died, the pool is replaced. ``spawn`` start: safe with CasADi and threaded
    libraries.

    Parameters
    ----------
    workers : int
        Processes of the pool (≥ 2; one worker is this process).
    """
    if not (isinstance(workers, (int, np.integer)) and workers >= 2):
        raise ValueError(f"a worker pool needs at least 2 processes, got {workers!r}")
    cache = process_cache("pools")
    started_with = (str(cache_dir()), tuple(sys.path))
    entry = cache.get(int(workers))
    if entry is not None and (entry[1] != started_with or getattr(entry[0], "_broken", False)):
        entry[0].shutdown(wait=False, cancel_futures=True)
        entry = None
    if entry is None:
        pool = ProcessPoolExecutor(
            max_workers=int(workers), mp_context=multiprocessing.get_context("spawn")
        )
        entry = cache[int(workers)] = (pool, started_with)
    return entry[0]


def run_tasks(
    fn: Callable[..., Any],
    tasks: Mapping[Any, tuple[Any, ...]],
    workers: int,
    done: Callable[[Any, Any], None] | None = None,
) -> dict[Any, Any]:
    """Run ``fn(*args)`` for every ``key: args`` of ``tasks``; return the results by key.

    With ``workers`` = 1 the calls run here, in the order of ``tasks``; with more they are
    submitted in that order to :func:`worker_pool` (``fn`` and the arguments are pickled
    to it), and a call that cannot run there (an object a spawned process cannot unpickle,
    a broken pool) or fails there is run here, as one worker would. ``done(key, result)``
    after each call, as they finish.
    """
    results: dict[Any, Any] = {}
    if workers == 1:
        for key, args in tasks.items():
            results[key] = fn(*args)
            if done is not None:
                done(key, results[key])
        return results
    pool = worker_pool(workers)
    futures = {pool.submit(fn, *args): key for key, args in tasks.items()}
    try:
        for fut in as_completed(futures):
            key = futures[fut]
            try:
                results[key] = fut.result()
            except Exception:
                results[key] = fn(*tasks[key])
            if done is not None:
                done(key, results[key])
    finally:
        for fut in futures:
            fut.cancel()
    return results


def generated_source(fun: ca.Function) -> bytes:
    """Return the C source CasADi generates for ``fun``, ``fmin``/``fmax`` made inline.

    Parameters
    ----------
    fun : casadi.Function
        Function to generate (SX functions give the leanest code).

    Returns
    -------
    bytes
        The source of one translation unit exporting ``fun.name()`` with CasADi's calling
        convention.
    """
    name = fun.name()
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(fun)
        gen.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_bytes()
    return inline_minmax(source.decode(), strict=False).encode()


def _shared_object(name: str, source: bytes) -> Path | None:
    """Return the cached shared object of ``source``, building it first if needed.

    None when there is no C compiler or the build fails (a ``RuntimeWarning`` says why).
    """
    cc = find_compiler()
    if cc is None:
        warnings.warn(
            "no C compiler found (gcc/cc, or $CC): running the CasADi virtual machine, "
            "which is several times slower",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    try:
        return cached_shared_object(cc, name, source, cache_dir())
    except (OSError, subprocess.CalledProcessError) as exc:
        warnings.warn(
            f"compiling {name!r} failed ({exc}); running the CasADi virtual machine",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def compile_function(fun: ca.Function, *, use_compiler: bool = True) -> ca.Function:
    """Compile a CasADi function to a shared object and load it back.

    Parameters
    ----------
    fun : casadi.Function
        Function to compile (SX functions give the leanest code).
    use_compiler : bool, default True
        If False, skip compilation and return ``fun`` itself (the virtual machine).

    Returns
    -------
    casadi.Function
        An ``external`` function with the same name, inputs and outputs, or ``fun`` when no
        C compiler is available or the build fails (a ``RuntimeWarning`` says why).

    """
    if not use_compiler:
        return fun
    so_path = _shared_object(fun.name(), generated_source(fun))
    return fun if so_path is None else ca.external(fun.name(), str(so_path))


_RECORD_LOOP = """
/* Whole-record driver: x[k+1], out[k] = {name}(x[k], w[k], p) for k = 0 .. n-1. */
CASADI_SYMBOL_EXPORT int {name}_record(const casadi_real* x0, const casadi_real* w,
    const casadi_real* p, casadi_int n, casadi_real* out, casadi_real* x_final,
    casadi_int* iw, casadi_real* wk) {{
  casadi_real xa[{nx}], xb[{nx}], pl[{np}];
  casadi_real *xc = xa, *xn = xb, *t;
  const casadi_real* arg[{sz_arg}];
  casadi_real* res[{sz_res}];
  casadi_int i, k;
  for (i = 0; i < {np_used}; ++i) pl[i] = p[i];
  for (i = 0; i < {nx}; ++i) xa[i] = x0[i];
  for (k = 0; k < n; ++k) {{
    arg[0] = xc;
    arg[1] = w + k * {nw};
    arg[2] = pl;
    res[0] = xn;
    res[1] = out + k * {nout};
    if ({name}(arg, res, iw, wk, 0)) return 1;
    t = xc;
    xc = xn;
    xn = t;
  }}
  for (i = 0; i < {nx}; ++i) x_final[i] = xc[i];
  return 0;
}}
"""


class RecordLoop:
    """A compiled loop that runs a step ``(x, w, p) -> (x_next, out)`` over a whole record.

    Built by :func:`compile_record`; one call runs every sample in C.

    Parameters
    ----------
    so_path : pathlib.Path
        Shared object holding ``<name>_record``.
    name : str
        Name of the step function.
    sizes : tuple of int
        ``(nx, nw, np, nout)`` of the step.
    work : tuple of int
        ``(sz_iw, sz_w)``: integer and real work entries of the step.
    """

    def __init__(
        self, so_path: Path, name: str, sizes: tuple[int, int, int, int], work: tuple[int, int]
    ) -> None:
        self.so_path = so_path
        self.nx, self.nw, self.np_, self.nout = sizes
        self._lib = ctypes.CDLL(str(so_path))
        fn = getattr(self._lib, f"{name}_record")
        dbl = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
        ints = np.ctypeslib.ndpointer(dtype=np.int64, flags="C_CONTIGUOUS")
        fn.argtypes = [dbl, dbl, dbl, ctypes.c_longlong, dbl, dbl, ints, dbl]
        fn.restype = ctypes.c_int
        self._fn = fn
        # the step's work arrays live here, not on the C stack (MX steps can need many)
        self._iw = np.zeros(max(work[0], 1), dtype=np.int64)
        self._wk = np.zeros(max(work[1], 1))

    def __call__(
        self, x0: np.ndarray, w: np.ndarray, p: np.ndarray, out: np.ndarray, x_final: np.ndarray
    ) -> None:
        """Run the loop: ``w`` (N, nw) and ``out`` (N, nout) C-contiguous float64, in place."""
        if self._fn(x0, w, p, w.shape[0], out, x_final, self._iw, self._wk) != 0:
            raise RuntimeError("the compiled record loop reported an evaluation error")


def compile_record(step: ca.Function) -> RecordLoop | None:
    """Compile ``step`` with a C loop over a whole record appended to its source.

    Parameters
    ----------
    step : casadi.Function
        Step ``(x[nx], w[nw], p[np]) -> (x_next[nx], out[nout])``.

    Returns
    -------
    RecordLoop or None
        The loaded loop, or None without a C compiler or when the build fails (a
        ``RuntimeWarning`` says why).
    """
    name = step.name()
    sizes = (step.size1_in(0), step.size1_in(1), step.size1_in(2), step.size1_out(1))
    nx, nw, np_, nout = sizes
    loop = _RECORD_LOOP.format(
        name=name,
        nx=max(nx, 1),
        nw=nw,
        np=max(np_, 1),
        np_used=np_,
        nout=nout,
        sz_arg=max(step.sz_arg(), 3),
        sz_res=max(step.sz_res(), 2),
    )
    so_path = _shared_object(f"{name}_record", generated_source(step) + loop.encode())
    work = (step.sz_iw(), step.sz_w())
    return None if so_path is None else RecordLoop(so_path, name, sizes, work)


@dataclass
class _Buffers:
    """Numpy arrays bound to a CasADi function buffer."""

    args: list[np.ndarray]
    res: list[np.ndarray]
    evaluate: object


def _bind(fun: ca.Function, args: list[np.ndarray], res: list[np.ndarray]) -> _Buffers:
    """Bind numpy arrays (contiguous float64) to the inputs and outputs of ``fun``."""
    buf, evaluate = fun.buffer()
    for i, arr in enumerate(args):
        buf.set_arg(i, memoryview(arr))
    for i, arr in enumerate(res):
        buf.set_res(i, memoryview(arr))
    # Keep ``buf`` alive together with the evaluator and the arrays it points to.
    return _Buffers(args=[*args, buf], res=res, evaluate=evaluate)


class StepEvaluator:
    """Evaluate a one-sample step ``(x, w, p) -> (x_next, out)`` with little overhead.

    Parameters
    ----------
    step : casadi.Function
        Step function with inputs ``x`` (nx), ``w`` (nw), ``p`` (np) and outputs
        ``x_next`` (nx), ``out`` (nout).
    use_compiler : bool, default True
        Compile the step to C when a compiler is present.

    """

    def __init__(self, step: ca.Function, *, use_compiler: bool = True) -> None:
        fun = compile_function(step, use_compiler=use_compiler)
        self.x = np.zeros(step.size1_in(0))
        self.w = np.zeros(step.size1_in(1))
        self.p = np.zeros(step.size1_in(2))
        self.x_next = np.zeros(step.size1_out(0))
        self.out = np.zeros(step.size1_out(1))
        self._bufs = _bind(fun, [self.x, self.w, self.p], [self.x_next, self.out])

    def __call__(self) -> None:
        """Evaluate with the current contents of ``x``, ``w``, ``p`` in place."""
        self._bufs.evaluate()


class ChunkedRunner:
    """Run a step function over a whole signal: a compiled record loop, else ``mapaccum``.

    With a C compiler the whole record runs in one call of a :class:`RecordLoop`; without
    one (or with ``use_compiler=False``) the step is wrapped in ``Function.mapaccum`` over
    ``chunk`` samples and evaluated chunk by chunk in CasADi's virtual machine. Both give
    the same numbers.

    Parameters
    ----------
    step : casadi.Function
        Step function ``(x[nx], w[nw], p[np]) -> (x_next[nx], out[nout])``.
    chunk : int, default 1000
        Samples per ``mapaccum`` call of the virtual-machine path.
    use_compiler : bool, default True
        Compile to C when a compiler is present (else the CasADi virtual machine).

    """

    def __init__(self, step: ca.Function, *, chunk: int = 1000, use_compiler: bool = True):
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1 sample, got {chunk}")
        self.chunk = int(chunk)
        self.nx = step.size1_in(0)
        self.nw = step.size1_in(1)
        self.np_ = step.size1_in(2)
        self.nout = step.size1_out(1)
        self.record = compile_record(step) if use_compiler else None
        self.is_compiled = self.record is not None
        if self.record is None:
            acc = step.mapaccum(f"{step.name()}_x{self.chunk}", self.chunk)
            self._x0 = np.zeros(self.nx)
            self._w = np.zeros((self.chunk, self.nw))
            self._p = np.zeros((self.chunk, self.np_))
            self._xs = np.zeros((self.chunk, self.nx))
            self._out = np.zeros((self.chunk, self.nout))
            self._bufs = _bind(acc, [self._x0, self._w, self._p], [self._xs, self._out])

    def run(self, x0: np.ndarray, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run the recursion over all rows of ``w``.

        Parameters
        ----------
        x0 : numpy.ndarray, shape (nx,)
            Initial state.
        w : numpy.ndarray, shape (N, nw)
            Per-sample inputs, one row per sample.
        p : numpy.ndarray, shape (np,)
            Parameters, constant over the run.

        Returns
        -------
        out : numpy.ndarray, shape (N, nout)
            Per-sample outputs.
        x_final : numpy.ndarray, shape (nx,)
            State after the last sample.

        """
        w = np.ascontiguousarray(w, dtype=float)
        n = w.shape[0]
        if w.ndim != 2 or w.shape[1] != self.nw:
            raise ValueError(f"w must have shape (N, {self.nw}), got {w.shape}")
        x0 = np.ascontiguousarray(x0, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        if x0.shape != (self.nx,) or p.shape != (self.np_,):
            raise ValueError(
                f"x0 and p must have shapes ({self.nx},) and ({self.np_},), "
                f"got {x0.shape} and {p.shape}"
            )
        out = np.empty((n, self.nout))
        if self.record is not None:
            x_final = np.empty(self.nx)
            self.record(x0, w, p, out, x_final)
            return out, x_final
        self._x0[:] = x0
        self._p[:] = p[None, :]
        x_final = self._x0.copy()
        for start in range(0, n, self.chunk):
            stop = min(start + self.chunk, n)
            m = stop - start
            self._w[:m] = w[start:stop]
            if m < self.chunk:
                self._w[m:] = w[stop - 1]
            self._bufs.evaluate()
            out[start:stop] = self._out[:m]
            x_final = self._xs[m - 1].copy()
            self._x0[:] = x_final
        return out, x_final


class ChunkedMap:
    """Evaluate a per-sample function ``f(theta, x_k) -> out_k`` over many samples.

    ``theta`` is shared by all samples; ``x_k`` is one row of a data matrix. The function is
    mapped over a fixed chunk of samples (``Function.map`` with ``theta`` not repeated),
    compiled like :class:`ChunkedRunner`, and evaluated chunk by chunk into numpy arrays.

    Parameters
    ----------
    fun : casadi.Function
        ``f(theta[nt], x[nx]) -> out[nout]``.
    chunk : int, default 2000
        Samples per compiled call.
    use_compiler : bool, default True
        Compile to C when a compiler is present.
    reduce : bool, default False
        Sum the outputs over the samples instead of returning one row per sample (padding
        rows of the last chunk are zero-weighted: the caller's function must return zero for
        an all-zero ``x`` row).
    """

    def __init__(
        self,
        fun: ca.Function,
        *,
        chunk: int = 2000,
        use_compiler: bool = True,
        reduce: bool = False,
    ):
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1 sample, got {chunk}")
        self.chunk = int(chunk)
        self.reduce = reduce
        self.nt = fun.size1_in(0)
        self.nx = fun.size1_in(1)
        self.nout = fun.size1_out(0)
        name = f"{fun.name()}_{'sum' if reduce else 'map'}{self.chunk}"
        mapped = fun.map(name, "serial", self.chunk, [0], [0] if reduce else [])
        self.compiled = compile_function(mapped, use_compiler=use_compiler)
        self._theta = np.zeros(self.nt)
        self._x = np.zeros((self.chunk, self.nx))
        self._out = np.zeros((1, self.nout) if reduce else (self.chunk, self.nout))
        self._bufs = _bind(self.compiled, [self._theta, self._x], [self._out])

    def __call__(self, theta: np.ndarray, x: np.ndarray, out: np.ndarray | None = None):
        """Evaluate for every row of ``x`` (N, nx).

        Returns an (N, nout) array, or the (nout,) sum over rows when ``reduce`` is set.
        """
        n = x.shape[0]
        if self.reduce:
            total = np.zeros(self.nout)
        elif out is None:
            out = np.empty((n, self.nout))
        self._theta[:] = theta
        for start in range(0, n, self.chunk):
            stop = min(start + self.chunk, n)
            m = stop - start
            self._x[:m] = x[start:stop]
            if m < self.chunk:
                self._x[m:] = 0.0 if self.reduce else x[stop - 1]
            self._bufs.evaluate()
            if self.reduce:
                total += self._out[0]
            else:
                out[start:stop] = self._out[:m]
        return total if self.reduce else out
