"""Case functions for the sweep tests, importable by spawned workers and dask workers.

The workers find this module because ``tests/`` is on ``sys.path`` in the test process
(pytest's default import mode) and both the spawn start method and dask's nanny hand the
parent's ``sys.path`` to the processes they start.
"""

import uuid
from pathlib import Path

import numpy as np


def toy_rows(case):
    """Three rows of deterministic pseudo-random numbers seeded from the case params."""
    rng = np.random.default_rng([case.params["seed"], 7])
    x = rng.normal(size=3) * case.params.get("scale", 1.0)
    return [
        {"k": k, "value": x[k], "square": float(x[k] ** 2), "positive": bool(x[k] > 0)}
        for k in range(3)
    ]


def toy_rows_marked(marker_dir, case):
    """``toy_rows`` that leaves one marker file per call in ``marker_dir``."""
    Path(marker_dir, f"{case.case_id}.{uuid.uuid4().hex}").touch()
    return toy_rows(case)


def toy_rows_failing(fail_ids, case):
    """``toy_rows`` that raises for the cases in ``fail_ids``."""
    if case.case_id in fail_ids:
        raise ValueError(f"mode shift too large for {case.case_id}")
    return toy_rows(case)


def marker_counts(marker_dir):
    """Number of calls per case id recorded by ``toy_rows_marked``."""
    counts = {}
    for p in Path(marker_dir).iterdir():
        cid = p.name.rsplit(".", 1)[0]
        counts[cid] = counts.get(cid, 0) + 1
    return counts


def stage_case(variation, seed, ki, case):
    """Track a 10 Hz Table III sine on a drawn stage under a fixed integral controller.

    A fixed gain ``ki`` (V/(µm·s)) instead of ``design_for_stage``: the robust design takes
    about 10 s per process, too slow for a unit test.
    """
    from piezo_opt.closed_loop import simulate
    from piezo_opt.control.pid import DiscretePID, PIDGains
    from piezo_opt.plant.params import StageParams
    from piezo_opt.plant.stage import PiezoStage
    from piezo_opt.plant.variation import draw_stage
    from piezo_opt.signals import trajectories

    params, drawn = draw_stage(variation, StageParams(), seed, case.params["index"])
    stage = PiezoStage(params, seed=case.params["index"])
    feedback = DiscretePID(PIDGains(kp=0.0, ki=ki))
    result = simulate(stage, trajectories.sine(10.0, n_periods=2), feedback=feedback)
    return [{**drawn, **result.metrics()}]


def returns_a_dict(case):
    """A malformed case function: one dict instead of a list of rows."""
    return {"seed": case.params["seed"]}


def returns_an_array_value(case):
    """A malformed case function: a row value that is not a scalar."""
    return [{"x": np.zeros(2)}]


def toy_rows_killing(kill_ids, case):
    """``toy_rows`` that kills its own process (SIGKILL) for the cases in ``kill_ids``."""
    import os
    import signal

    if case.case_id in kill_ids:
        os.kill(os.getpid(), signal.SIGKILL)
    return toy_rows(case)


def blas_threads(case):
    """One row per OpenBLAS in the process: its thread count while the case runs."""
    from piezo_opt.blas import openblas_libraries

    return [{"lib": i, "threads": get()} for i, (get, _) in enumerate(openblas_libraries())]
