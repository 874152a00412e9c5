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
filled from the template files in ``piezo_opt/codegen/templates`` (package data). The
compiler flags and the ``fmin``/``fmax`` comparisons are those of
:mod:`piezo_opt.toolchain`. This module imports neither the builder nor the loader; they
use its public names (:data:`UPDATE_FUNCTION`, :func:`read_manifest`, ...).
"""

from __future__ import annotations

import json
import math
import os
import re
import textwrap
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.io import atomic_write, read_json, write_json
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
from piezo_opt.models.memory import MemoryRBFNetwork, tail_step_function
from piezo_opt.models.network import RBFNetwork
from piezo_opt.rbf.core import N_FEATURES, rbf_forward, unpack_theta
from piezo_opt.rbf.scaler import FeatureScaler
from piezo_opt.signals import trajectories
from piezo_opt.toolchain import CODEGEN_CFLAGS, inline_minmax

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


#: Floating-point types the code can be generated for.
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


#: Name of the generated memory feedforward (memory models only), file stem likewise.
MEMORY_FUNCTION = "memory_feedforward"


#: Flags of :func:`build` (and of the generated Makefile's default ``CFLAGS``).
DEFAULT_CFLAGS = CODEGEN_CFLAGS


#: Math calls the generated code may make, and their float versions.
_FLOAT_MATH = {
    name: name + "f"
    for name in (
        "exp",
        "log",
        "pow",
        "sqrt",
        "fabs",
        "fmin",
        "fmax",
        "asinh",
        "sinh",
        "cosh",
        "tanh",
        "sin",
        "cos",
        "tan",
        "atan",
        "atan2",
        "floor",
        "ceil",
        "erf",
    )
}


_TWO_ARGS = ("pow", "fmin", "fmax", "atan2")


# CasADi's generated code has a fixed calling convention: some arguments go unused.
_PRAGMA = '#if defined(__GNUC__)\n#pragma GCC diagnostic ignored "-Wunused-parameter"\n#endif\n'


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


def _c_number(value: float, precision: str) -> str:
    """Return a C literal that round-trips ``value`` in the given precision."""
    text = repr(float(value))
    if "e" not in text and "." not in text and "inf" not in text and "nan" not in text:
        text += ".0"
    return text + ("f" if precision == "float" else "")


def _c_array(name: str, values: np.ndarray, precision: str, per_line: int = 4) -> str:
    vals = [_c_number(v, precision) for v in np.ravel(values)]
    rows = [", ".join(vals[i : i + per_line]) for i in range(0, len(vals), per_line)]
    body = ",\n    ".join(rows)
    return f"static const rbf_real {name}[{len(vals)}] = {{\n    {body}\n}};\n"


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda fh: fh.write(text.encode()))


def _generate_function(fun: ca.Function, out_dir: Path, precision: str) -> None:
    """Write ``<name>.c/.h`` for ``fun`` with the precision's types and math calls."""
    # static_aux: CasADi's helpers (casadi_fabs, ...) become static, so that a -fPIC
    # build inlines them instead of calling through the PLT
    opts: dict[str, Any] = {"with_header": True, "static_aux": True}
    if precision == "float":
        opts.update(casadi_real="float", casadi_int="int")
    name = fun.name()
    # one local per operation (no reuse of locals): each input local is assigned once,
    # which _inputs_from_memory relies on
    sx_in = fun.sx_in()
    fun = ca.Function(
        name, sx_in, fun.call(sx_in), fun.name_in(), fun.name_out(), {"live_variables": False}
    )
    cg = ca.CodeGenerator(f"{name}.c", opts)
    cg.add(fun)
    cg.generate(str(out_dir) + os.sep)
    c_file = out_dir / f"{name}.c"
    source = c_file.read_text()
    if "#include <math.h>" not in source:
        raise RuntimeError(f"unexpected CasADi output for {name}: no '#include <math.h>'")
    source = _hoist_tail(_inputs_from_memory(inline_minmax(source)))
    if precision == "float":
        source = source.replace(
            "#include <math.h>", '#include <math.h>\n#include "rbf_float_math.h"', 1
        )
        source = _float_literals(source)
    _write_text(c_file, _PRAGMA + source)


_BODY = re.compile(
    r"static int casadi_f0\(const casadi_real\*\* arg, casadi_real\*\* res, "
    r"casadi_int\* iw, casadi_real\* w, int mem\) \{\n"
)


