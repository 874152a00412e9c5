"""The Gaussian RBF network: core maths, feature scaling and the estimator.

:mod:`~piezo_opt.rbf.core` holds the forward pass (eqs. 3 and 7), the θ layout and the
Jacobian; :mod:`~piezo_opt.rbf.scaler` the feature scaling; :mod:`~piezo_opt.rbf.network` the
:class:`RBFNetwork` estimator.
"""

from piezo_opt.rbf.core import (
    FEATURE_NAMES,
    network_jacobian,
    pack_theta,
    per_group,
    rbf_forward,
    unpack_theta,
)
from piezo_opt.rbf.network import NotFittedError, RBFNetwork
from piezo_opt.rbf.scaler import FeatureScaler

__all__ = [
    "FEATURE_NAMES",
    "FeatureScaler",
    "NotFittedError",
    "RBFNetwork",
    "network_jacobian",
    "pack_theta",
    "per_group",
    "rbf_forward",
    "unpack_theta",
]
