"""Load a built shared library of the generated C code back into CasADi for testing."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from piezo_opt.codegen.generator import (
    FEEDFORWARD_FUNCTION,
    LIBRARY,
    MEMORY_FUNCTION,
    UPDATE_FUNCTION,
    read_manifest,
)

__all__ = [
    "LoadedCode",
    "load",
]


@dataclass(frozen=True)
class LoadedCode:
    """A loaded double build: the two functions as ``casadi.external`` objects.

    Attributes
    ----------
    update : casadi.Function
        ``rbf_update(theta, x, u, eta, lam) -> (theta_next, u_n, status)``.
    feedforward : casadi.Function
        ``rbf_feedforward(X, scaling, theta) -> (u_ff, x)``.
    library : pathlib.Path
        The shared object.
    memory : casadi.Function or None
        ``memory_feedforward(X, z, coef, tail_scaling, thresholds[, scaling, theta]) ->
        (u_ff, z_next)`` for code of a memory model, else None.
    """

    update: ca.Function
    feedforward: ca.Function
    library: Path
    memory: ca.Function | None = None


def load(out_dir: str | os.PathLike) -> LoadedCode:
    """Load a built double-precision library with ``casadi.external``.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Folder written by :func:`generate` and built by :func:`build`.

    Returns
    -------
    LoadedCode
        ``update``, ``feedforward`` (and ``memory``) as CasADi functions.

    Raises
    ------
    ValueError
        For a float build (``casadi.external`` would load it and return garbage: run it
        through a C harness instead) or a folder without a built library.
    """
    out = Path(out_dir)
    manifest = read_manifest(out)
    if manifest.get("precision") != "double":
        raise ValueError(
            f"{out}: a {manifest.get('precision')} build cannot be loaded with "
            "casadi.external (it would return garbage); test it through a C harness"
        )
    lib = out / LIBRARY
    if not lib.exists():
        raise ValueError(f"{out}: {LIBRARY} not built yet; run codegen.build first")
    return LoadedCode(
        update=ca.external(UPDATE_FUNCTION, str(lib)),
        feedforward=ca.external(FEEDFORWARD_FUNCTION, str(lib)),
        library=lib,
        memory=ca.external(MEMORY_FUNCTION, str(lib)) if manifest.get("memory") else None,
    )
