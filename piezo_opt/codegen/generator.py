"""C code for the online update law and the feedforward: generate, build, load.

Three separate steps, in the style of acados:

* :func:`generate` writes plain C99 for a controller: ``rbf_update.c/.h`` (the
  per-sample update law of :func:`piezo_opt.learning.law.update_law`: the CasADi code of
  :func:`~piezo_opt.learning.law.unguarded_update_law`, whose entry point copies θ over
  a rejected step),
  ``rbf_feedforward.c/.h`` (network evaluation on raw features,
  :func:`~piezo_opt.learning.law.feedforward_function`), ``rbf_config.h`` (sizes,
  bounds, precision), ``rbf_params.h`` (the trained θ and feature scaling of a model as C
  initialisers, or demo values without a model), ``main_example.c``, a ``Makefile``, a
  ``CMakeLists.txt``, a ``README.md`` for the embedded engineer and ``manifest.json``;
  for a memory model (:class:`~piezo_opt.models.memory.MemoryRBFNetwork`) also
  ``memory_feedforward.c/.h`` (one sample of its feedforward, the play states in and out:
  :func:`memory_feedforward_function`), ``memory_params.h`` and ``memory_example.c``;
* :func:`build` compiles them with the system C compiler (``make`` when present, else
  direct compiler calls) into ``librbf.so`` and ``main_example``;
* :func:`load` loads a double-precision build back into Python as CasADi functions
  (``casadi.external``).

The generated functions use no heap (CasADi SX code: local variables only, no work
array). The update law calls only ``exp``; the feedforward also the compression's
``asinh`` (or ``pow`` for 'cbrt'); ``fmin``/``fmax`` are emitted as comparisons. In the
float build ``casadi_real`` is ``float``, numeric literals get an ``f`` suffix and
``rbf_float_math.h`` maps the math calls to ``expf``, ``asinhf``, … (without it, C
evaluates ``exp`` of a float in double precision: slower, docs/design.md §6). A float build
cannot be loaded with ``casadi.external`` (it would return garbage): test it through a C
harness.

The ``Makefile``, ``CMakeLists.txt``, ``main_example.c``, ``README.md`` and the headers
``rbf_config.h``, ``rbf_params.h``, ``memory_params.h`` and ``rbf_float_math.h`` are
filled from the template files in ``piezo_opt/codegen/templates`` (package data,
:mod:`piezo_opt.codegen.text`). The compiler flags and the ``fmin``/``fmax`` comparisons
are those of :mod:`piezo_opt.toolchain`; the C source and its rewrites are
:mod:`piezo_opt.codegen.csource`, the memory feedforward's parts
:mod:`piezo_opt.codegen.memory`. These modules import neither the builder nor the loader;
they use this module's public names (:data:`UPDATE_FUNCTION`, :func:`read_manifest`, ...).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.codegen.csource import float_math_header, guarded_entry, header_sizes, write_function
from piezo_opt.codegen.memory import (
    MEMORY_FUNCTION,
    memory_cmake_fields,
    memory_config,
    memory_feedforward_function,
    memory_function,
    memory_info,
    memory_make_fields,
    memory_params_header,
    memory_readme,
)
from piezo_opt.codegen.text import c_array, c_number, template, write_text
from piezo_opt.io import read_json, write_json
from piezo_opt.learning.law import (
    DEFAULT_OUTPUT_BOUNDS,
    DEFAULT_WIDTH_BOUNDS,
    STATUS_NONFINITE_INPUT,
    STATUS_NONFINITE_RESULT,
    STATUS_OK,
    feedforward_function,
    scaling_vector,
    unguarded_update_law,
)
from piezo_opt.models.memory import MemoryRBFNetwork
from piezo_opt.models.network import RBFNetwork
from piezo_opt.rbf.core import N_FEATURES
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.signals import trajectories
from piezo_opt.toolchain import CODEGEN_CFLAGS

__all__ = [
    "DEFAULT_CFLAGS",
    "FEEDFORWARD_FUNCTION",
    "LIBRARY",
    "MANIFEST",
    "MEMORY_FUNCTION",
    "PRECISIONS",
    "UPDATE_FUNCTION",
    "GeneratedCode",
    "code_functions",
    "generate",
    "memory_feedforward_function",
    "memory_params_header",
    "params_header",
    "read_manifest",
]


PRECISIONS = ("double", "float")


#: Name of the shared library :func:`build` makes.
LIBRARY = "librbf.so"


#: File :func:`generate` writes last: what it wrote and for which model (:func:`read_manifest`).
MANIFEST = "manifest.json"


_MANIFEST_KIND = "rbf_codegen"


#: Name of the generated update law: C function ``rbf_update`` in ``rbf_update.c/.h``.
UPDATE_FUNCTION = "rbf_update"


#: Name of the generated feedforward: ``rbf_feedforward`` in ``rbf_feedforward.c/.h``.
FEEDFORWARD_FUNCTION = "rbf_feedforward"


#: Flags of :func:`build` (and of the generated Makefile's default ``CFLAGS``).
DEFAULT_CFLAGS = CODEGEN_CFLAGS


@dataclass(frozen=True)
class GeneratedCode:
    """What :func:`generate` wrote.

    Attributes
    ----------
    out_dir : pathlib.Path
        The folder.
    files : tuple of str
        File names written.
    n_hidden : int
        Hidden nodes J (θ has 6J entries).
    precision : str
        'double' or 'float'.
    sizes : dict
        Static sizes of each function: ``{'rbf_update': {'sz_arg', 'sz_res', 'sz_iw',
        'sz_w'}, 'rbf_feedforward': {...}}`` (pointer slots and work entries).
    has_model : bool
        Whether ``rbf_params.h`` holds a trained model (else demo values).
    memory : dict or None
        For a memory model, ``{'n_play': m, 'n_hidden': J}`` of ``memory_feedforward``
        (m play operators, J residual nodes, 0 for the tail alone); else None.
    """

    out_dir: Path
    files: tuple[str, ...]
    n_hidden: int
    precision: str
    sizes: dict[str, dict[str, int]]
    has_model: bool
    memory: dict[str, int] | None = None


# -- helpers -----------------------------------------------------------------------------
#: JSON kind of :meth:`MemoryRBFNetwork.save`.
_MEMORY_KIND = "memory_rbf_network"


def _json_kind(path: Path) -> Any:
    """Return the ``kind`` of a JSON model file, or None if it has none or is not JSON."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return data.get("kind") if isinstance(data, dict) else None