_LOAD = re.compile(r"^  (a\d+)=arg\[(\d+)\]\? arg\[\2\]\[(\d+)\] : 0;\n", re.M)


_LOCAL = re.compile(r"\ba\d+\b")


def _inputs_from_memory(source: str) -> str:
    """Read each input entry from its argument array at every use, not once into a local.

    CasADi copies every input entry into a local variable when first needed. Every
    ``exp`` call clobbers all floating-point registers (and, for the compiler, memory),
    so a local still needed after a call is stored to the stack and loaded back; an
    input read from its argument array at each use is only loaded again. The arithmetic
    is unchanged: the same operations in the same order on the same values. An argument
    pointer may be null (CasADi's convention for an all-zero input): then a static zero
    array of the function's largest input size is read.
    """
    m = _BODY.search(source)
    if m is None:
        raise RuntimeError("unexpected CasADi output: no 'static int casadi_f0(...)'")
    start = m.end()
    end = source.index("  return 0;\n}", start)
    body = source[start:end]
    loads = {v: (int(i), int(k)) for v, i, k in _LOAD.findall(body)}
    if not loads:
        return source
    assigned = re.findall(r"^  (a\d+)=", body, re.M)
    if len(assigned) != len(set(assigned)):
        raise RuntimeError("unexpected CasADi output: a local is assigned twice")
    lines = []
    for line in _LOAD.sub("", body).splitlines(keepends=True):
        if line.startswith("  casadi_real "):
            names = [n.strip() for n in line.strip()[len("casadi_real ") : -1].split(",")]
            names = [n for n in names if n not in loads]
            if names:
                lines.append("  casadi_real " + ", ".join(names) + ";\n")
        else:
            lines.append(
                _LOCAL.sub(
                    lambda v: (
                        "in{}[{}]".format(*loads[v.group(0)]) if v.group(0) in loads else v.group(0)
                    ),
                    line,
                )
            )
    n_in = 1 + max(i for i, _ in loads.values())
    size = 1 + max(k for _, k in loads.values())
    decl = f"  static const casadi_real zeros[{size}];\n" + "".join(
        f"  const casadi_real* in{i} = arg[{i}] ? arg[{i}] : zeros;\n" for i in range(n_in)
    )
    return source[:start] + decl + "".join(lines) + source[end:]


_ASSIGN = re.compile(r"^  (a\d+)=(.*);$")


def _hoist_tail(source: str) -> str:
    """Move each statement after the first output's last store up to its operands.

    CasADi orders the statements depth first from the outputs, so the last outputs'
    operations (the update's finiteness test: a sum over all 6J step entries) come after
    the first output is written, and every entry they read is kept, on the stack, until
    then. Placed right after its last operand's definition each of these statements
    uses a value when it is made. Only the order changes: the statements are pure
    arithmetic, each local is assigned once, and each still follows its operands.
    """
    m = _BODY.search(source)
    if m is None:
        raise RuntimeError("unexpected CasADi output: no 'static int casadi_f0(...)'")
    start = m.end()
    end = source.index("  return 0;\n}", start)
    lines = source[start:end].splitlines(keepends=True)
    stores = [i for i, line in enumerate(lines) if "res[0][" in line]
    if not stores:
        return source
    head, tail = lines[: stores[-1] + 1], lines[stores[-1] + 1 :]
    where: dict[str, int] = {}
    for i, line in enumerate(head):
        stmt = _ASSIGN.match(line.rstrip("\n"))
        if stmt is not None:
            where[stmt.group(1)] = i
    first = min(where.values(), default=stores[0])  # after the declarations
    rest = []
    for line in tail:
        stmt = _ASSIGN.match(line.rstrip("\n"))
        if stmt is None:
            rest.append(line)
            continue
        deps = [where[v] for v in _LOCAL.findall(stmt.group(2)) if v in where]
        pos = max(deps, default=first - 1) + 1
        head.insert(pos, line)
        for name, i in where.items():
            if i >= pos:
                where[name] = i + 1
        where[stmt.group(1)] = pos
    return source[:start] + "".join(head + rest) + source[end:]


