"""Registry of dense Gaussian filter implementations sharing one signature.

Every implementation is built from features ``(B, F, H, W)`` already divided by their widths and
offers ``filter(values (B, C, H, W)) -> (B, C, H, W)``, ``filter_pixels(values (B, N, C)) ->
(B, N, C)`` (the layout mean field uses) and ``self_weight`` (the kernel's weight of a pixel on
itself, ``(B, N, 1)`` or a scalar) so that mean field can exclude the self-connection. All compute
``out_i = sum_j exp(-|f_i - f_j|^2 / 2) v_j`` with the self term ``j = i`` included:

- ``"brute-force"``: the exact ``N x N`` kernel, chunked; ``O(N^2)``, for tests and tiny images;
- ``"separable"``: exact spatial Gaussian (features must be ``(x / theta, y / theta)``), as two
  1-D convolutions truncated at 4 widths;
- ``"permutohedral"``: the permutohedral lattice (approximate; any features), blur symmetrised
  so that the filter is an exactly symmetric operator;
- ``"permutohedral-onepass"``: the same lattice blurred in one direction order (Krähenbühl's
  variant): slightly asymmetric, exact adjoint in the backward pass;
- ``"permutohedral-fp16"``, ``"permutohedral-onepass-fp16"``: the same with float16 lattice
  buffers and float32 sums (~5e-4 relative error; inputs and outputs keep their dtype); what
  the pipelines run for the other two in CPU inference (``crfstereo --lattice-buffers auto``,
  :func:`filter_with_buffers`, :func:`crfstereo.crf.mean_field.run_bilateral_filter`);
- ``"permutohedral-bf16"``, ``"permutohedral-onepass-bf16"``: bfloat16 lattice buffers with
  float32 sums (~4e-3 relative error).

The lattice filters run on an engine (``engine=`` of :func:`build_gaussian_filter`):
``"auto"`` (compiled Numba kernels on the CPU, PyTorch on CUDA), ``"numba"`` or ``"torch"``
(the reference), see :func:`crfstereo.crf.permutohedral.resolve_lattice_engine`.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Protocol

import torch
from torch import Tensor

from crfstereo.crf.brute_force import BruteForceGaussian
from crfstereo.crf.permutohedral import ENGINES, PermutohedralLattice
from crfstereo.crf.separable import SeparableGaussian
from crfstereo.errors import InputError

__all__ = [
    "ENGINES",
    "FILTERS",
    "LATTICE_BUFFERS",
    "LATTICE_FILTERS",
    "GaussianFilter",
    "build_gaussian_filter",
    "filter_with_buffers",
    "gaussian_filter",
]


class GaussianFilter(Protocol):
    """What every registered implementation provides."""

    self_weight: Tensor

    def filter(self, values: Tensor) -> Tensor: ...

    def filter_pixels(self, values: Tensor) -> Tensor: ...


FILTERS: dict[str, Callable[[Tensor], GaussianFilter]] = {
    "brute-force": BruteForceGaussian,
    "separable": SeparableGaussian,
    "permutohedral": PermutohedralLattice,
    "permutohedral-onepass": partial(PermutohedralLattice, symmetric=False),
    "permutohedral-fp16": partial(PermutohedralLattice, value_dtype=torch.float16),
    "permutohedral-onepass-fp16": partial(
        PermutohedralLattice, symmetric=False, value_dtype=torch.float16
    ),
    "permutohedral-bf16": partial(PermutohedralLattice, value_dtype=torch.bfloat16),
    "permutohedral-onepass-bf16": partial(
        PermutohedralLattice, symmetric=False, value_dtype=torch.bfloat16
    ),
}
LATTICE_FILTERS = frozenset(name for name in FILTERS if name.startswith("permutohedral"))
#: Precisions of a lattice filter's buffers, and the suffix each gives its name.
LATTICE_BUFFERS = {"float32": "", "float16": "-fp16", "bfloat16": "-bf16"}


def filter_with_buffers(name: str, buffers: str) -> str:
    """The lattice filter ``name`` with ``buffers`` (a key of :data:`LATTICE_BUFFERS`), e.g.
    ``("permutohedral", "float16") -> "permutohedral-fp16"``; other filters are returned as
    they are (they have no buffers)."""
    if buffers not in LATTICE_BUFFERS:
        raise InputError(f"expected lattice buffers in {sorted(LATTICE_BUFFERS)}, got {buffers!r}")
    if name not in LATTICE_FILTERS:
        return name
    base = name.removesuffix("-fp16").removesuffix("-bf16")
    return base + LATTICE_BUFFERS[buffers]


def build_gaussian_filter(name: str, features: Tensor, *, engine: str = "auto") -> GaussianFilter:
    """Build the filter ``name`` (see :data:`FILTERS`) from ``features`` ``(B, F, H, W)``;
    ``engine`` (in :data:`ENGINES`) applies to the lattice filters."""
    if name not in FILTERS:
        raise InputError(
            f"expected a Gaussian filter name in {sorted(FILTERS)}, got {name!r}; fix by "
            "choosing one of them"
        )
    if engine not in ENGINES:
        raise InputError(f"expected a lattice engine in {ENGINES}, got {engine!r}")
    if name in LATTICE_FILTERS:
        return FILTERS[name](features, engine=engine)
    return FILTERS[name](features)


def gaussian_filter(values: Tensor, features: Tensor, *, method: str = "permutohedral") -> Tensor:
    """Dense Gaussian filter ``(B, C, H, W) -> (B, C, H, W)`` with the implementation ``method``.

    Example:
        >>> import torch
        >>> ys, xs = torch.meshgrid(torch.arange(6.0), torch.arange(5.0), indexing="ij")
        >>> features = torch.stack([xs, ys])[None] / 2.0
        >>> values = torch.rand(1, 4, 6, 5)
        >>> exact = gaussian_filter(values, features, method="brute-force")
        >>> torch.allclose(gaussian_filter(values, features, method="separable"), exact, atol=1e-3)
        True
    """
    return build_gaussian_filter(method, features).filter(values)