def _load_model(
    model: RBFNetwork | MemoryRBFNetwork | str | os.PathLike | None,
) -> tuple[RBFNetwork | None, MemoryRBFNetwork | None]:
    """Return (network of the RBF files, memory model) of a model or its JSON file."""
    if model is None:
        return None, None
    if isinstance(model, MemoryRBFNetwork):
        model._check_fitted()
        return model.network_, model
    if isinstance(model, RBFNetwork):
        model._check_fitted()
        return model, None
    path = Path(model)
    if _json_kind(path) == _MEMORY_KIND:
        memory = MemoryRBFNetwork.load(path)
        return memory.network_, memory
    return RBFNetwork.load(path), None


def params_header(
    model: RBFNetwork | None,
    n_hidden: int,
    precision: str = "double",
) -> str:
    """C initialiser header ``rbf_params.h`` for a trained model (or demo values).

    Parameters
    ----------
    model : RBFNetwork or None
        Fitted network: its θ = [C row-major, b, w] and feature scaling [center,
        half_range]. None writes demo values (centres spread over [−0.8, 0.8], widths 1,
        weights 0.3 V, the scaling of the 100 Hz Table III sine) and
        ``RBF_PARAMS_TRAINED 0``.
    n_hidden : int
        Hidden nodes J (must match the model).
    precision : {'double', 'float'}
        Literal suffix.

    Returns
    -------
    str
        The header text.
    """
    j = n_hidden
    if model is not None:
        if model.n_hidden != j:
            raise ValueError(f"model has {model.n_hidden} hidden nodes, the code {j}")
        theta = model.theta_
        scaling = scaling_vector(model.scaler_)
        lam = model.lambdas
        origin = "trained model (RBFNetwork.save JSON)"
        trained = 1
    else:
        grid = np.linspace(-0.8, 0.8, j)
        centers = np.column_stack([grid, np.sin(3.0 * grid), np.cos(2.0 * grid), -grid])
        theta = np.concatenate([centers.ravel(), np.ones(j), np.full(j, 0.3)])
        demo = FeatureScaler.from_data(trajectories.sine(100.0, n_periods=1).features())
        scaling = scaling_vector(demo)
        lam = np.zeros(3)
        origin = "DEMO VALUES, not a trained model: generate with a model to get real ones"
        trained = 0
    return template("rbf_params.h").format(
        origin=origin,
        trained=trained,
        theta0=c_array("RBF_THETA0", theta, precision),
        scaling=c_array("RBF_SCALING", scaling, precision),
        lam_offline=c_array("RBF_LAM_OFFLINE", lam, precision, per_line=3),
    )


