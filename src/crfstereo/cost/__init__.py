"""Matching cost: MC-CNN fast network, cost-volume layer, Torch7 reader and weight registry.

See ``docs/conventions.md`` for layouts and the cost / similarity distinction.
"""

from crfstereo.cost.cost_volume import (
    MatchingCost,
    MCCNNCost,
    StereoCostVolumes,
    apply_border_fix,
    cost_volume,
    match_mask,
    stereo_cost_volumes,
)
from crfstereo.cost.mccnn import MCCNNConfig, MCCNNFast, mccnn_descriptors, normalize_grey, to_grey
from crfstereo.cost.weights import list_weights, load_mccnn, save_mccnn

__all__ = [
    "MCCNNConfig",
    "MCCNNCost",
    "MCCNNFast",
    "MatchingCost",
    "StereoCostVolumes",
    "apply_border_fix",
    "cost_volume",
    "list_weights",
    "load_mccnn",
    "match_mask",
    "mccnn_descriptors",
    "normalize_grey",
    "save_mccnn",
    "stereo_cost_volumes",
    "to_grey",
]

# The classical census cost (crfstereo.cost.classical) is written by another engineer; it joins
# the public surface once present.
try:  # pragma: no cover - depends on the integrator's module
    from crfstereo.cost import classical as classical  # noqa: F401
except ImportError:  # pragma: no cover
    pass
