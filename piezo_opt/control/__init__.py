"""Feedback: the discrete PI(D) law, loop analysis, identification and loop design.

Modules in data-flow order: :mod:`~piezo_opt.control.discretise` (prewarped Tustin),
:mod:`~piezo_opt.control.pid` (the law, V per µm),
:mod:`~piezo_opt.control.frequency` (grids, frequency responses, bandwidth from a grid),
:mod:`~piezo_opt.control.loop` (bandwidth in Hz, margins),
:mod:`~piezo_opt.control.frf` (the frequency-response measurement and its one estimator),
:mod:`~piezo_opt.control.loop_model` (the loop models fitted to a response),
:mod:`~piezo_opt.control.identification` (the experiments and model set of a black-box
plant), :mod:`~piezo_opt.control.design` (the optimiser under margin
constraints), :mod:`~piezo_opt.control.structures` (candidate structures over a model set)
and :mod:`~piezo_opt.control.loop_design` (the loop of a black-box plant).
"""

from piezo_opt.control.design import FeedbackDesign, design_for_stage, design_pid, stage_model_set
from piezo_opt.control.frf import (
    MeasuredResponse,
    measure_response,
    periodic_response,
    record_response,
    resonance_hz,
)
from piezo_opt.control.identification import LoopIdentification, identify_loop
from piezo_opt.control.loop import LoopReport, analyse_loop
from piezo_opt.control.loop_design import BlackBoxDesign, design_black_box, design_for_plant
from piezo_opt.control.loop_model import LoopModelFit, fit_loop_model
from piezo_opt.control.pid import STRUCTURES, DiscretePID, PIDGains, PIDStructure, controller_tf

__all__ = [
    "STRUCTURES",
    "BlackBoxDesign",
    "DiscretePID",
    "FeedbackDesign",
    "LoopIdentification",
    "LoopModelFit",
    "LoopReport",
    "MeasuredResponse",
    "PIDGains",
    "PIDStructure",
    "analyse_loop",
    "controller_tf",
    "design_black_box",
    "design_for_plant",
    "design_for_stage",
    "design_pid",
    "fit_loop_model",
    "identify_loop",
    "measure_response",
    "periodic_response",
    "record_response",
    "resonance_hz",
    "stage_model_set",
]
