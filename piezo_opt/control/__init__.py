"""Feedback: the discrete PI(D) law, loop analysis, identification and loop design.

Modules in data-flow order: :mod:`~piezo_opt.control.pid` (the law, V per µm),
:mod:`~piezo_opt.control.loop` (bandwidth in Hz, margins),
:mod:`~piezo_opt.control.identification` (every frequency-response estimate and the loop
models fitted to them), :mod:`~piezo_opt.control.design` (the optimiser under margin
constraints), :mod:`~piezo_opt.control.structures` (candidate structures over a model set)
and :mod:`~piezo_opt.control.loop_design` (the loop of a black-box plant).
"""

from piezo_opt.control.design import FeedbackDesign, design_for_stage, design_pid, stage_model_set
from piezo_opt.control.identification import (
    LoopIdentification,
    LoopModelFit,
    estimate_frf,
    fit_loop_model,
    frequency_response,
    identify_loop,
    resonance_hz,
)
from piezo_opt.control.loop import LoopReport, analyse_loop
from piezo_opt.control.loop_design import BlackBoxDesign, design_black_box, design_for_plant
from piezo_opt.control.pid import STRUCTURES, DiscretePID, PIDGains, PIDStructure, controller_tf

__all__ = [
    "STRUCTURES",
    "BlackBoxDesign",
    "DiscretePID",
    "FeedbackDesign",
    "LoopIdentification",
    "LoopModelFit",
    "LoopReport",
    "PIDGains",
    "PIDStructure",
    "analyse_loop",
    "controller_tf",
    "design_black_box",
    "design_for_plant",
    "design_for_stage",
    "design_pid",
    "estimate_frf",
    "fit_loop_model",
    "frequency_response",
    "identify_loop",
    "resonance_hz",
    "stage_model_set",
]
