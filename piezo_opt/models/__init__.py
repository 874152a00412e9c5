"""The estimators: the RBF network, the memory feedforward and their fits to recorded runs.

They sit one floor above :mod:`piezo_opt.training` (the NLP, its solvers, the datasets and
the node-count cross-validation) and below :mod:`piezo_opt.learning`, which updates them
run to run (docs/design.md §2). :mod:`~piezo_opt.models.network` holds
:class:`RBFNetwork`, :mod:`~piezo_opt.models.memory` the memory feedforward
(:class:`MemoryRBFNetwork`, docs/design.md §9), :mod:`~piezo_opt.models.selection` its
residual-size cross-validation and :mod:`~piezo_opt.models.recorded` the fit of recorded
closed-loop runs.
"""

from piezo_opt.models.memory import MemoryRBFNetwork, MemoryTail
from piezo_opt.models.network import NotFittedError, RBFNetwork
from piezo_opt.models.selection import MemorySelection, select_memory_capacity

__all__ = [
    "MemoryRBFNetwork",
    "MemorySelection",
    "MemoryTail",
    "NotFittedError",
    "RBFNetwork",
    "select_memory_capacity",
]
