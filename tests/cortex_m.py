"""Cortex-M cross-compilation helpers shared by the generated-C tests."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

#: Cortex-M targets with a single-precision FPU: (name, flags).
CORTEX_M = (
    ("cortex-m4f", ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]),
    ("cortex-m7", ["-mcpu=cortex-m7", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv5-sp-d16"]),
)

#: Skip without the toolchain (Debian: gcc-arm-none-eabi); ``.ci/run`` installs it when it can.
needs_arm_gcc = pytest.mark.skipif(
    shutil.which("arm-none-eabi-gcc") is None,
    reason="needs arm-none-eabi-gcc (Debian: apt install gcc-arm-none-eabi) to cross-compile "
    "the float build for Cortex-M4F/M7",
)

#: One test per target: ``@each_target`` gives (target, flags).
each_target = pytest.mark.parametrize("target,flags", CORTEX_M, ids=[t for t, _ in CORTEX_M])


def undefined_symbols(obj: Path) -> set[str]:
    """Undefined symbols of an ARM object file (``arm-none-eabi-nm -u``)."""
    nm = shutil.which("arm-none-eabi-nm") or "nm"
    out = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True, check=True)
    return {line.split()[-1] for line in out.stdout.splitlines() if line.strip()}


def soft_float_double(symbols: set[str]) -> set[str]:
    """The soft-float double helpers (``__aeabi_d*``) among ``symbols``: double arithmetic."""
    return {s for s in symbols if s.startswith("__aeabi_d")}
