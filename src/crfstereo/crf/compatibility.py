"""Label compatibility ``mu(l, l')`` of the dense CRF, applied over the label axis.

The compatibility transform of mean field is ``pairwise(l) = sum_l' mu(l, l') message(l')`` in
energy space (see ``docs/conventions.md``, "Mean-field sign"): a **negative** ``mu(l, l')`` lowers
the energy of label ``l`` next to pixels that hold ``l'``, i.e. it attracts. The paper's
initialisation ``mu(i, j) = -1 + 0.2 |i - j|`` for ``|i - j| <= 4`` (else 0) is non-positive and
strongest on the diagonal, so it makes neighbours agree (a truncated-linear smoothness prior).

Two parameterisations, both ``nn.Module`` with ``forward(message (..., D)) -> (..., D)``:

- :class:`FullCompatibility`: a free ``(D, D)`` matrix (the paper's), applied as a matmul;
- :class:`ToeplitzCompatibility`: ``mu(i, j) = prior(|i - j|)`` for ``|i - j| <= max_offset``,
  else 0, shared over all labels (any ``D``), applied as a banded 1-D convolution over labels.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from crfstereo.errors import InputError

__all__ = [
    "FullCompatibility",
    "ToeplitzCompatibility",
    "apply_compatibility",
    "paper_compatibility",
    "paper_compatibility_prior",
    "toeplitz_matrix",
]


def paper_compatibility_prior(max_offset: int = 4, *, dtype=torch.float32, device=None) -> Tensor:
    """``prior(k) = -1 + 0.2 k`` for ``k = 0 … max_offset`` (the paper's rule, 0 from ``k = 5``)."""
    offsets = torch.arange(max_offset + 1, dtype=dtype, device=device)
    return torch.where(offsets <= 4, -1.0 + 0.2 * offsets, torch.zeros_like(offsets))


def toeplitz_matrix(prior: Tensor, num_labels: int) -> Tensor:
    """``(K + 1,)`` prior by label difference -> symmetric banded ``(D, D)`` matrix."""
    K = prior.shape[0] - 1
    labels = torch.arange(num_labels, device=prior.device)
    difference = (labels[:, None] - labels[None, :]).abs()  # (D, D)
    values = prior[difference.clamp(max=K)]
    return torch.where(difference <= K, values, torch.zeros_like(values))


def paper_compatibility(num_labels: int, *, dtype=torch.float32, device=None) -> Tensor:
    """The paper's ``(D, D)`` initialisation ``mu(i, j) = -1 + 0.2 |i - j|`` for ``|i - j| <= 4``,
    else 0 (DESIGN.md section 3), in energy space (negative = attract).

    Example:
        >>> paper_compatibility(6)[0]
        tensor([-1.0000, -0.8000, -0.6000, -0.4000, -0.2000,  0.0000])
    """
    if num_labels < 1:
        raise InputError(f"expected num_labels >= 1, got {num_labels}")
    return toeplitz_matrix(paper_compatibility_prior(4, dtype=dtype, device=device), num_labels)


def apply_compatibility(message: Tensor, compatibility: Tensor) -> Tensor:
    """``pairwise(..., l) = sum_l' mu(l, l') message(..., l')`` for a ``(D, D)`` matrix ``mu``."""
    D = message.shape[-1]
    if compatibility.shape != (D, D):
        raise InputError(
            f"expected a ({D}, {D}) compatibility matrix for {D} labels, got "
            f"{tuple(compatibility.shape)}"
        )
    return message @ compatibility.transpose(0, 1)


def banded_compatibility(message: Tensor, prior: Tensor, *, block: int = 32) -> Tensor:
    """Apply the Toeplitz compatibility of ``prior`` ``(K + 1,)`` to ``message`` ``(..., D)``.

    A 1-D convolution over the label axis with the symmetric kernel ``prior(|k|)``, zero beyond
    the label range, computed block by block as small matmuls (``block`` output labels against
    ``block + 2K`` input labels): ``O(D (block + 2K))`` per pixel instead of ``O(D^2)``.
    """
    D = message.shape[-1]
    K = prior.shape[0] - 1
    if D <= block + 2 * K:
        return message @ toeplitz_matrix(prior, D).to(message.dtype)
    matrix = toeplitz_matrix(prior, D).to(message.dtype)
    outputs = []
    for start in range(0, D, block):
        stop = min(D, start + block)
        low, high = max(0, start - K), min(D, stop + K)
        outputs.append(message[..., low:high] @ matrix[low:high, start:stop])
    return torch.cat(outputs, -1)


class FullCompatibility(nn.Module):
    """A learnable ``(D, D)`` compatibility, initialised by the paper's rule."""

    def __init__(self, num_labels: int, *, initial: Tensor | None = None) -> None:
        super().__init__()
        matrix = paper_compatibility(num_labels) if initial is None else initial.clone()
        if matrix.shape != (num_labels, num_labels):
            raise InputError(
                f"expected an initial ({num_labels}, {num_labels}) matrix, got "
                f"{tuple(matrix.shape)}"
            )
        self.num_labels = num_labels
        self.matrix = nn.Parameter(matrix.float())

    def as_matrix(self, num_labels: int | None = None) -> Tensor:
        return self.matrix

    def forward(self, message: Tensor) -> Tensor:
        """``(..., D)`` -> ``(..., D)``."""
        return apply_compatibility(message, self.matrix.to(message.dtype))


class ToeplitzCompatibility(nn.Module):
    """``mu(i, j) = prior(|i - j|)`` for ``|i - j| <= max_offset`` else 0, one prior for all
    labels (works for any number of labels, so it transfers across ``D``).

    Args:
        max_offset: ``K``, the band half-width; the prior has ``K + 1`` learnable entries,
            initialised by the paper's rule (``-1 + 0.2 k`` up to 4, 0 beyond).
    """

    def __init__(self, max_offset: int = 4, *, initial: Tensor | None = None) -> None:
        super().__init__()
        if max_offset < 0:
            raise InputError(f"expected max_offset >= 0, got {max_offset}")
        prior = paper_compatibility_prior(max_offset) if initial is None else initial.clone()
        if prior.shape != (max_offset + 1,):
            raise InputError(
                f"expected an initial prior of shape ({max_offset + 1},), got {tuple(prior.shape)}"
            )
        self.max_offset = max_offset
        self.prior = nn.Parameter(prior.float())

    def as_matrix(self, num_labels: int) -> Tensor:
        """The equivalent ``(D, D)`` matrix."""
        return toeplitz_matrix(self.prior, num_labels)

    def forward(self, message: Tensor) -> Tensor:
        """``(..., D)`` -> ``(..., D)``."""
        return banded_compatibility(message, self.prior.to(message.dtype))
