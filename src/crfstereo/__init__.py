"""crfstereo: deep stereo matching with dense CRF priors (Slossberg, Wetzler & Kimmel).

MC-CNN "fast" matching cost -> dense CRF (unrolled mean field) -> SGM -> MC-CNN post-processing
-> disparity, in PyTorch. Conventions (layouts, disparity sign, cost vs. score, masks):
``docs/conventions.md``.

Example:
    >>> import torch
    >>> from crfstereo import build_pipeline
    >>> pipeline = build_pipeline("census")
    >>> left = torch.rand(1, 3, 32, 48); right = left.roll(-2, dims=-1)
    >>> pipeline(left, right, max_disparity=8).shape
    torch.Size([1, 1, 32, 48])
"""

from crfstereo import runtime as _runtime

_runtime.request_huge_pages()  # before PyTorch's first CPU allocation (crfstereo.runtime)

from crfstereo.errors import InputError  # noqa: E402
from crfstereo.pipeline import CostVolume, StereoPipeline, build_pipeline, pipeline_names  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "InputError",
    "CostVolume",
    "StereoPipeline",
    "build_pipeline",
    "pipeline_names",
    "__version__",
]
