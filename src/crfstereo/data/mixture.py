"""A weighted mixture of datasets, drawn deterministically by item index.

Long training runs mix an unlimited stream of synthetic pairs with a few dozen real ones; a
:class:`torch.utils.data.ConcatDataset` would weight the parts by their lengths, so a stream of
millions of synthetic pairs would drown the real ones. :class:`MixtureDataset` instead draws item
``i`` from part ``k`` with probability ``weights[k]`` and picks the pair inside that part, both
from ``numpy.random.SeedSequence([seed, epoch, i])``: the same index of the same epoch always
gives the same pair, whatever the order of access, the worker or a resumption (the training
loop's exact resume relies on this), and each epoch (:meth:`MixtureDataset.set_epoch`, which
the loop calls) draws new pairs, so an unlimited part such as a synthetic stream is never
repeated.

Example:
    >>> from crfstereo.data import build_dataset
    >>> parts = [build_dataset("synthetic", None, num_samples=10**6, height=32, width=48,
    ...                        max_disparity=8, seed=1)]
    >>> mixture = MixtureDataset(parts, [1.0], length=5, seed=0)
    >>> len(mixture), mixture[3].name == mixture[3].name
    (5, True)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from torch.utils.data import Dataset

from crfstereo.data.sample import StereoSample
from crfstereo.errors import InputError

__all__ = ["MixtureDataset"]


class MixtureDataset(Dataset):
    """``length`` items, each from part ``k`` with probability ``weights[k]``.

    Args:
        parts: map-style datasets of :class:`StereoSample` (each non-empty).
        weights: one non-negative weight per part (normalised; at least one positive).
        length: the number of items (one training epoch).
        seed: the mixture's seed (non-negative integer).
    """

    def __init__(
        self,
        parts: Sequence[Dataset],
        weights: Sequence[float],
        *,
        length: int,
        seed: int = 0,
    ) -> None:
        if len(parts) == 0 or len(parts) != len(weights):
            raise InputError(
                f"expected one weight per part and at least one part, got {len(parts)} parts "
                f"and {len(weights)} weights"
            )
        weights = np.asarray(weights, dtype=np.float64)
        if not np.all(np.isfinite(weights)) or (weights < 0).any() or weights.sum() <= 0:
            raise InputError(
                f"expected non-negative weights with a positive sum, got {weights.tolist()}"
            )
        empty = [index for index, part in enumerate(parts) if len(part) == 0]
        if empty:
            raise InputError(f"expected non-empty parts, got empty part(s) {empty}")
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise InputError(f"expected a positive integer length, got {length!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"expected a non-negative integer seed, got {seed!r}")
        self.parts = list(parts)
        self.probabilities = weights / weights.sum()
        self.length = length
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Draw epoch ``epoch``'s items (the training loop calls this before each epoch)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def source(self, index: int) -> tuple[int, int]:
        """``(part, item within the part)`` of item ``index``, without loading it."""
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for a mixture of {self.length} items")
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, index]))
        part = int(rng.choice(len(self.parts), p=self.probabilities))
        return part, int(rng.integers(len(self.parts[part])))

    def __getitem__(self, index: int) -> StereoSample:
        part, item = self.source(index)
        return self.parts[part][item]
