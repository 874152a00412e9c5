"""The default piezo stage: hysteresis, creep and vibration, symbolic in CasADi."""

from piezo_opt.stage.stage import PiezoStage, StageParams, StageResponse

__all__ = ["PiezoStage", "StageParams", "StageResponse"]
