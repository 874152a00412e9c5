"""The plant: the Plant protocol (V in, µm out) and the built-in piezo stage.

The stage models hysteresis, creep and vibration symbolically in CasADi; its parameters live
in :class:`StageParams` and their spread in :class:`StageVariation`.
"""

from piezo_opt.plant.protocol import FunctionPlant, OpenLoopPlant, Plant, as_plant, open_loop
from piezo_opt.plant.stage import PiezoStage, StageParams, StageResponse
from piezo_opt.plant.variation import StageVariation, draw_stage, draw_stages

__all__ = [
    "FunctionPlant",
    "OpenLoopPlant",
    "PiezoStage",
    "Plant",
    "StageParams",
    "StageResponse",
    "StageVariation",
    "as_plant",
    "draw_stage",
    "draw_stages",
    "open_loop",
]
