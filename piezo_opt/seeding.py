"""Reproducible seeds of fresh sensor noise: one realisation per simulated run.

A simulation that stands for a measurement draws its own sensor noise on every run, as a real
sensor would; a learner that sees one realisation run after run fits it, and its error on a
realisation it never saw is what counts. :func:`run_seed` derives the seed of run ``k`` of a
session from the study's seed (``numpy.random.SeedSequence([seed, k])``): the same study seed
gives the same noise on every executor, and no two runs share a realisation.
:data:`SCORING_RUN` is the index of the run that scores a learned feedforward, which no
learning run uses.
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["SCORING_RUN", "run_seed", "scoring_seed"]

#: Run index of the scoring run (learning runs count from 1).
SCORING_RUN = 0


def run_seed(seed: int | None, run: int) -> int:
    """Return the sensor-noise seed of run ``run`` of a session seeded ``seed``.

    Parameters
    ----------
    seed : int or None
        The study's seed (≥ 0); None is 0.
    run : int
        The run's index (≥ 0): 1, 2, … for learning runs, :data:`SCORING_RUN` for scoring.

    Returns
    -------
    int
        A seed in ``[0, 2³²)``, a different one for every (seed, run).

    Raises
    ------
    ValueError
        For a negative or non-integer seed or run.
    """
    base = 0 if seed is None else seed
    for name, v in (("seed", base), ("run", run)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
    return int(np.random.SeedSequence([int(base), int(run)]).generate_state(1)[0])


def scoring_seed(seed: int | None) -> int:
    """Return the sensor-noise seed of the run that scores a session's result."""
    return run_seed(seed, SCORING_RUN)