_GUARD = """  casadi_real status;
  casadi_real* r[3];
  int i;
  r[0] = res[0];
  r[1] = res[1];
  r[2] = res[2] ? res[2] : &status;
  casadi_f0(arg, r, iw, w, mem);
  if (r[2][0] != 0 && res[0] != 0) {{
    /* not applied: theta_next = theta, bit for bit */
    for (i = 0; i < {n_theta}; ++i) res[0][i] = arg[0] ? arg[0][i] : 0;
  }}
  return 0;
}}"""


def _guarded_entry(source: str, name: str, n_theta: int) -> str:
    """Make the update's entry point keep θ when the step is not applied.

    The CasADi function is :func:`~piezo_opt.learning.law.unguarded_update_law`, which
    writes the step's result (status 0) or a rejected one (status 1, 2) into
    ``theta_next``; the entry copies ``theta`` over a rejected one. Together they return
    :func:`~piezo_opt.learning.law.update_law`'s outputs bit for bit, without holding the
    6J step entries until the finiteness test is known.
    """
    call = "  return casadi_f0(arg, res, iw, w, mem);\n}"
    entry = f"CASADI_SYMBOL_EXPORT int {name}(const casadi_real** arg, casadi_real** res,"
    i = source.find(entry)
    if i < 0 or source.count(call, i) != 1:
        raise RuntimeError(f"unexpected CasADi output: no entry point {name}(...)")
    j = source.index(call, i)
    return source[:j] + _GUARD.format(n_theta=n_theta) + source[j + len(call) :]


_LITERAL = re.compile(r"(?<![\w.])(\d+\.\d*(?:e[+-]?\d+)?|\d+e[+-]?\d+)(?![\w.])")


_ASSIGNMENT = re.compile(r"^\s+a\d+=")


def _float_literals(source: str) -> str:
    """Give the numeric literals of the generated statements an ``f`` suffix.

    CasADi writes constants such as ``(2.*a07)``; with ``casadi_real = float`` a double
    literal promotes the operation to double (two conversions per operation).
    """
    lines = source.splitlines()
    for i, line in enumerate(lines):
        if _ASSIGNMENT.match(line):
            lines[i] = _LITERAL.sub(lambda m: m.group(1) + "f", line)
    return "\n".join(lines) + "\n"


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
    return _template("rbf_params.h").format(
        origin=origin,
        trained=trained,
        theta0=_c_array("RBF_THETA0", theta, precision),
        scaling=_c_array("RBF_SCALING", scaling, precision),
        lam_offline=_c_array("RBF_LAM_OFFLINE", lam, precision, per_line=3),
    )


