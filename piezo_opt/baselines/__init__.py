"""Model-based baselines identified from data: inverse MPI and inverse Hammerstein feedforward.

The comparison controllers of the paper's Table III, identified from measurements of a
plant (noisy, finite data, fewer operators than the truth), never from its parameters:

* :mod:`piezo_opt.baselines.mpi`: modified Prandtl–Ishlinskii model and its analytic
  inverse;
* :mod:`piezo_opt.baselines.mpi_fit`: its identification from data by bounded linear least
  squares;
* :mod:`piezo_opt.baselines.hammerstein`: static MPI followed by linear dynamics, its inverse
  and its identification (on the frequency response of
  :func:`piezo_opt.control.frf.record_response`);
* :mod:`piezo_opt.baselines.feedforward`: the inverse-MPI and inverse-Hammerstein feedforward
  controllers;
* :mod:`piezo_opt.baselines.identification`: :func:`identify_baselines`, the whole pipeline on
  any Plant, giving the IFF and IFF+FB controllers;
* :mod:`piezo_opt.baselines.recorded`: identification from a recorded run and
  :func:`load_model`.
"""

from piezo_opt.baselines.feedforward import (
    HammersteinFeedforward,
    MPIFeedforward,
    preview_reference,
)
from piezo_opt.baselines.hammerstein import (
    HammersteinFit,
    HammersteinModel,
    LinearDynamics,
    LinearFit,
    identify_hammerstein,
    identify_linear_dynamics,
)
from piezo_opt.baselines.identification import (
    BaselineController,
    Baselines,
    dynamic_excitation,
    identify_baselines,
    static_excitation,
)
from piezo_opt.baselines.mpi import (
    MPIModel,
    check_invertible,
    default_play_thresholds,
    mpi_forward_step,
    mpi_inverse_step,
    wiped_out_index,
)
from piezo_opt.baselines.mpi_fit import MPIFit, identify_mpi, predict_delayed
from piezo_opt.baselines.recorded import MODEL_KINDS, load_model

__all__ = [
    "MODEL_KINDS",
    "BaselineController",
    "Baselines",
    "HammersteinFeedforward",
    "HammersteinFit",
    "HammersteinModel",
    "LinearDynamics",
    "LinearFit",
    "MPIFeedforward",
    "MPIFit",
    "MPIModel",
    "check_invertible",
    "default_play_thresholds",
    "dynamic_excitation",
    "identify_baselines",
    "identify_hammerstein",
    "identify_linear_dynamics",
    "identify_mpi",
    "load_model",
    "mpi_forward_step",
    "mpi_inverse_step",
    "predict_delayed",
    "preview_reference",
    "static_excitation",
    "wiped_out_index",
]
