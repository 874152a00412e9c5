"""CasADi functions as C source, and the rewrites of that source.

:func:`write_function` writes ``<name>.c/.h`` of a CasADi function with the precision's
types; the source is then rewritten without changing its arithmetic: ``fmin``/``fmax``
as comparisons (:func:`piezo_opt.toolchain.inline_minmax`), inputs read from their
argument arrays at each use, the statements after the first output's last store hoisted
to their operands and, for float, ``f``-suffixed literals and ``rbf_float_math.h``.
:func:`guarded_entry` makes the update law's entry point keep θ over a rejected step.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import casadi as ca

from piezo_opt.codegen.text import template, write_text
from piezo_opt.toolchain import inline_minmax

__all__ = [
    "PRAGMA",
    "float_literals",
    "float_math_header",
    "guarded_entry",
    "header_sizes",
    "write_function",
]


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


#: First lines of every generated ``.c`` file: CasADi's fixed calling convention leaves
#: some arguments unused.
PRAGMA = '#if defined(__GNUC__)\n#pragma GCC diagnostic ignored "-Wunused-parameter"\n#endif\n'


def write_function(fun: ca.Function, out_dir: Path, precision: str) -> None:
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
        source = float_literals(source)
    write_text(c_file, PRAGMA + source)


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


def guarded_entry(source: str, name: str, n_theta: int) -> str:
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


def float_literals(source: str) -> str:
    """Give the numeric literals of the generated statements an ``f`` suffix.

    CasADi writes constants such as ``(2.*a07)``; with ``casadi_real = float`` a double
    literal promotes the operation to double (two conversions per operation).
    """
    lines = source.splitlines()
    for i, line in enumerate(lines):
        if _ASSIGNMENT.match(line):
            lines[i] = _LITERAL.sub(lambda m: m.group(1) + "f", line)
    return "\n".join(lines) + "\n"


def float_math_header() -> str:
    """Return ``rbf_float_math.h``: a macro per math call, mapping it to its float version."""
    defines = []
    for name, fname in _FLOAT_MATH.items():
        args = "x, y" if name in _TWO_ARGS else "x"
        defines.append(f"#define {name}({args}) {fname}({args})")
    return template("rbf_float_math.h").format(defines="\n".join(defines))


def header_sizes(out_dir: Path, name: str) -> dict[str, int]:
    """Return the static sizes ``sz_arg``, ``sz_res``, ``sz_iw``, ``sz_w`` of ``<name>.h``."""
    text = (out_dir / f"{name}.h").read_text()
    sizes = {}
    for key in ("ARG", "RES", "IW", "W"):
        m = re.search(rf"#define {name}_SZ_{key} (\d+)", text)
        if m is None:
            raise RuntimeError(f"{name}.h has no {name}_SZ_{key}")
        sizes[f"sz_{key.lower()}"] = int(m.group(1))
    return sizes
