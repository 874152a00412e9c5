"""Feedback: the discrete PI(D) law, loop analysis, identification and loop design.

Modules in data-flow order: :mod:`~piezo_opt.control.pid` (the law, V per µm),
:mod:`~piezo_opt.control.loop` (bandwidth in Hz, margins),
:mod:`~piezo_opt.control.identification` (every frequency-response estimate and the loop
models fitted to them) and :mod:`~piezo_opt.control.design` (the optimiser under margin
constraints).
"""

from piezo_opt.control.design import FeedbackDesign, design_for_plant, design_for_stage, design_pid
from piezo_opt.control.identification import (
    LoopModelFit,
    estimate_frf,
    fit_loop_model,
    frequency_response,
    identify_design_models,
    resonance_hz,
)
from piezo_opt.control.loop import LoopReport, analyse_loop
from piezo_opt.control.pid import STRUCTURES, DiscretePID, PIDGains, PIDStructure, controller_tf

__all__ = [
    "STRUCTURES",
    "DiscretePID",
    "FeedbackDesign",
    "LoopModelFit",
    "LoopReport",
    "PIDGains",
    "PIDStructure",
    "analyse_loop",
    "controller_tf",
    "design_for_plant",
    "design_for_stage",
    "design_pid",
    "estimate_frf",
    "fit_loop_model",
    "frequency_response",
    "identify_design_models",
    "resonance_hz",
]
