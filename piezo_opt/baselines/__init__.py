"""Model-based baselines identified from data: inverse MPI and inverse Hammerstein feedforward.

The comparison controllers of the paper's Table III, identified from measurements of a
plant (noisy, finite data, fewer operators than the truth), never from its parameters:

* :mod:`piezo_opt.baselines.mpi`: modified Prandtl–Ishlinskii model, analytic inverse,
  identification by bounded linear least squares, inverse feedforward;
* :mod:`piezo_opt.baselines.hammerstein`: static MPI followed by linear dynamics, their
  identification and the inverse feedforward;
* :mod:`piezo_opt.baselines.pipeline`: :func:`identify_baselines`, the whole pipeline on any
  Plant, giving the IFF and IFF+FB controllers;
* :mod:`piezo_opt.baselines.cli`: the ``identify`` subcommand and :func:`load_model`.
"""

from piezo_opt.baselines.cli import load_model, register_identify
from piezo_opt.baselines.hammerstein import (
    HammersteinFeedforward,
    HammersteinFit,
    HammersteinModel,
    LinearDynamics,
    LinearFit,
    estimate_frf,
    identify_hammerstein,
    identify_linear_dynamics,
)
from piezo_opt.baselines.mpi import (
    MPIFeedforward,
    MPIFit,
    MPIModel,
    check_invertible,
    identify_mpi,
    mpi_forward_step,
    mpi_inverse_step,
)
from piezo_opt.baselines.pipeline import (
    BaselineController,
    Baselines,
    dynamic_excitation,
    identify_baselines,
    static_excitation,
)

__all__ = [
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
    "dynamic_excitation",
    "estimate_frf",
    "identify_baselines",
    "identify_hammerstein",
    "identify_linear_dynamics",
    "identify_mpi",
    "load_model",
    "mpi_forward_step",
    "mpi_inverse_step",
    "register_identify",
    "static_excitation",
]
