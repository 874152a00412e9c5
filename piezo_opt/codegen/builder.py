"""Build generated C code with the system compiler (gcc/cc) into a shared library.

The compiler lookup and the flags are those of :mod:`piezo_opt.toolchain`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from piezo_opt.codegen.generator import LIBRARY, code_functions, read_manifest
from piezo_opt.toolchain import CODEGEN_CFLAGS, SHARED_FLAGS, find_compiler

__all__ = [
    "build",
]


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
    manifest = read_manifest(out)
    compiler = find_compiler(cc)
    if compiler is None:
        raise RuntimeError("no C compiler found (gcc/cc, or $CC)")
    flags = list(cflags if cflags is not None else CODEGEN_CFLAGS)
    if use_make and shutil.which("make"):
        cmds = [["make", "-C", str(out), f"CC={compiler}", f"CFLAGS={' '.join(flags)}"]]
    else:
        src = [str(out / f"{n}.c") for n in code_functions(manifest)]
        examples = ["main_example"] + (["memory_example"] if manifest.get("memory") else [])
        cmds = [[compiler, *flags, *SHARED_FLAGS, "-o", str(out / LIBRARY), *src, "-lm"]]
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
