"""Dense CRF: Gaussian filtering (brute force, separable, permutohedral) and mean field.

See ``docs/crf.md`` for the model, its energy-space sign, the normalisation and the measured
accuracy and speed of each filter.
"""

from crfstereo.crf.brute_force import BruteForceGaussian, brute_force_gaussian_filter
from crfstereo.crf.compatibility import (
    FullCompatibility,
    ToeplitzCompatibility,
    apply_compatibility,
    paper_compatibility,
    paper_compatibility_prior,
    toeplitz_matrix,
)
from crfstereo.crf.filtering import FILTERS, GaussianFilter, build_gaussian_filter, gaussian_filter
from crfstereo.crf.mean_field import (
    MeanFieldConfig,
    MeanFieldCRF,
    MeanFieldResult,
    appearance_features,
    cost_from_logits,
    mean_field,
    smoothness_features,
)
from crfstereo.crf.permutohedral import PermutohedralLattice, permutohedral_filter
from crfstereo.crf.separable import SeparableGaussian, separable_gaussian_filter
from crfstereo.crf.unmatched import UNMATCHED, fill_unmatched

__all__ = [
    "FILTERS",
    "UNMATCHED",
    "BruteForceGaussian",
    "FullCompatibility",
    "GaussianFilter",
    "MeanFieldCRF",
    "MeanFieldConfig",
    "MeanFieldResult",
    "PermutohedralLattice",
    "SeparableGaussian",
    "ToeplitzCompatibility",
    "appearance_features",
    "apply_compatibility",
    "brute_force_gaussian_filter",
    "build_gaussian_filter",
    "gaussian_filter",
    "fill_unmatched",
    "mean_field",
    "cost_from_logits",
    "paper_compatibility",
    "paper_compatibility_prior",
    "permutohedral_filter",
    "separable_gaussian_filter",
    "smoothness_features",
    "toeplitz_matrix",
]