def memory_feedforward_function(
    n_play: int,
    n_hidden: int = 0,
    *,
    compress: str | None = None,
    output_bounds: tuple[float, float] = DEFAULT_OUTPUT_BOUNDS,
    name: str = MEMORY_FUNCTION,
) -> ca.Function:
    """One sample of :meth:`MemoryRBFNetwork.feedforward`, its parameters as inputs.

    The tail (:func:`~piezo_opt.models.memory.tail_step_function`) plus, for ``n_hidden`` > 0,
    the residual network on the same raw features: the scaling and compression of
    :func:`~piezo_opt.learning.law.feedforward_function` and the network output U_n of
    eqs. 3 and 7, **not** saturated on its own (as ``MemoryRBFNetwork.predict``); the sum
    is clipped to ``output_bounds``, and is 0 V if it is not finite. A sample whose
    position r is not finite (NaN, ±inf) leaves the play states unchanged
    (``z_next = z``): the samples after it see the operators as if it had not occurred.

    Parameters
    ----------
    n_play : int
        Play operators m of the tail (≥ 1).
    n_hidden : int, default 0
        Residual nodes J; 0 is the tail alone (no ``scaling``/``theta`` inputs).
    compress : {'asinh', 'cbrt', 'linear'}, optional
        Compression of the residual network's scaled features; default FeatureScaler's.
    output_bounds : (float, float), default (0, 10)
        Saturation of the feedforward (V).
    name : str, default 'memory_feedforward'
        Function name.

    Returns
    -------
    casadi.Function
        ``memory_feedforward(X[4], z[m], coef[7+3m], tail_scaling[3], thresholds[m]
        [, scaling[8], theta[6J]]) -> (u_ff, z_next[m])``: raw features X (µm, µm/s,
        µm/s², µm/s³), play states z (µm), the tail's parameters (``MemoryTail.coef``,
        ``MemoryTail.scaling``, ``MemoryTail.thresholds_um``) and the residual network's
        [center, half_range] and θ; ``u_ff`` (V), ``z_next`` the play states of the next
        sample (µm).

    Raises
    ------
    ValueError
        For m < 1, J < 0 or bounds that are not ``lo < hi``.
    """
    if isinstance(n_hidden, bool) or not isinstance(n_hidden, (int, np.integer)) or n_hidden < 0:
        raise ValueError(f"n_hidden must be an integer >= 0, got {n_hidden!r}")
    lo, hi = (float(v) for v in output_bounds)
    if not (lo < hi and math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"output_bounds must satisfy lo < hi (V), got {tuple(output_bounds)}")
    tail = tail_step_function(n_play)
    ins = tail.sx_in()
    u, z_next = tail.call(ins)
    # a non-finite position leaves the play states as they were (u_ff is then 0 V)
    z_next = ca.if_else(ca.fabs(ins[0][0]) < math.inf, z_next, ins[1])
    names = list(tail.name_in())
    names[names.index("scaling")] = "tail_scaling"
    if n_hidden > 0:
        j = int(n_hidden)
        ff = feedforward_function(j, compress=compress, output_bounds=(lo, hi))
        scaling = ca.SX.sym("scaling", 2 * N_FEATURES)
        theta = ca.SX.sym("theta", 6 * j)
        x = ff(ins[0], scaling, theta)[1]  # the scaled, compressed features
        c, b, w = unpack_theta(theta, j)
        u = u + rbf_forward(ca.reshape(x, 1, N_FEATURES), c, b, w)
        ins, names = [*ins, scaling, theta], [*names, "scaling", "theta"]
    u_ff = ca.if_else(ca.fabs(u) < math.inf, ca.fmin(ca.fmax(u, lo), hi), 0.0)
    return ca.Function(name, ins, [u_ff, z_next], names, ["u_ff", "z_next"])