def _config_header(
    n_hidden: int,
    precision: str,
    compress: str,
    width_bounds: tuple[float, float],
    output_bounds: tuple[float, float],
    sizes: dict[str, dict[str, int]],
    memory: MemoryRBFNetwork | None = None,
) -> str:
    fields = {
        f"{key}_{size}": value
        for key, name in (("update", UPDATE_FUNCTION), ("feedforward", FEEDFORWARD_FUNCTION))
        for size, value in sizes[name].items()
    }
    return template("rbf_config.h").format(
        precision=precision,
        n_hidden=n_hidden,
        n_features=N_FEATURES,
        n_theta=6 * n_hidden,
        n_scaling=2 * N_FEATURES,
        compress=compress,
        b_min=c_number(width_bounds[0], precision),
        b_max=c_number(width_bounds[1], precision),
        u_min_v=c_number(output_bounds[0], precision),
        u_max_v=c_number(output_bounds[1], precision),
        status_ok=STATUS_OK,
        status_input=STATUS_NONFINITE_INPUT,
        status_result=STATUS_NONFINITE_RESULT,
        memory_config=(
            "" if memory is None else memory_config(memory, precision, sizes[MEMORY_FUNCTION])
        ),
        **fields,
    )


#: Paragraph of the README about the floating-point type, per precision.
_PRECISION_NOTES = {
    "float": (
        "This is the **float** build: `casadi_real` is `float`, numeric literals carry an "
        "`f` suffix and every generated `.c` file includes `rbf_float_math.h`, which maps "
        "the math calls (`exp`, `asinh`, `pow`, `fabs`, …) to their float versions "
        "(`expf`, `asinhf`, …); without it C would evaluate them in double. Do not add "
        "`-ffast-math`: it removes the NaN/inf tests of the update law."
    ),
    "double": (
        "This is the **double** build (`casadi_real` = `double`); "
        "`piezo_opt.codegen.load(out_dir)` loads `librbf.so` back into Python."
    ),
}


#: Sentence of the README about ``rbf_params.h``, with and without a trained model.
_MODEL_NOTES = {
    True: "`rbf_params.h` holds the trained model's θ and feature scaling.",
    False: "`rbf_params.h` holds **demo values** (no model was given): regenerate with "
    "`--model model.json` for real parameters.",
}


def _readme(
    n_hidden: int,
    precision: str,
    compress: str,
    width_bounds: tuple[float, float],
    output_bounds: tuple[float, float],
    sizes: dict[str, dict[str, int]],
    has_model: bool,
    memory: MemoryRBFNetwork | None = None,
) -> str:
    fields = {
        f"{key}_{size}": value
        for key, name in (("update", UPDATE_FUNCTION), ("feedforward", FEEDFORWARD_FUNCTION))
        for size, value in sizes[name].items()
    }
    return template("README.md").format(
        n_hidden=n_hidden,
        n_theta=6 * n_hidden,
        precision=precision,
        casadi_version=ca.__version__,
        precision_note=_PRECISION_NOTES[precision],
        model_note=_MODEL_NOTES[has_model],
        compress=compress,
        b_min=width_bounds[0],
        b_max=width_bounds[1],
        u_min_v=output_bounds[0],
        u_max_v=output_bounds[1],
        cflags=" ".join(DEFAULT_CFLAGS),
        memory_section="" if memory is None else memory_readme(memory, sizes[MEMORY_FUNCTION]),
        **fields,
    )


