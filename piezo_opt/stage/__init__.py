"""The default piezo stage: hysteresis, creep and vibration, symbolic in CasADi."""

from piezo_opt.stage.stage import PiezoStage, StageParams, StageResponse
from piezo_opt.stage.variation import StageVariation, draw_stage, draw_stages

__all__ = [
    "PiezoStage",
    "StageParams",
    "StageResponse",
    "StageVariation",
    "draw_stage",
    "draw_stages",
]