def memory_params_header(memory: MemoryRBFNetwork, precision: str = "double") -> str:
    """C initialiser header ``memory_params.h`` of a fitted memory model.

    Parameters
    ----------
    memory : MemoryRBFNetwork
        Fitted model: the tail's coefficients, thresholds (µm) and scaling, and for a
        residual network its θ and feature scaling [center, half_range].
    precision : {'double', 'float'}
        Literal suffix.

    Returns
    -------
    str
        The header text.
    """
    memory._check_fitted()
    tail, net = memory.tail_, memory.network_
    names = "\n".join(" *   " + line for line in textwrap.wrap(", ".join(tail.regressor_names), 84))
    residual = ""
    if net is not None:
        residual = (
            "\n"
            + _c_array("MEMORY_THETA", net.theta_, precision)
            + "\n"
            + _c_array("MEMORY_SCALING", scaling_vector(net.scaler_), precision)
        )
    return _template("memory_params.h").format(
        regressor_names=names,
        coef=_c_array("MEMORY_COEF", np.asarray(tail.coef), precision),
        thresholds=_c_array("MEMORY_THRESHOLDS", np.asarray(tail.thresholds_um), precision),
        tail_scaling=_c_array(
            "MEMORY_TAIL_SCALING", np.asarray(tail.scaling), precision, per_line=3
        ),
        residual=residual,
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
    return _template("rbf_config.h").format(
        precision=precision,
        n_hidden=n_hidden,
        n_features=N_FEATURES,
        n_theta=6 * n_hidden,
        n_scaling=2 * N_FEATURES,
        compress=compress,
        b_min=_c_number(width_bounds[0], precision),
        b_max=_c_number(width_bounds[1], precision),
        u_min_v=_c_number(output_bounds[0], precision),
        u_max_v=_c_number(output_bounds[1], precision),
        status_ok=STATUS_OK,
        status_input=STATUS_NONFINITE_INPUT,
        status_result=STATUS_NONFINITE_RESULT,
        memory_config=(
            "" if memory is None else _memory_config(memory, precision, sizes[MEMORY_FUNCTION])
        ),
        **fields,
    )


def _memory_config(memory: MemoryRBFNetwork, precision: str, sizes: dict[str, int]) -> str:
    """Return the memory feedforward's part of ``rbf_config.h``."""
    m = len(memory.tail_.thresholds_um)
    j = 0 if memory.network_ is None else memory.network_.n_hidden
    lo, hi = memory.output_bounds
    return _template("rbf_config_memory.h").format(
        n_play=m,
        n_coef=7 + 3 * m,
        n_hidden=j,
        n_theta=6 * j,
        u_min_v=_c_number(lo, precision),
        u_max_v=_c_number(hi, precision),
        **sizes,
    )


def _float_math_header() -> str:
    """Return ``rbf_float_math.h``: a macro per math call, mapping it to its float version."""
    defines = []
    for name, fname in _FLOAT_MATH.items():
        args = "x, y" if name in _TWO_ARGS else "x"
        defines.append(f"#define {name}({args}) {fname}({args})")
    return _template("rbf_float_math.h").format(defines="\n".join(defines))


def _sizes_of(fun: ca.Function) -> dict[str, int]:
    # SX code keeps its work in local variables: the generated *_SZ_W is 0 whatever
    # fun.sz_w() says for the virtual machine; take the generated header's numbers.
    return {"sz_arg": int(fun.sz_arg()), "sz_res": int(fun.sz_res()), "sz_iw": 0, "sz_w": 0}


def _header_sizes(out_dir: Path, name: str) -> dict[str, int]:
    text = (out_dir / f"{name}.h").read_text()
    sizes = {}
    for key in ("ARG", "RES", "IW", "W"):
        m = re.search(rf"#define {name}_SZ_{key} (\d+)", text)
        if m is None:
            raise RuntimeError(f"{name}.h has no {name}_SZ_{key}")
        sizes[f"sz_{key.lower()}"] = int(m.group(1))
    return sizes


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


def _template(name: str) -> str:
    """Return the text of a template file of ``piezo_opt/codegen/templates``.

    The templates (``Makefile``, ``CMakeLists.txt``, ``main_example.c``, ``README.md``, the
    headers ``rbf_config.h``, ``rbf_params.h``, ``memory_params.h``, ``rbf_float_math.h``
    and their parts) are :meth:`str.format` strings: ``{name}`` is a field, literal braces
    are doubled.

    Parameters
    ----------
    name : str
        File name, e.g. ``'Makefile'``.

    Returns
    -------
    str
        The template text.
    """
    return resources.files(__package__).joinpath("templates", name).read_text(encoding="utf-8")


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
    return _template("README.md").format(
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
        memory_section="" if memory is None else _memory_readme(memory, sizes[MEMORY_FUNCTION]),
        **fields,
    )


def _memory_readme(memory: MemoryRBFNetwork, sizes: dict[str, int]) -> str:
    """Return the README's section on the memory feedforward."""
    info = _memory_info(memory)
    m, j = info["n_play"], info["n_hidden"]
    lo, hi = memory.output_bounds
    residual = j > 0
    return _template("README_memory.md").format(
        n_play=m,
        mem_hidden=j,
        n_coef=7 + 3 * m,
        residual_text=(
            f",\nplus a residual RBF network of {j} nodes on (r, v, a, jerk) (not saturated "
            "on its own: the sum is)"
            if residual
            else " (the tail\nalone, no residual network)"
        ),
        residual_params=f", `MEMORY_SCALING[8]`, `MEMORY_THETA[{6 * j}]`" if residual else "",
        residual_args=f", `scaling[8]`, `theta[{6 * j}]`" if residual else "",
        residual_call=", MEMORY_SCALING, MEMORY_THETA" if residual else "",
        residual_sum=(
            "\nplus the residual network's U_n (eqs. 3, 7; the scaling and compression of\n"
            "`rbf_feedforward`)"
            if residual
            else ""
        ),
        mem_u_min_v=lo,
        mem_u_max_v=hi,
        **{f"mem_{k}": v for k, v in sizes.items()},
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
    if net is not None:
        n_hidden = int(net.n_hidden)
        width_bounds = width_bounds or tuple(net.width_bounds)
        output_bounds = output_bounds or tuple(net.output_bounds)
        compress = compress or net.scaler_.compress
    wb = tuple(float(v) for v in (width_bounds or DEFAULT_WIDTH_BOUNDS))
    ob = tuple(float(v) for v in (output_bounds or DEFAULT_OUTPUT_BOUNDS))
    compress = compress or FeatureScaler.__dataclass_fields__["compress"].default
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stale = [LIBRARY, "main_example", "memory_example"]
    for stem in (UPDATE_FUNCTION, FEEDFORWARD_FUNCTION, MEMORY_FUNCTION):
        stale.append(f"{stem}.o")
    if memory is None:
        stale += [
            f"{MEMORY_FUNCTION}.c",
            f"{MEMORY_FUNCTION}.h",
            "memory_params.h",
            "memory_example.c",
        ]
    for name in stale:
        (out / name).unlink(missing_ok=True)  # never load a build of other sources
    upd = unguarded_update_law(n_hidden, width_bounds=wb, output_bounds=ob, name=UPDATE_FUNCTION)
    ff = feedforward_function(
        n_hidden, compress=compress, output_bounds=ob, name=FEEDFORWARD_FUNCTION
    )
    funs = [upd, ff]
    if memory is not None:
        funs.append(_memory_function(memory))
    for fun in funs:
        _generate_function(fun, out, precision)
    c_file = out / f"{UPDATE_FUNCTION}.c"
    _write_text(c_file, _guarded_entry(c_file.read_text(), UPDATE_FUNCTION, 6 * n_hidden))
    sizes = {fun.name(): _header_sizes(out, fun.name()) for fun in funs}
    files = [f"{fun.name()}{ext}" for fun in funs for ext in (".c", ".h")]
    texts = {
        "rbf_config.h": _config_header(n_hidden, precision, compress, wb, ob, sizes, memory),
        "rbf_params.h": params_header(net, n_hidden, precision),
        "main_example.c": _template("main_example.c"),
        "Makefile": _template("Makefile").format(
            cflags=" ".join(DEFAULT_CFLAGS),
            library=LIBRARY,
            float_hdr=" rbf_float_math.h" if precision == "float" else "",
            **_memory_make_fields(memory is not None),
        ),
        "CMakeLists.txt": _template("CMakeLists.txt").format(
            cflags=" ".join(DEFAULT_CFLAGS), **_memory_cmake_fields(memory is not None)
        ),
        "README.md": _readme(n_hidden, precision, compress, wb, ob, sizes, net is not None, memory),
    }
    if memory is not None:
        texts["memory_params.h"] = memory_params_header(memory, precision)
        texts["memory_example.c"] = _template("memory_example.c")
    if precision == "float":
        texts["rbf_float_math.h"] = _float_math_header()
    else:
        (out / "rbf_float_math.h").unlink(missing_ok=True)
    for name, text in texts.items():
        _write_text(out / name, text)
        files.append(name)
    info = None if memory is None else _memory_info(memory)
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


def _memory_info(memory: MemoryRBFNetwork) -> dict[str, int]:
    j = 0 if memory.network_ is None else int(memory.network_.n_hidden)
    return {"n_play": len(memory.tail_.thresholds_um), "n_hidden": j}


def _memory_function(memory: MemoryRBFNetwork) -> ca.Function:
    """Return the ``memory_feedforward`` function of a fitted memory model."""
    info = _memory_info(memory)
    net = memory.network_
    return memory_feedforward_function(
        info["n_play"],
        info["n_hidden"],
        compress=None if net is None else net.scaler_.compress,
        output_bounds=tuple(memory.output_bounds),
    )


def _memory_make_fields(on: bool) -> dict[str, str]:
    """Fields of the Makefile template for the memory feedforward (empty without it)."""
    if not on:
        return dict.fromkeys(("memory_src", "memory_hdr", "memory_exe", "memory_rule"), "")
    return {
        "memory_src": f" {MEMORY_FUNCTION}.c",
        "memory_hdr": f" {MEMORY_FUNCTION}.h memory_params.h",
        "memory_exe": " memory_example",
        "memory_rule": (
            "memory_example: memory_example.c $(SRC) $(HDR)\n"
            "\t$(CC) $(CFLAGS) -o $@ memory_example.c $(SRC) $(LDLIBS)\n\n"
        ),
    }


def _memory_cmake_fields(on: bool) -> dict[str, str]:
    """Fields of the CMakeLists template for the memory feedforward (empty without it)."""
    if not on:
        return {"memory_src": "", "memory_cmake": ""}
    return {
        "memory_src": f" {MEMORY_FUNCTION}.c",
        "memory_cmake": (
            "add_executable(memory_example memory_example.c)\n"
            "target_link_libraries(memory_example PRIVATE rbf)\n"
        ),
    }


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