# -- the three steps -------------------------------------------------------------------------
def generate(
    out_dir: str | os.PathLike,
    *,
    n_hidden: int = 15,
    precision: str = "double",
    model: RBFNetwork | str | os.PathLike | None = None,
    width_bounds: tuple[float, float] | None = None,
    output_bounds: tuple[float, float] | None = None,
    compress: str | None = None,
) -> GeneratedCode:
    """Write the C code of the per-sample update law and the feedforward.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Folder to write into (created if missing; existing files of the same names are
        replaced).
    n_hidden : int, default 15
        Hidden nodes J; ignored when ``model`` is given (its J is used).
    precision : {'double', 'float'}, default 'double'
        Floating-point type of ``casadi_real``; 'float' also maps the math calls.
    model : RBFNetwork, MemoryRBFNetwork or path, optional
        Fitted network (or its JSON file from :meth:`RBFNetwork.save`): its θ and feature
        scaling go into ``rbf_params.h`` and its bounds and compression into the code.
        A memory model (or its JSON file from :meth:`MemoryRBFNetwork.save`, kind
        ``memory_rbf_network``) also writes ``memory_feedforward.c/.h``
        (:func:`memory_feedforward_function`), ``memory_params.h``
        (:func:`memory_params_header`) and ``memory_example.c``; its residual network, if
        it has one, is the network of the ``rbf_*`` files (J, θ, bounds ±(hi − lo) V),
        else those hold demo values of ``n_hidden`` nodes.
    width_bounds : (float, float), optional
        Width projection [b_min, b_max]; default the model's, else (0.05, 2).
    output_bounds : (float, float), optional
        Saturation of U_n and u_ff (V) of the ``rbf_*`` files; default the model's, else
        (0, 10). ``memory_feedforward`` clips to the memory model's ``output_bounds``.
    compress : {'asinh', 'cbrt', 'linear'}, optional
        Feature compression; default the model's, else FeatureScaler's default.

    Returns
    -------
    GeneratedCode
        Paths, sizes and settings.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    net, memory = _load_model(model)
    n_hidden, wb, ob, compress = _settings(net, n_hidden, width_bounds, output_bounds, compress)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _remove_stale(out, memory is not None)
    sizes, files = _write_functions(out, n_hidden, precision, compress, wb, ob, memory)
    texts = _texts(n_hidden, precision, compress, wb, ob, sizes, net, memory)
    if precision != "float":
        (out / "rbf_float_math.h").unlink(missing_ok=True)
    for name, text in texts.items():
        write_text(out / name, text)
        files.append(name)
    info = None if memory is None else memory_info(memory)
    manifest = {
        "n_hidden": n_hidden,
        "precision": precision,
        "compress": compress,
        "width_bounds": list(wb),
        "output_bounds": list(ob),
        "sizes": sizes,
        "has_model": net is not None,
        "memory": info,
        "casadi_version": ca.__version__,
        "files": sorted(files),
    }
    write_json(out / MANIFEST, manifest, kind=_MANIFEST_KIND)
    files.append(MANIFEST)
    return GeneratedCode(out, tuple(files), n_hidden, precision, sizes, net is not None, info)


def _settings(
    net: RBFNetwork | None,
    n_hidden: int,
    width_bounds: tuple[float, float] | None,
    output_bounds: tuple[float, float] | None,
    compress: str | None,
) -> tuple[int, tuple[float, ...], tuple[float, ...], str]:
    """Return J, width bounds, output bounds (V) and compression: given, the model's, or default."""
    if net is not None:
        n_hidden = int(net.n_hidden)
        width_bounds = width_bounds or tuple(net.width_bounds)
        output_bounds = output_bounds or tuple(net.output_bounds)
        compress = compress or net.scaler_.compress
    wb = tuple(float(v) for v in (width_bounds or DEFAULT_WIDTH_BOUNDS))
    ob = tuple(float(v) for v in (output_bounds or DEFAULT_OUTPUT_BOUNDS))
    compress = compress or FeatureScaler.__dataclass_fields__["compress"].default
    return n_hidden, wb, ob, compress


def _remove_stale(out: Path, has_memory: bool) -> None:
    """Remove the build products (and, without a memory model, its files) from ``out``."""
    stale = [LIBRARY, "main_example", "memory_example"]
    for stem in (UPDATE_FUNCTION, FEEDFORWARD_FUNCTION, MEMORY_FUNCTION):
        stale.append(f"{stem}.o")
    if not has_memory:
        stale += [
            f"{MEMORY_FUNCTION}.c",
            f"{MEMORY_FUNCTION}.h",
            "memory_params.h",
            "memory_example.c",
        ]
    for name in stale:
        (out / name).unlink(missing_ok=True)  # never load a build of other sources


