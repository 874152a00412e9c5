"""C code of the online update law, the feedforward and the memory feedforward.

Generate, build and load are separate steps (:func:`generate`, :func:`build`, :func:`load`).
"""

from piezo_opt.codegen.builder import build
from piezo_opt.codegen.generator import (
    LIBRARY,
    PRECISIONS,
    GeneratedCode,
    generate,
    params_header,
)
from piezo_opt.codegen.loader import LoadedCode, load
from piezo_opt.codegen.memory import memory_feedforward_function, memory_params_header

__all__ = [
    "LIBRARY",
    "PRECISIONS",
    "GeneratedCode",
    "LoadedCode",
    "build",
    "generate",
    "load",
    "memory_feedforward_function",
    "memory_params_header",
    "params_header",
]
