"""The built-in stage's whole-run closed loop: stage and feedback law as one compiled step.

:meth:`PiezoStage.run_closed_loop <piezo_opt.plant.stage.PiezoStage.run_closed_loop>` runs
a whole record in one call of a compiled record loop (docs/design.md §3): the symbolic
one-sample loop of :func:`closed_loop_step` (the stage's step and the feedback law's CasADi
function), compiled once per model structure and feedback function
(:func:`closed_loop_runner`), driven by the reference, the feedforward and the unit sensor
noise of :func:`unit_noise`. ``stage`` is the built-in stage (it reads its ``n_states``,
``params``, ``run_step_function`` and ``use_compiler``; this module does not import it, which
imports this one). :func:`piezo_opt.closed_loop.simulate` takes this path on any
plant that offers ``run_closed_loop`` (:class:`~piezo_opt.plant.protocol.WholeRunPlant`).
"""

from __future__ import annotations

import functools
import hashlib
import numbers
from collections import OrderedDict
from typing import Any

import casadi as ca
import numpy as np

from piezo_opt.compiled import ChunkedRunner, memoize

__all__ = ["closed_loop_runner", "closed_loop_step", "unit_noise"]


def closed_loop_step(stage: Any, fb_fun: ca.Function) -> ca.Function:
    """Symbolic one-sample closed loop: ``(xs, w=[r, u_ff, noise], p) -> (xs_next, out)``.

    ``xs = [stage state, controller state, y_meas]``; ``out = [y_meas, y_true, u_fb, u,
    saturated]`` at the current sample.
    """
    nx = stage.n_states
    nc = fb_fun.size1_in(0)
    n_ps = stage.params.vector().size
    n_pc = fb_fun.size1_in(3)
    xs = ca.SX.sym("xs", nx + nc + 1)
    w = ca.SX.sym("w", 3)
    p = ca.SX.sym("p", n_ps + n_pc)
    x, xc, y_meas = xs[:nx], xs[nx : nx + nc], xs[nx + nc]
    r, u_ff, noise = w[0], w[1], w[2]
    xc_next, u_fb = fb_fun(xc, r - y_meas, u_ff, p[n_ps:])
    x_next, st_out = stage.run_step_function(x, ca.vertcat(u_ff + u_fb, noise), p[:n_ps])
    y_true = x[nx - 2]
    out = ca.vertcat(y_meas, y_true, u_fb, st_out[2], st_out[3])
    return ca.Function(
        "piezo_closed_loop_step",
        [xs, w, p],
        [ca.vertcat(x_next, xc_next, st_out[0]), out],
        ["xs", "w", "p"],
        ["xs_next", "out"],
    )


@functools.lru_cache(maxsize=16)
def _function_digest(fun: ca.Function) -> str:
    """SHA-256 of a serialized CasADi function (cached per function object)."""
    return hashlib.sha256(fun.serialize().encode()).hexdigest()


def closed_loop_runner(stage: Any, fb_fun: ca.Function) -> ChunkedRunner:
    """Build (once per model structure) the compiled closed-loop runner."""
    key = (stage.params.structure, _function_digest(fb_fun), stage.use_compiler)
    return memoize(
        "closed_loop",
        key,
        lambda: ChunkedRunner(closed_loop_step(stage, fb_fun), use_compiler=stage.use_compiler),
    )


_NOISE_CACHE: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
_NOISE_CACHE_SIZE = 8


def unit_noise(seed: object, n: int) -> np.ndarray:
    """Return ``default_rng(seed).standard_normal(n)``, read-only, cached for integer seeds.

    A study simulates many loops with the same seed and length; drawing the noise again
    each time cost about a tenth of a compiled run. The few most recent draws are kept.
    """
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool):
        return np.random.default_rng(seed).standard_normal(n)
    key = (int(seed), int(n))
    noise = _NOISE_CACHE.get(key)
    if noise is None:
        noise = np.random.default_rng(key[0]).standard_normal(n)
        noise.setflags(write=False)
        _NOISE_CACHE[key] = noise
        while len(_NOISE_CACHE) > _NOISE_CACHE_SIZE:
            _NOISE_CACHE.popitem(last=False)
    else:
        _NOISE_CACHE.move_to_end(key)
    return noise
