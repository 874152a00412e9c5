"""The plant: the Plant protocol (V in, µm out), the built-in piezo stage and its characterisation.

Modules:

* :mod:`~piezo_opt.plant.protocol`: the :class:`Plant` protocol (``fs`` in Hz, ``reset``,
  ``step(u) -> y``), adapters for plain functions and :func:`open_loop`;
* :mod:`~piezo_opt.plant.stage`: the built-in stage (:class:`PiezoStage`) with hysteresis,
  creep and vibration built symbolically in CasADi;
* :mod:`~piezo_opt.plant.params`: its parameters :class:`StageParams` (validation, vector
  layout);
* :mod:`~piezo_opt.plant.variation`: the spread of the parameters (:class:`StageVariation`)
  and seeded draws of perturbed stages;
* :mod:`~piezo_opt.plant.loading`: :func:`load_plant`, a user's Plant from ``'module:attr'``
  or ``'path/to/file.py:attr'``;
* :mod:`~piezo_opt.plant.characterise`: open-loop experiments on any Plant (stroke in µm,
  loop width, creep per time decade);
* :mod:`~piezo_opt.plant.hysteresis` and :mod:`~piezo_opt.plant.dynamics`: the building
  blocks (play operators and MPI model in V, zero-order-hold lags and modes), imported from
  their modules.
"""

from piezo_opt.plant.characterise import (
    LoopCharacteristics,
    creep_per_decade,
    hysteresis_loop,
    loop_width,
)
from piezo_opt.plant.loading import load_plant
from piezo_opt.plant.params import StageParams
from piezo_opt.plant.protocol import (
    FunctionPlant,
    ModelledPlant,
    OpenLoopPlant,
    Plant,
    WholeRunPlant,
    as_plant,
    input_range_v,
    open_loop,
    sensor_noise_um,
)
from piezo_opt.plant.stage import PiezoStage, StageResponse
from piezo_opt.plant.variation import StageVariation, draw_stage, draw_stages

__all__ = [
    "FunctionPlant",
    "LoopCharacteristics",
    "ModelledPlant",
    "OpenLoopPlant",
    "PiezoStage",
    "Plant",
    "StageParams",
    "StageResponse",
    "StageVariation",
    "WholeRunPlant",
    "as_plant",
    "creep_per_decade",
    "draw_stage",
    "draw_stages",
    "hysteresis_loop",
    "input_range_v",
    "load_plant",
    "loop_width",
    "open_loop",
    "sensor_noise_um",
]
