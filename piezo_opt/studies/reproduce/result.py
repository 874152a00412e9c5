"""What ``run_reproduce`` returns: :class:`ReproduceResult`, ``metrics.json`` by ``to_dict()``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piezo_opt.closed_loop import TrackingResult
from piezo_opt.control.design import FeedbackDesign
from piezo_opt.studies.generalisation import GeneralisationResult
from piezo_opt.studies.reproduce.noise import FreshNoiseTable
from piezo_opt.studies.reproduce.online import OnlineStudies
from piezo_opt.studies.reproduce.table3 import Table3Metrics

__all__ = [
    "ReproduceResult",
]


@dataclass(frozen=True)
class ReproduceResult:
    """Every study of ``piezo-opt reproduce`` on one plant, and the files written.

    ``to_dict()`` is ``metrics.json`` (without its ``schema_version`` and ``kind``).

    Attributes
    ----------
    table3 : Table3Metrics
        e_max, e_rms (µm) per controller and Table III frequency.
    runs : dict
        ``[controller][f"{f:g}"]`` TrackingResult of Table III (time series in µm, V).
    learning_filter : dict
        Per frequency key the learning filter's γ, Q cut-off (Hz), worst predicted
        contraction (-) and candidates tried.
    saturated_fraction : dict
        ``[controller][f"{f:g}"]`` fraction of saturated samples of Table III (-).
    online : OnlineStudies
        Figs. 8 and 9: learning curves (e_max, e_rms µm per run) and their settings.
    generalisation : GeneralisationResult
        The references absent from the training (µm, verdicts).
    fresh_noise : FreshNoiseTable
        ILC+FB with fresh noise every run beside the noise floor (µm).
    feedback : FeedbackDesign
        The designed loop (bandwidth Hz, margins dB / deg).
    loop_design : dict
        How a black-box plant's loop was identified and chosen (empty for a plant with its
        own model; then absent from ``to_dict()``).
    warnings : tuple of str
        What the numbers may show instead of the controllers (stroke, slew, saturation).
    training : dict
        The offline training report (samples, capacity curve, fits, wall times in s).
    seed : int
        Seed of every random choice.
    quick : bool
        Reduced settings.
    freqs_hz : tuple of float
        Table III frequencies (Hz).
    models : dict
        ``{row: file name}`` of the models saved in ``out_dir``.
    out_dir : pathlib.Path
        Output folder.
    figures : tuple of str
        File names of the PNG figures in ``out_dir``.
    timings_s : dict
        Wall time (s) of each phase (``prepare``, ``table3``, ``online``, ``generalisation``,
        ``figures``); not in ``metrics.json``.
    """

    table3: Table3Metrics
    runs: dict[str, dict[str, TrackingResult]]
    learning_filter: dict[str, dict[str, Any]]
    saturated_fraction: dict[str, dict[str, float]]
    online: OnlineStudies
    generalisation: GeneralisationResult
    fresh_noise: FreshNoiseTable
    feedback: FeedbackDesign
    loop_design: dict[str, Any]
    warnings: tuple[str, ...]
    training: dict[str, Any]
    seed: int
    quick: bool
    freqs_hz: tuple[float, ...]
    models: dict[str, str]
    out_dir: Path
    figures: tuple[str, ...] = ()
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def metrics_path(self) -> Path:
        """``metrics.json`` in :attr:`out_dir`."""
        return self.out_dir / "metrics.json"

    @property
    def report_path(self) -> Path:
        """``report.md`` in :attr:`out_dir`."""
        return self.out_dir / "report.md"

    def to_dict(self) -> dict[str, Any]:
        """Return the contents of ``metrics.json``: its keys, in its order."""
        out: dict[str, Any] = {
            "table3": self.table3.to_dict(),
            "learning_filter": self.learning_filter,
            "saturated_fraction": self.saturated_fraction,
            **self.online.to_dict(),
            "generalisation": self.generalisation.to_dict(),
            "table3_fresh_noise": self.fresh_noise.to_dict(),
            "feedback": self.feedback.to_dict(),
        }
        if self.loop_design:
            out["loop_design"] = self.loop_design
        out["warnings"] = list(self.warnings)
        out["training"] = self.training
        out["seed"] = self.seed
        out["quick"] = self.quick
        out["freqs_hz"] = [float(f) for f in self.freqs_hz]
        out["models"] = dict(self.models)
        return out
