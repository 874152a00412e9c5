"""Progress reporting for long command-line runs (to standard error)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TextIO

__all__ = ["task"]


@contextmanager
def task(label: str, *, stream: TextIO | None = None, quiet: bool = False) -> Iterator[None]:
    """Print ``label …`` before a step and its wall time (s) after it.

    Parameters
    ----------
    label : str
        What the step does.
    stream : file-like, optional
        Where to print; default standard error.
    quiet : bool, default False
        Print nothing.
    """
    out = sys.stderr if stream is None else stream
    t0 = time.perf_counter()
    if not quiet:
        print(f"{label} …", end="", file=out, flush=True)
    try:
        yield
    except BaseException:
        if not quiet:
            print(" failed", file=out, flush=True)
        raise
    if not quiet:
        print(f" done ({time.perf_counter() - t0:.2f} s)", file=out, flush=True)
