"""Sizes of the studies (:class:`ReproduceSettings`, :data:`QUICK`) and their progress lines."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from piezo_opt.learning.refined import REFINE_ITERATIONS
from piezo_opt.models.selection import MEMORY_CANDIDATES
from piezo_opt.training.selection import CAPACITY_CANDIDATES

__all__ = [
    "QUICK",
    "Progress",
    "ReproduceSettings",
    "say",
]

#: Receives one line of text per step of a study.
Progress = Callable[[str], None]


def say(progress: Progress | None, text: str) -> None:
    """Pass ``text`` to ``progress`` if there is one."""
    if progress is not None:
        progress(text)


@dataclass(frozen=True)
class ReproduceSettings:
    """Sizes of the studies: the full run, or :data:`QUICK` for smoke runs and tests.

    Attributes
    ----------
    static_duration_s : float
        Duration (s) of the static identification run of the baselines.
    samples_per_freq : int
        Training samples per Table III frequency.
    max_iter : int
        IPOPT iteration limit of each solve of the offline training.
    refine_iterations : int
        Filtered-learning runs per training frequency before the offline training
        (:data:`~piezo_opt.learning.refined.REFINE_ITERATIONS`).
    features : {'reference', 'output'}
        Feature source of the offline training data (docs/design.md §8).
    capacity_candidates : tuple of int
        Node counts of the cross-validation.
    capacity_compressions : tuple of str
        Feature scalings of the cross-validation (:class:`~piezo_opt.rbf.scaler.FeatureScaler`).
    cv_samples_per_freq : int
        Samples per held-out frequency of the cross-validation (an even spread of the
        training samples).
    cv_max_iter : int
        IPOPT iterations of each cross-validation fit.
    paper_hidden : int
        Nodes of the paper's network, trained beside the chosen one as its own row.
    online_runs : int
        Runs of each online learning study.
    online_epochs : int
        Learning epochs per online run.
    online_periods : int
        Periods of the trajectories of Figs. 8 and 9.
    memory_candidates : tuple of int
        Residual node counts of the memory feedforward's cross-validation (0: its tail
        alone; :func:`~piezo_opt.models.selection.select_memory_capacity`).
    online_hidden : tuple of int
        Candidate node counts of the network online learning re-fits on a trajectory
        (filtered target; the learner keeps the one whose least-squares fit costs the least
        tracking error, see :class:`~piezo_opt.learning.learner.RunToRunLearner`): at 100 Hz
        one period must carry the 21st harmonic, where the built-in stage's 2.1 kHz mode
        sits (docs/design.md §8).
    """

    static_duration_s: float = 4.0
    samples_per_freq: int = 2000
    max_iter: int = 150
    refine_iterations: int = REFINE_ITERATIONS
    features: str = "reference"
    capacity_candidates: tuple[int, ...] = CAPACITY_CANDIDATES
    capacity_compressions: tuple[str, ...] = ("asinh",)
    cv_samples_per_freq: int = 250
    cv_max_iter: int = 60
    paper_hidden: int = 15
    memory_candidates: tuple[int, ...] = MEMORY_CANDIDATES
    online_runs: int = 10
    online_epochs: int = 300
    online_periods: int = 5
    online_hidden: tuple[int, ...] = (15, 30, 60, 90)

    @staticmethod
    def of(quick: bool) -> ReproduceSettings:
        """Return the settings of quick mode (:data:`QUICK`) or of the full run."""
        return QUICK if quick else ReproduceSettings()


#: Settings of quick mode.
QUICK = ReproduceSettings(
    static_duration_s=2.0,
    samples_per_freq=1000,
    max_iter=40,
    capacity_candidates=(7, 15),
    cv_samples_per_freq=100,
    cv_max_iter=20,
    memory_candidates=(0, 7),
    online_runs=4,
    online_epochs=100,
    online_periods=3,
    online_hidden=(15, 60),
)