def _write_functions(
    out: Path,
    n_hidden: int,
    precision: str,
    compress: str,
    wb: tuple[float, ...],
    ob: tuple[float, ...],
    memory: MemoryRBFNetwork | None,
) -> tuple[dict[str, dict[str, int]], list[str]]:
    """Write the C code of the update law, the feedforward and the memory feedforward.

    Returns each function's static sizes (from its generated header) and the files written.
    """
    upd = unguarded_update_law(n_hidden, width_bounds=wb, output_bounds=ob, name=UPDATE_FUNCTION)
    ff = feedforward_function(
        n_hidden, compress=compress, output_bounds=ob, name=FEEDFORWARD_FUNCTION
    )
    funs = [upd, ff]
    if memory is not None:
        funs.append(memory_function(memory))
    for fun in funs:
        write_function(fun, out, precision)
    c_file = out / f"{UPDATE_FUNCTION}.c"
    write_text(c_file, guarded_entry(c_file.read_text(), UPDATE_FUNCTION, 6 * n_hidden))
    sizes = {fun.name(): header_sizes(out, fun.name()) for fun in funs}
    files = [f"{fun.name()}{ext}" for fun in funs for ext in (".c", ".h")]
    return sizes, files


def _texts(
    n_hidden: int,
    precision: str,
    compress: str,
    wb: tuple[float, ...],
    ob: tuple[float, ...],
    sizes: dict[str, dict[str, int]],
    net: RBFNetwork | None,
    memory: MemoryRBFNetwork | None,
) -> dict[str, str]:
    """Return the text of each template-filled file (headers, example, build files, README)."""
    texts = {
        "rbf_config.h": _config_header(n_hidden, precision, compress, wb, ob, sizes, memory),
        "rbf_params.h": params_header(net, n_hidden, precision),
        "main_example.c": template("main_example.c"),
        "Makefile": template("Makefile").format(
            cflags=" ".join(DEFAULT_CFLAGS),
            library=LIBRARY,
            float_hdr=" rbf_float_math.h" if precision == "float" else "",
            **memory_make_fields(memory is not None),
        ),
        "CMakeLists.txt": template("CMakeLists.txt").format(
            cflags=" ".join(DEFAULT_CFLAGS), **memory_cmake_fields(memory is not None)
        ),
        "README.md": _readme(n_hidden, precision, compress, wb, ob, sizes, net is not None, memory),
    }
    if memory is not None:
        texts["memory_params.h"] = memory_params_header(memory, precision)
        texts["memory_example.c"] = template("memory_example.c")
    if precision == "float":
        texts["rbf_float_math.h"] = float_math_header()
    return texts


def read_manifest(out_dir: str | os.PathLike) -> dict[str, Any]:
    """Return the manifest :func:`generate` wrote into ``out_dir``.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Folder written by :func:`generate`.

    Returns
    -------
    dict
        Sizes, settings, ``memory`` (None, or ``{'n_play', 'n_hidden'}``) and ``files``.

    Raises
    ------
    ValueError
        If the folder has no manifest or it is not a codegen manifest.
    """
    out_dir = Path(out_dir)
    path = out_dir / MANIFEST
    if not path.is_file():
        raise ValueError(f"{out_dir}: no {MANIFEST}; run codegen.generate first")
    return read_json(
        path, _MANIFEST_KIND, what="a piezo_opt codegen manifest", writer="`codegen.generate`"
    )


def code_functions(manifest: dict[str, Any]) -> tuple[str, ...]:
    """Return the generated C functions of a manifest, each in ``<name>.c/.h``.

    Parameters
    ----------
    manifest : dict
        From :func:`read_manifest`.

    Returns
    -------
    tuple of str
        :data:`UPDATE_FUNCTION`, :data:`FEEDFORWARD_FUNCTION` and, for a memory model,
        :data:`MEMORY_FUNCTION`.
    """
    memory = (MEMORY_FUNCTION,) if manifest.get("memory") else ()
    return (UPDATE_FUNCTION, FEEDFORWARD_FUNCTION, *memory)
