"""The result of a feedback loop design: gains, figures and their JSON file.

:class:`FeedbackDesign` is what :func:`~piezo_opt.control.design.design_pid`,
:func:`~piezo_opt.control.design.design_over_variation` and the black-box design
(:mod:`piezo_opt.control.loop_design`) return; ``piezo-opt design-pid`` saves it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from piezo_opt.control.loop import LoopReport
from piezo_opt.control.pid import STRUCTURES, DiscretePID, PIDGains
from piezo_opt.io import json_ready, load_json, write_json
from piezo_opt.validation import check_fields, check_number

__all__ = [
    "FEEDBACK_DESIGN_KIND",
    "VARIATION_STRUCTURES",
    "FeedbackDesign",
]

#: ``kind`` of a saved :class:`FeedbackDesign` file.
FEEDBACK_DESIGN_KIND = "feedback_design"

#: Structures :func:`~piezo_opt.control.design.design_over_variation` accepts (those without a
#: parallel damping loop).
VARIATION_STRUCTURES: tuple[str, ...] = ("i", "pi", "pi_lowpass", "pi_notch", "pi_notch_lowpass")


@dataclass(frozen=True)
class FeedbackDesign:
    """Result of a loop design: gains and figures.

    Returned by :func:`~piezo_opt.control.design.design_pid` and
    :func:`~piezo_opt.control.design.design_over_variation`; the figures are
    python-control's (:func:`~piezo_opt.control.loop.analyse_loop`).

    Attributes
    ----------
    gains : PIDGains
        Designed controller.
    structure : str
        Structure name (one of :data:`STRUCTURES` for :func:`design_pid`, of
        :data:`VARIATION_STRUCTURES` for :func:`design_over_variation`).
    bandwidth_hz, gain_margin_db, phase_margin_deg, sensitivity_peak_db, crossover_hz : float
        Figures on the nominal model (first model) [Hz, dB, deg, dB, Hz].
    worst_bandwidth_hz, worst_gain_margin_db, worst_phase_margin_deg : float
        Worst case (minimum) over all models [Hz, dB, deg].
    worst_sensitivity_peak_db : float
        Worst case (maximum) |S| peak over all models [dB].
    stable : bool
        Closed loop stable on every model.
    reports : tuple of LoopReport
        Per-model reports: for :func:`design_pid` in the order of the models passed, for
        :func:`design_over_variation` the nominal model and the set's binding models.

    """

    gains: PIDGains
    structure: str
    bandwidth_hz: float
    gain_margin_db: float
    phase_margin_deg: float
    sensitivity_peak_db: float
    crossover_hz: float
    worst_bandwidth_hz: float
    worst_gain_margin_db: float
    worst_phase_margin_deg: float
    worst_sensitivity_peak_db: float
    stable: bool
    reports: tuple[LoopReport, ...]

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dictionary (plain floats; non-finite numbers become ``None``)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "gains":
                out[f.name] = value.to_dict()
            elif f.name == "reports":
                out[f.name] = [r.to_dict() for r in value]
            else:
                out[f.name] = json_ready(value)
        return out

    @classmethod
    def from_reports(
        cls, gains: PIDGains, structure: str, reports: tuple[LoopReport, ...]
    ) -> FeedbackDesign:
        """Assemble a design from its python-control reports (nominal model first).

        The figures are the nominal report's; the ``worst_*`` figures are the minimum (the
        |S| peak: the maximum) over all reports; ``stable`` says whether every loop is.
        """
        nominal = reports[0]
        return cls(
            gains=gains,
            structure=structure,
            bandwidth_hz=nominal.bandwidth_hz,
            gain_margin_db=nominal.gain_margin_db,
            phase_margin_deg=nominal.phase_margin_deg,
            sensitivity_peak_db=nominal.sensitivity_peak_db,
            crossover_hz=nominal.crossover_hz,
            worst_bandwidth_hz=min(r.bandwidth_hz for r in reports),
            worst_gain_margin_db=min(r.gain_margin_db for r in reports),
            worst_phase_margin_deg=min(r.phase_margin_deg for r in reports),
            worst_sensitivity_peak_db=max(r.sensitivity_peak_db for r in reports),
            stable=all(r.stable for r in reports),
            reports=reports,
        )

    def controller(self, *, anti_windup: bool = True) -> DiscretePID:
        """Return a new :class:`DiscretePID` with the designed gains."""
        return DiscretePID(self.gains, anti_windup=anti_windup)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeedbackDesign:
        """Rebuild a design from :meth:`to_dict` output.

        Every field must be present (and no other): ``gains`` as for
        :meth:`PIDGains.from_dict`, ``structure`` one of :data:`STRUCTURES` or
        :data:`VARIATION_STRUCTURES`, the figures
        finite numbers or ``None`` (a non-finite figure, loaded as NaN), ``stable`` a boolean
        and ``reports`` a non-empty list of :meth:`LoopReport.from_dict` dictionaries.

        Raises
        ------
        ValueError
            Naming the missing, unknown or invalid field.

        """
        names = [f.name for f in fields(cls)]
        check_fields("FeedbackDesign", data, names)
        values: dict[str, Any] = {"gains": PIDGains.from_dict(data["gains"])}
        known = dict.fromkeys(STRUCTURES + VARIATION_STRUCTURES)
        if data["structure"] not in known:
            raise ValueError(
                f"FeedbackDesign.structure must be one of {', '.join(known)}, "
                f"got {data['structure']!r}"
            )
        values["structure"] = data["structure"]
        if not isinstance(data["stable"], bool):
            raise ValueError(f"FeedbackDesign.stable must be true or false, got {data['stable']!r}")
        values["stable"] = data["stable"]
        reports = data["reports"]
        if not isinstance(reports, list) or not reports:
            raise ValueError(f"FeedbackDesign.reports must be a non-empty list, got {reports!r}")
        values["reports"] = tuple(LoopReport.from_dict(r) for r in reports)
        for name in names:
            if name not in values:
                number = check_number("FeedbackDesign", name, data[name], optional=True)
                values[name] = math.nan if number is None else number
        return cls(**values)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the design as JSON (kind ``'feedback_design'``, schema version), atomically."""
        return write_json(path, self.to_dict(), kind=FEEDBACK_DESIGN_KIND)

    @classmethod
    def load(cls, path: str | os.PathLike) -> FeedbackDesign:
        """Read a design written by :meth:`save` (or ``piezo-opt design-pid``).

        Raises
        ------
        ValueError
            If the file is not JSON, has another schema version or kind, or an invalid or
            missing field; the message names the file and the problem.
        OSError
            If the file cannot be read.

        """

        def build(data: dict[str, Any]) -> FeedbackDesign:
            data.pop("schema_version")
            data.pop("kind")
            return cls.from_dict(data)

        return load_json(
            path,
            FEEDBACK_DESIGN_KIND,
            build,
            what="a feedback design",
            writer="`piezo-opt design-pid`",
        )
