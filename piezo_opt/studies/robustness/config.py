"""Names and settings of the robustness study: controllers, verdicts, :class:`RobustnessConfig`."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from piezo_opt.paper import TABLE3_FREQS_HZ
from piezo_opt.plant.variation import StageVariation

__all__ = [
    "CONFUSION_CONTROLLERS",
    "CONTROLLERS",
    "FIXED_FEEDFORWARD",
    "ILC_CONTROLLER",
    "LEARNING_CONTROLLERS",
    "ONLINE_CONTROLLER",
    "PAPER_CONTROLLER",
    "RANKED_PARAMETERS",
    "REJECTED_CONTROLLER",
    "REJECTED_GAMMA",
    "VERDICT_CLASSES",
    "VERDICT_CUT",
    "VERDICT_RISE_TOL",
    "RobustnessConfig",
    "freq_key",
]


#: Table III controllers evaluated on every stage (designed once, on the nominal stage).
CONTROLLERS = ("PID", "IFF", "IFF+FB", "OfflineRBFNN+FB")


#: Rows of each unit's own network learner (filtered target, the bundle's learning filter).
ONLINE_CONTROLLER = "OnlineRBFNN+FB"

#: Rows of each unit's plain periodic ILC + feedback (the bundle's learning filter).
ILC_CONTROLLER = "ILC+FB"

#: Rows of the unit's network learner under the paper's target (highest online frequency).
PAPER_CONTROLLER = "OnlineRBFNN+FB, paper target"

#: Learning gain of the rows whose filter keeps ``Q`` but has a γ the check rejects.
REJECTED_GAMMA = 2.0

#: Rows of the unit's filtered network learner with γ = :data:`REJECTED_GAMMA`.
REJECTED_CONTROLLER = "OnlineRBFNN+FB, γ=2"

#: Learning rows at every online frequency.
LEARNING_CONTROLLERS = (ONLINE_CONTROLLER, ILC_CONTROLLER)

#: Learning rows of the confusion matrix (the highest online frequency).
CONFUSION_CONTROLLERS = (ONLINE_CONTROLLER, PAPER_CONTROLLER, REJECTED_CONTROLLER)

#: The two verdicts of a learning session, predicted and measured.
VERDICT_CLASSES = ("contracts", "diverges")

#: Measured verdict: a session contracts when its last run's e_rms is at most this fraction
#: of run 1's ...
VERDICT_CUT = 0.5

#: ... and no run's e_rms exceeds the previous run's by more than this fraction (-).
VERDICT_RISE_TOL = 0.02


#: Controllers whose feedforward is a fixed signal computed on the nominal stage → whether
#: they run with the feedback loop.
FIXED_FEEDFORWARD = {"IFF": False, "IFF+FB": True, "OfflineRBFNN+FB": True}


#: Drawn stage quantities the summary ranks by their influence on the error.
RANKED_PARAMETERS = (
    "mode_freq_hz",
    "mode_damping",
    "hysteresis_weight_scale_mean",
    "creep_gamma",
    "amplifier_bandwidth_hz",
    "load_mass_ratio",
    "stroke_um",
)


def freq_key(freq_hz: float) -> str:
    """Key of a frequency (Hz) in the study's tables, e.g. ``'100'`` or ``'0.5'``."""
    return f"{float(freq_hz):g}"


@dataclass(frozen=True)
class RobustnessConfig:
    """Settings of a robustness sweep (everything but the nominal controllers).

    Attributes
    ----------
    n_stages : int
        Perturbed stages drawn (cases).
    seed : int
        Seed of the stage draws, the nominal design and training, and the noise.
    freqs_hz : tuple of float
        Table III sine frequencies (Hz).
    variation : StageVariation
        Ranges of the stage variation.
    online_runs : int
        Runs of each unit's own online learning (0: no online variant).
    online_freqs_hz : tuple of float
        Sine frequencies (Hz) at which each unit learns online; the paper-target and γ = 2
        rows of the confusion matrix are at the highest.
    online_periods : int
        Sine periods per online run.
    online_epochs : int
        Learning epochs per online run.
    quick : bool
        Reduced nominal training (smoke runs, tests).
    """

    n_stages: int = 200
    seed: int = 0
    freqs_hz: tuple[float, ...] = TABLE3_FREQS_HZ
    variation: StageVariation = field(default_factory=StageVariation)
    online_runs: int = 10
    online_freqs_hz: tuple[float, ...] = (50.0, 100.0)
    online_periods: int = 5
    online_epochs: int = 300
    quick: bool = False

    def __post_init__(self) -> None:
        for name in ("n_stages", "online_periods", "online_epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if isinstance(self.online_runs, bool) or not isinstance(self.online_runs, int):
            raise ValueError(f"online_runs must be an integer >= 0, got {self.online_runs!r}")
        if self.online_runs < 0 or self.online_runs == 1:
            raise ValueError(
                f"online_runs must be 0 (no online variant) or >= 2, got {self.online_runs}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        for name in ("freqs_hz", "online_freqs_hz"):
            values = tuple(float(v) for v in getattr(self, name))
            if not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError(f"{name} must be finite frequencies > 0 Hz, got {values}")
            if name == "freqs_hz" and not values:
                raise ValueError("freqs_hz must hold at least one frequency (Hz)")
            object.__setattr__(self, name, values)
        if not isinstance(self.variation, StageVariation):
            raise TypeError(f"variation must be a StageVariation, got {self.variation!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON), e.g. the sweep journal's configuration."""
        data = asdict(self)
        data["variation"] = self.variation.to_dict()
        data["freqs_hz"] = list(self.freqs_hz)
        data["online_freqs_hz"] = list(self.online_freqs_hz)
        return data
