"""The one C toolchain: compiler lookup, flags, inline ``fmin``/``fmax``, cached builds.

Both ways C is built go through here: the in-process shared objects of
:mod:`piezo_opt.compiled` (CasADi functions and record loops, loaded with ``ctypes`` or
``casadi.external``) and the generated controller code of :mod:`piezo_opt.codegen`
(``codegen.build``).

* :func:`find_compiler` is the one lookup: an explicit command, else ``$CC``, else
  ``gcc``, else ``cc``.
* :data:`OBJECT_CFLAGS` are the flags of the in-process objects (``-O3``,
  ``-fno-semantic-interposition`` so that CasADi's helpers inline, ``-fno-math-errno``
  so that ``sqrt`` inlines; no ``-ffast-math``, no ``-march``: the same bits on every
  x86-64 machine); :data:`CODEGEN_CFLAGS` the default flags of the generated code (its
  Makefile's ``CFLAGS``), plus :data:`SHARED_FLAGS` for its shared library.
* :func:`inline_minmax` is the one rewrite of CasADi's ``casadi_fmin``/``casadi_fmax``
  helpers: an inline compare-and-select with the C99 semantics of ``fmin``/``fmax``
  (a NaN operand returns the other operand, two NaN give NaN, equal values, signed
  zeros included, return the first), the bits the C library and CasADi's virtual machine
  give for every pair of operands. The update law's NaN guards test the values before
  they are clipped (:mod:`piezo_opt.learning.law`), so none relies on a clip passing a
  NaN on, and compiled code gives the CasADi function's numbers for every input.
* :func:`cached_shared_object` builds a source into a cache folder once: the file is
  named by a hash of the source, compiler and flags, written atomically (temporary file,
  then rename), and built under an exclusive file lock, so that processes that need the
  same object at the same time run the compiler once; the others wait, then load it.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

try:  # POSIX; elsewhere two processes may both build an object (the rename stays atomic)
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "CODEGEN_CFLAGS",
    "OBJECT_CFLAGS",
    "SHARED_FLAGS",
    "build_shared_object",
    "cached_shared_object",
    "find_compiler",
    "inline_minmax",
    "object_path",
]


#: Flags of the in-process shared objects (:mod:`piezo_opt.compiled`); part of the cache key.
OBJECT_CFLAGS = ("-O3", "-fPIC", "-shared", "-fno-semantic-interposition", "-fno-math-errno")

#: Default flags of the generated controller code (``codegen.build`` and its Makefile).
CODEGEN_CFLAGS = ("-O2", "-Wall", "-Wextra")

#: Flags that make a shared library of position-independent code.
SHARED_FLAGS = ("-fPIC", "-shared")


#: CasADi's helper bodies that call the C library, and their inline C99 equivalents: a
#: NaN argument returns the other one, two NaN give NaN, equal values return ``x``.
_INLINE_MINMAX = (
    ("fmax", "return fmax(x, y);", "return (x >= y || y != y) ? x : y;"),
    ("fmin", "return fmin(x, y);", "return (x <= y || y != y) ? x : y;"),
)


def find_compiler(cc: str | None = None) -> str | None:
    """Return the C compiler command, or None when there is none.

    Parameters
    ----------
    cc : str, optional
        Compiler asked for; taken if it is on the ``PATH``, else the lookup goes on with
        ``$CC``, ``gcc`` and ``cc``.

    Returns
    -------
    str or None
        The first of ``cc``, ``$CC``, ``gcc``, ``cc`` found on the ``PATH``.
    """
    for cand in (cc, os.environ.get("CC"), "gcc", "cc"):
        if cand and shutil.which(cand):
            return cand
    return None


def inline_minmax(source: str, *, strict: bool = True) -> str:
    """Replace the libm calls of CasADi's ``casadi_fmin``/``casadi_fmax`` by comparisons.

    The comparisons give the C99 ``fmin``/``fmax`` bits for every pair of operands
    (signed zeros, infinities and NaN included) and compile inline without
    ``-ffast-math``.

    Parameters
    ----------
    source : str
        C source written by ``casadi.CodeGenerator``.
    strict : bool, default True
        Raise when a helper is defined without the expected libm body (an unexpected
        CasADi version); otherwise leave such a helper as it is (it still calls libm,
        with the same results).

    Returns
    -------
    str
        The source with the helper bodies replaced (unchanged if it has no helpers).

    Raises
    ------
    RuntimeError
        With ``strict``, for a helper whose body is not the expected one.
    """
    for name, body, inline in _INLINE_MINMAX:
        if strict and f"casadi_{name}(casadi_real x, casadi_real y)" in source:
            if body not in source:
                raise RuntimeError(f"unexpected CasADi output: no '{body}' in casadi_{name}")
        source = source.replace(body, inline)
    return source


def build_shared_object(cc: str, name: str, source: bytes, so_path: Path) -> None:
    """Compile C ``source`` with :data:`OBJECT_CFLAGS` into ``so_path`` atomically.

    The object is built in a temporary folder beside ``so_path`` and renamed into place,
    so that a reader never sees a partial file.

    Raises
    ------
    OSError or subprocess.CalledProcessError
        If the folder cannot be written or the compiler fails.
    """
    so_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=so_path.parent) as tmp:
        c_file = Path(tmp, f"{name}.c")
        c_file.write_bytes(source)
        out = Path(tmp, so_path.name)
        subprocess.run(
            [cc, *OBJECT_CFLAGS, str(c_file), "-o", str(out), "-lm"],
            check=True,
            capture_output=True,
        )
        os.replace(out, so_path)


def object_path(folder: Path, cc: str, name: str, source: bytes) -> Path:
    """Return where :func:`cached_shared_object` keeps the object of ``source``.

    ``folder/<name>_<hash>.so``, the hash (16 hex digits of SHA-256) over the source, the
    compiler command and :data:`OBJECT_CFLAGS`.
    """
    digest = hashlib.sha256(source + " ".join((cc, *OBJECT_CFLAGS)).encode()).hexdigest()[:16]
    return folder / f"{name}_{digest}.so"


@contextlib.contextmanager
def _exclusive(lock_path: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``lock_path`` (created if missing) across processes."""
    if fcntl is None:  # pragma: no cover - Windows
        yield
        return
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def cached_shared_object(cc: str, name: str, source: bytes, folder: Path) -> Path:
    """Return the shared object of ``source`` in ``folder``, compiling it only if missing.

    A process that finds the object missing takes an exclusive lock on
    ``<object>.lock``, looks again and builds only if it is still missing; a process
    that needs the same object meanwhile waits on the lock and then loads the object the
    first one built. The compiler runs once per object and folder.

    Parameters
    ----------
    cc : str
        Compiler command (:func:`find_compiler`).
    name : str
        Stem of the file name (the hash is appended).
    source : bytes
        One C translation unit.
    folder : pathlib.Path
        Cache folder (created if missing).

    Returns
    -------
    pathlib.Path
        The object, complete (renamed into place once built).

    Raises
    ------
    OSError or subprocess.CalledProcessError
        If the folder cannot be written or the compiler fails.
    """
    so_path = object_path(folder, cc, name, source)
    if so_path.exists():
        return so_path
    with _exclusive(so_path.with_name(so_path.name + ".lock")):
        if not so_path.exists():
            build_shared_object(cc, name, source, so_path)
    return so_path
