"""Build generated C code with the system compiler (gcc/cc) into a shared library."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from piezo_opt.codegen.generator import (
    _FEEDFORWARD,
    _MEMORY,
    _UPDATE,
    DEFAULT_CFLAGS,
    LIBRARY,
    _manifest,
)

__all__ = [
    "build",
]


def _compiler(cc: str | None) -> str:
    for cand in (cc, os.environ.get("CC"), "gcc", "cc"):
        if cand and shutil.which(cand):
            return cand
    raise RuntimeError("no C compiler found (gcc/cc, or $CC)")


def build(
    out_dir: str | os.PathLike,
    *,
    cc: str | None = None,
    cflags: tuple[str, ...] | list[str] | None = None,
    use_make: bool = True,
) -> Path:
    """Compile generated code into ``librbf.so`` and ``main_example``.

    Code of a memory model also gives ``memory_example``, and ``librbf.so`` then holds
    ``memory_feedforward`` too.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Folder written by :func:`generate`.
    cc : str, optional
        C compiler (default ``$CC``, else gcc or cc).
    cflags : sequence of str, optional
        Compiler flags (default ``-O2 -Wall -Wextra``), passed to make as ``CFLAGS``.
    use_make : bool, default True
        Run the generated Makefile when ``make`` is present; otherwise call the compiler
        directly.

    Returns
    -------
    pathlib.Path
        The shared library.

    Raises
    ------
    RuntimeError
        If the build fails (the compiler's messages are in the text).
    """
    out = Path(out_dir)
    manifest = _manifest(out)
    compiler = _compiler(cc)
    flags = list(cflags if cflags is not None else DEFAULT_CFLAGS)
    if use_make and shutil.which("make"):
        cmds = [["make", "-C", str(out), f"CC={compiler}", f"CFLAGS={' '.join(flags)}"]]
    else:
        names = (_UPDATE, _FEEDFORWARD) + ((_MEMORY,) if manifest.get("memory") else ())
        src = [str(out / f"{n}.c") for n in names]
        examples = ["main_example"] + (["memory_example"] if manifest.get("memory") else [])
        cmds = [[compiler, *flags, "-fPIC", "-shared", "-o", str(out / LIBRARY), *src, "-lm"]]
        for exe in examples:
            cmds.append(
                [compiler, *flags, "-o", str(out / exe), str(out / f"{exe}.c"), *src, "-lm"]
            )
    for cmd in cmds:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=out)
        if proc.returncode != 0:
            raise RuntimeError(
                f"building the RBF code failed ({' '.join(cmd)}):\n{proc.stdout}{proc.stderr}"
            )
    return out / LIBRARY
