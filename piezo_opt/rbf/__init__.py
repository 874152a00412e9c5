"""The Gaussian RBF network's maths: forward pass, θ layout, Jacobian and feature scaling.

:mod:`~piezo_opt.rbf.core` holds the forward pass (eqs. 3 and 7), the θ layout and the
Jacobian; :mod:`~piezo_opt.rbf.scaler` the feature scaling. The estimator
:class:`~piezo_opt.models.network.RBFNetwork` sits above :mod:`piezo_opt.training` and is
imported from :mod:`piezo_opt.models.network` (docs/design.md §2).
"""

from piezo_opt.rbf.core import (
    FEATURE_NAMES,
    network_jacobian,
    pack_theta,
    per_group,
    rbf_forward,
    unpack_theta,
)
from piezo_opt.rbf.scaler import FeatureScaler

__all__ = [
    "FEATURE_NAMES",
    "FeatureScaler",
    "network_jacobian",
    "pack_theta",
    "per_group",
    "rbf_forward",
    "unpack_theta",
]
