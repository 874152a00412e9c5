"""OpenBLAS thread count of this process: run a block of numerical work single-threaded.

numpy, scipy and CasADi (MUMPS) each load their own OpenBLAS. Its thread count changes the
summation order inside BLAS/LAPACK calls (``@``, SVD, ``lstsq``, ``eigvals``), so the same
computation can differ in the last bit between a process with two BLAS threads and one with
one (a dask worker started by its nanny gets ``OPENBLAS_NUM_THREADS=1``, a spawned local
process the default, one thread per core). :func:`single_threaded_blas` pins one thread
for a block and restores the previous counts; the sweep runs every case under it
(docs/design.md §2).
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Callable, Iterator
from pathlib import Path

import casadi as ca

__all__ = ["openblas_libraries", "single_threaded_blas"]


_BLAS_THREAD_SYMBOLS = (
    ("openblas_get_num_threads", "openblas_set_num_threads"),
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
)


def openblas_libraries() -> list[tuple[Callable[[], int], Callable[[int], None]]]:
    """Return the (get, set) thread-count functions of every OpenBLAS in the process.

    Finds CasADi's OpenBLAS and every OpenBLAS mapped into the process (Linux
    ``/proc/self/maps``); elsewhere only CasADi's, or none.

    Returns
    -------
    list of (callable, callable)
        ``get() -> int`` and ``set(n)`` of each library, in path order.
    """
    paths = {str(p) for p in Path(ca.__file__).parent.glob("libcasadi-tp-openblas.so*")}
    try:
        with open("/proc/self/maps") as fh:
            paths |= {line.split()[-1] for line in fh if "openblas" in line.lower()}
    except OSError:
        pass
    libs = []
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in _BLAS_THREAD_SYMBOLS:
            if hasattr(lib, get_name) and hasattr(lib, set_name):
                libs.append((getattr(lib, get_name), getattr(lib, set_name)))
                break
    return libs


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block with one OpenBLAS thread (numpy, scipy and CasADi's MUMPS), then restore.

    The results of the block then do not depend on the thread count the process started
    with. The matrices of this package are small (a KKT system of a few hundred rows, J of
    6J columns): a second BLAS thread buys nothing, and on 2 cores its busy-waiting doubled
    a fit's CPU time.
    """
    libs = openblas_libraries()
    saved = [get() for get, _ in libs]
    for _, set_threads in libs:
        set_threads(1)
    try:
        yield
    finally:
        for (_, set_threads), n in zip(libs, saved, strict=True):
            set_threads(int(n))
