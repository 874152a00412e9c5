"""C code of the memory feedforward: its CasADi step, header, config and README parts.

:func:`memory_feedforward_function` is one sample of
:meth:`~piezo_opt.models.memory.MemoryRBFNetwork.feedforward` as a CasADi function;
:func:`memory_params_header` writes ``memory_params.h``. The other functions give
:func:`piezo_opt.codegen.generate` the memory model's parts of ``rbf_config.h``, the
README, the Makefile and ``CMakeLists.txt``.
"""

from __future__ import annotations

import math
import textwrap

import casadi as ca
import numpy as np

from piezo_opt.codegen.text import c_array, c_number, template
from piezo_opt.learning.law import DEFAULT_OUTPUT_BOUNDS, feedforward_function, scaling_vector
from piezo_opt.models.memory import MemoryRBFNetwork, tail_step_function
from piezo_opt.rbf.core import N_FEATURES, rbf_forward, unpack_theta

__all__ = [
    "MEMORY_FUNCTION",
    "memory_cmake_fields",
    "memory_config",
    "memory_feedforward_function",
    "memory_function",
    "memory_info",
    "memory_make_fields",
    "memory_params_header",
    "memory_readme",
]


#: Name of the generated memory feedforward (memory models only), file stem likewise.
MEMORY_FUNCTION = "memory_feedforward"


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
            + c_array("MEMORY_THETA", net.theta_, precision)
            + "\n"
            + c_array("MEMORY_SCALING", scaling_vector(net.scaler_), precision)
        )
    return template("memory_params.h").format(
        regressor_names=names,
        coef=c_array("MEMORY_COEF", np.asarray(tail.coef), precision),
        thresholds=c_array("MEMORY_THRESHOLDS", np.asarray(tail.thresholds_um), precision),
        tail_scaling=c_array(
            "MEMORY_TAIL_SCALING", np.asarray(tail.scaling), precision, per_line=3
        ),
        residual=residual,
    )


def memory_config(memory: MemoryRBFNetwork, precision: str, sizes: dict[str, int]) -> str:
    """Return the memory feedforward's part of ``rbf_config.h``."""
    m = len(memory.tail_.thresholds_um)
    j = 0 if memory.network_ is None else memory.network_.n_hidden
    lo, hi = memory.output_bounds
    return template("rbf_config_memory.h").format(
        n_play=m,
        n_coef=7 + 3 * m,
        n_hidden=j,
        n_theta=6 * j,
        u_min_v=c_number(lo, precision),
        u_max_v=c_number(hi, precision),
        **sizes,
    )


def memory_readme(memory: MemoryRBFNetwork, sizes: dict[str, int]) -> str:
    """Return the README's section on the memory feedforward."""
    info = memory_info(memory)
    m, j = info["n_play"], info["n_hidden"]
    lo, hi = memory.output_bounds
    residual = j > 0
    return template("README_memory.md").format(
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


def memory_info(memory: MemoryRBFNetwork) -> dict[str, int]:
    """Return ``{'n_play': m, 'n_hidden': J}`` of a fitted memory model (J = 0: tail alone)."""
    j = 0 if memory.network_ is None else int(memory.network_.n_hidden)
    return {"n_play": len(memory.tail_.thresholds_um), "n_hidden": j}


def memory_function(memory: MemoryRBFNetwork) -> ca.Function:
    """Return the ``memory_feedforward`` function of a fitted memory model."""
    info = memory_info(memory)
    net = memory.network_
    return memory_feedforward_function(
        info["n_play"],
        info["n_hidden"],
        compress=None if net is None else net.scaler_.compress,
        output_bounds=tuple(memory.output_bounds),
    )


def memory_make_fields(on: bool) -> dict[str, str]:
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


def memory_cmake_fields(on: bool) -> dict[str, str]:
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
