"""Progress reporting for long command-line runs (to standard error)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TextIO

__all__ = ["task", "timestamped"]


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


def timestamped(*, stream: TextIO | None = None, quiet: bool = False) -> Callable[[str], None]:
    """Return a printer of progress lines prefixed by the seconds since its creation (s).

    Parameters
    ----------
    stream : file-like, optional
        Where to print; default standard error.
    quiet : bool, default False
        Print nothing.
    """
    t0 = time.perf_counter()

    def say(line: str) -> None:
        if not quiet:
            out = sys.stderr if stream is None else stream
            print(f"[{time.perf_counter() - t0:6.1f} s] {line}", file=out, flush=True)

    return say
