"""Cost-volume layer: dot products of descriptors along the epipolar line.

``C_net(p, d) = <P_L(p), P_R(p - d)>`` (paper's cost-volume layer; a *similarity*, higher is
better); MC-CNN's test-time *cost* is ``-C_net``. Layouts, the disparity sign
(``x_right = x_left - d``) and the match mask follow ``docs/conventions.md``:

- left-referenced: entry ``(d, y, x)`` compares left ``(y, x)`` with right ``(y, x - d)``, a match
  exists where ``x - d >= 0``;
- right-referenced: right ``(y, x)`` with left ``(y, x + d)``, a match exists where
  ``x + d <= W - 1``.

Entries without a match hold 0 (finite, meaningless) and the boolean ``match_mask`` says so.

Implementation: for each image row and each block of ``block_width`` left columns, one matrix
product of the block's descriptors (block_width, C) with the right descriptors of the window
the block can match (C, block_width + D - 1); the diagonal band of that product is the block's
(block_width, D) slice of the volume. Rows are processed in chunks written into a preallocated
output, so memory is the output plus one chunk's products, never a (B, C, D, H, W) tensor. All
operations are differentiable with respect to both descriptor maps.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from crfstereo.errors import InputError

__all__ = [
    "MCCNNCost",
    "MatchingCost",
    "StereoCostVolumes",
    "apply_border_fix",
    "cost_volume",
    "match_mask",
    "stereo_cost_volumes",
]

Reference = Literal["left", "right"]

_DEFAULT_BLOCK_WIDTH = 96
# Bytes of matrix-product output per row chunk when chunk_size is not given.
_CHUNK_BYTES = 8 * 2**20


def _check_reference(reference: str) -> None:
    if reference not in ("left", "right"):
        raise InputError(
            f"expected reference 'left' or 'right', got {reference!r}; fix the reference= option"
        )


def _check_features(left_features: torch.Tensor, right_features: torch.Tensor) -> None:
    for name, tensor in (("left_features", left_features), ("right_features", right_features)):
        if not isinstance(tensor, torch.Tensor) or tensor.ndim != 4:
            shape = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor)
            raise InputError(
                f"expected {name} of shape (B, C, H, W), got {shape}; fix by passing the "
                "network's descriptor maps"
            )
        if not tensor.is_floating_point():
            raise InputError(f"expected floating-point {name}, got {tensor.dtype}")
    if left_features.shape != right_features.shape:
        raise InputError(
            f"expected left and right descriptors of the same shape, got "
            f"{tuple(left_features.shape)} and {tuple(right_features.shape)}; fix by using a "
            "rectified pair of equal size"
        )


def _check_max_disparity(max_disparity: int) -> None:
    if isinstance(max_disparity, bool) or not isinstance(max_disparity, int) or max_disparity < 1:
        raise InputError(
            f"expected max_disparity a positive integer (the number of labels D), got "
            f"{max_disparity!r}; fix the max_disparity option"
        )


def match_mask(
    max_disparity: int,
    width: int,
    *,
    reference: Reference = "left",
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Where a match exists: ``x - d >= 0`` (left reference) or ``x + d <= W - 1`` (right).

    Returns:
        (1, D, 1, W) bool, broadcastable to (B, D, H, W).
    """
    _check_max_disparity(max_disparity)
    _check_reference(reference)
    disparity = torch.arange(max_disparity, device=device).view(1, max_disparity, 1, 1)
    column = torch.arange(width, device=device).view(1, 1, 1, width)
    if reference == "left":
        return column - disparity >= 0
    return column + disparity <= width - 1


def _left_similarity_rows(
    left_features: torch.Tensor, right_features: torch.Tensor, max_disparity: int, block_width: int
) -> torch.Tensor:
    """Left-referenced similarity of a few rows, (B, C, h, W) x 2 -> (B, h, W, D)."""
    B, C, H, W = left_features.shape
    D = max_disparity
    num_blocks = -(-W // block_width)
    padded_width = num_blocks * block_width
    window = block_width + D - 1
    # Left blocks: (B, C, H, W) -> (B, H, W', C) -> (B*H*num_blocks, block_width, C)
    left_blocks = F.pad(left_features, (0, padded_width - W)).permute(0, 2, 3, 1)
    left_blocks = left_blocks.reshape(B * H * num_blocks, block_width, C)
    # Right windows: column q of the right image sits at q + D - 1 after padding; block b's
    # window starts at padded column b * block_width.
    right_padded = F.pad(right_features, (D - 1, padded_width - W))
    # (B, C, H, D-1+W') -> (B, C, H, num_blocks, window) -> (B*H*num_blocks, C, window)
    right_windows = right_padded.unfold(3, window, block_width)
    right_windows = right_windows.permute(0, 2, 3, 1, 4).reshape(B * H * num_blocks, C, window)
    # (N, block_width, window): products of every left column with every window column.
    products = torch.bmm(left_blocks, right_windows)
    # Band: left local column i matches window column i + D - 1 - d. Reading the flattened
    # products with rows of length window + 1 puts entry (i, i + j) at (i, j).
    N = products.shape[0]
    flat = F.pad(products.reshape(N, block_width * window), (0, block_width))
    band = flat.view(N, block_width, window + 1)[:, :, :D]  # (N, block_width, D), j = D-1-d
    band = band.flip(-1)  # j -> d
    # (N, block_width, D) -> (B, H, W', D) -> (B, H, W, D)
    return band.reshape(B, H, padded_width, D)[:, :, :W]


def _left_similarity(
    left_features: torch.Tensor,
    right_features: torch.Tensor,
    max_disparity: int,
    chunk_size: int | None,
    block_width: int,
) -> torch.Tensor:
    B, C, H, W = left_features.shape
    D = max_disparity
    if chunk_size is None:
        num_blocks = -(-W // block_width)
        row_bytes = B * num_blocks * block_width * (block_width + D) * left_features.element_size()
        chunk_size = max(1, _CHUNK_BYTES // max(row_bytes, 1))
    if chunk_size >= H:
        rows = _left_similarity_rows(left_features, right_features, D, block_width)
        return rows.permute(0, 3, 1, 2).contiguous()  # (B, H, W, D) -> (B, D, H, W)
    if torch.is_grad_enabled() and (left_features.requires_grad or right_features.requires_grad):
        # Under autograd, slice assignment into one buffer would make every chunk's backward copy
        # the whole output gradient (quadratic in the number of chunks); concatenation's
        # backward only takes views.
        # torch.split (not slicing) so the inputs' backward is one concatenation as well.
        pieces = [
            _left_similarity_rows(left_rows, right_rows, D, block_width).permute(0, 3, 1, 2)
            for left_rows, right_rows in zip(
                left_features.split(chunk_size, dim=2),
                right_features.split(chunk_size, dim=2),
                strict=True,
            )
        ]  # each (B, h, W, D) -> (B, D, h, W)
        return torch.cat(pieces, dim=2)
    similarity = left_features.new_empty(B, D, H, W)
    for start in range(0, H, chunk_size):
        stop = min(H, start + chunk_size)
        rows = _left_similarity_rows(
            left_features[:, :, start:stop], right_features[:, :, start:stop], D, block_width
        )
        similarity[:, :, start:stop] = rows.permute(0, 3, 1, 2)  # (B, h, W, D) -> (B, D, h, W)
    return similarity


def cost_volume(
    left_features: torch.Tensor,
    right_features: torch.Tensor,
    max_disparity: int,
    *,
    reference: Reference = "left",
    chunk_size: int | None = None,
    block_width: int = _DEFAULT_BLOCK_WIDTH,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Similarity volume of two descriptor maps and its match mask.

    Args:
        left_features: (B, C, H, W) left descriptors (e.g. :class:`~crfstereo.cost.MCCNNFast`).
        right_features: (B, C, H, W) right descriptors.
        max_disparity: number of labels D (disparities 0 ... D-1).
        reference: ``"left"``: ``<P_L(x), P_R(x - d)>``; ``"right"``: ``<P_R(x), P_L(x + d)>``.
        chunk_size: image rows per step (None: about 8 MB of products per step, which keeps
            them in cache). Only memory and speed depend on it, never the result.
        block_width: left columns per matrix product (speed only).

    Returns:
        ``(similarity, match_mask)``: similarity (B, D, H, W), a *similarity* (higher is better;
        MC-CNN's cost is its negative), 0 where no match exists; match_mask (1, D, 1, W) bool,
        True where the match exists.

    Example:
        >>> left, right = torch.randn(1, 8, 5, 12), torch.randn(1, 8, 5, 12)
        >>> similarity, mask = cost_volume(left, right, 4)
        >>> similarity.shape, mask.shape
        (torch.Size([1, 4, 5, 12]), torch.Size([1, 4, 1, 12]))
    """
    _check_features(left_features, right_features)
    _check_max_disparity(max_disparity)
    _check_reference(reference)
    if chunk_size is not None and (isinstance(chunk_size, bool) or chunk_size < 1):
        raise InputError(f"expected chunk_size None or a positive integer, got {chunk_size!r}")
    if block_width < 1:
        raise InputError(f"expected a positive block_width, got {block_width!r}")
    B, C, H, W = left_features.shape
    mask = match_mask(max_disparity, W, reference=reference, device=left_features.device)
    if reference == "left":
        similarity = _left_similarity(
            left_features, right_features, max_disparity, chunk_size, block_width
        )
    else:
        # Mirroring both images turns "right (x) vs left (x + d)" into a left-referenced volume.
        mirrored = _left_similarity(
            right_features.flip(-1), left_features.flip(-1), max_disparity, chunk_size, block_width
        )
        similarity = mirrored.flip(-1)
    return similarity, mask


def apply_border_fix(
    volume: torch.Tensor, *, reference: Reference = "left", num_columns: int = 4
) -> torch.Tensor:
    """The original MC-CNN program's border fix (out of place, differentiable).

    Left-referenced: the last ``n`` columns are replaced by column ``W - 1 - n``;
    right-referenced: the first ``n`` by column ``n``. ``n`` is half the network's patch
    (4 for the 9x9 KITTI net, 5 for the 11x11 Middlebury net: ``MCCNNConfig.border_columns``).

    Args:
        volume: (B, D, H, W) cost or similarity.
        reference: which view the volume is referenced to.
        num_columns: n.

    Returns:
        (B, D, H, W) volume with the border columns rewritten.
    """
    _check_reference(reference)
    if volume.ndim != 4:
        raise InputError(f"expected a (B, D, H, W) volume, got shape {tuple(volume.shape)}")
    B, D, H, W = volume.shape
    n = num_columns
    if n < 0 or n >= W:
        raise InputError(
            f"expected 0 <= num_columns < W = {W}, got {n}; fix by a smaller num_columns"
        )
    if n == 0:
        return volume
    if reference == "left":
        edge = volume[..., W - 1 - n : W - n].expand(B, D, H, n)
        return torch.cat([volume[..., : W - n], edge], dim=-1)
    edge = volume[..., n : n + 1].expand(B, D, H, n)
    return torch.cat([edge, volume[..., n:]], dim=-1)


class MatchingCost(NamedTuple):
    """A matching-cost volume with both readings and its mask.

    Attributes:
        similarity: (B, D, H, W) dot products (higher is better).
        cost: (B, D, H, W) ``-similarity`` (lower is better), MC-CNN's test-time cost.
        match_mask: (1, D, 1, W) bool, True where a match exists.
        reference: ``"left"`` or ``"right"``.
    """

    similarity: torch.Tensor
    cost: torch.Tensor
    match_mask: torch.Tensor
    reference: str


class StereoCostVolumes(NamedTuple):
    """Both views' volumes from one descriptor pass (the left-right check needs both)."""

    left: MatchingCost
    right: MatchingCost


def _matching_cost(
    left_features: torch.Tensor,
    right_features: torch.Tensor,
    max_disparity: int,
    *,
    reference: Reference,
    border_columns: int,
    chunk_size: int | None,
) -> MatchingCost:
    similarity, mask = cost_volume(
        left_features, right_features, max_disparity, reference=reference, chunk_size=chunk_size
    )
    if border_columns:
        similarity = apply_border_fix(similarity, reference=reference, num_columns=border_columns)
    return MatchingCost(similarity, -similarity, mask, reference)


def stereo_cost_volumes(
    network: nn.Module,
    left: torch.Tensor,
    right: torch.Tensor,
    max_disparity: int,
    *,
    border_fix: bool = True,
    chunk_size: int | None = None,
) -> StereoCostVolumes:
    """Left- and right-referenced MC-CNN volumes from one pass of the network per image.

    Args:
        network: descriptor network, (B, C, H, W) image -> (B, F, H, W) (e.g. MCCNNFast).
        left, right: (B, C, H, W) images.
        max_disparity: number of labels D.
        border_fix: apply :func:`apply_border_fix` with ``n = network.config.border_columns``.
        chunk_size: see :func:`cost_volume`.

    Returns:
        :class:`StereoCostVolumes` with ``left`` and ``right`` :class:`MatchingCost`.
    """
    return _both_from_features(
        network, network(left), network(right), max_disparity, border_fix, chunk_size
    )


def _both_from_features(
    network: nn.Module,
    left_features: torch.Tensor,
    right_features: torch.Tensor,
    max_disparity: int,
    border_fix: bool,
    chunk_size: int | None,
) -> StereoCostVolumes:
    border_columns = _border_columns(network) if border_fix else 0
    return StereoCostVolumes(
        *(
            _matching_cost(
                left_features,
                right_features,
                max_disparity,
                reference=reference,
                border_columns=border_columns,
                chunk_size=chunk_size,
            )
            for reference in ("left", "right")
        )
    )


def _border_columns(network: nn.Module) -> int:
    config = getattr(network, "config", None)
    if config is None or not hasattr(config, "border_columns"):
        raise InputError(
            f"expected a network with config.border_columns (e.g. MCCNNFast) for the border "
            f"fix, got {type(network).__name__}; fix by border_fix=False"
        )
    return int(config.border_columns)


class MCCNNCost(nn.Module):
    """MC-CNN matching cost: descriptors of both images, then :func:`cost_volume`.

    Args:
        network: descriptor network (e.g. :class:`~crfstereo.cost.MCCNNFast`,
            :func:`~crfstereo.cost.load_mccnn`).
        border_fix: apply the original program's border fix (:func:`apply_border_fix`).
        chunk_size: see :func:`cost_volume`.

    Example:
        >>> from crfstereo.cost.mccnn import MCCNNFast
        >>> cost = MCCNNCost(MCCNNFast())
        >>> result = cost(torch.rand(1, 3, 16, 40), torch.rand(1, 3, 16, 40), 8)
        >>> result.cost.shape
        torch.Size([1, 8, 16, 40])
    """

    def __init__(
        self, network: nn.Module, *, border_fix: bool = True, chunk_size: int | None = None
    ) -> None:
        super().__init__()
        self.network = network
        self.border_fix = border_fix
        self.chunk_size = chunk_size

    def forward(
        self,
        left: torch.Tensor,
        right: torch.Tensor,
        max_disparity: int,
        *,
        reference: Reference = "left",
    ) -> MatchingCost:
        """(B, C, H, W) pair -> :class:`MatchingCost` (B, D, H, W) referenced to ``reference``."""
        _check_reference(reference)
        border_columns = _border_columns(self.network) if self.border_fix else 0
        return _matching_cost(
            self.network(left),
            self.network(right),
            max_disparity,
            reference=reference,
            border_columns=border_columns,
            chunk_size=self.chunk_size,
        )

    def both_costs(
        self, left: torch.Tensor, right: torch.Tensor, max_disparity: int, *, engine: str = "auto"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(cost_left, cost_right, match_mask_left, match_mask_right)``: the ``cost`` fields of
        :meth:`both` without the similarity volumes (what a pipeline's SGM reads).

        ``engine``: ``"numba"`` computes each dot product once for both views in one compiled
        pass (CPU, no gradients; equal to the torch path up to float32 summation order),
        ``"torch"`` is :meth:`both`, ``"auto"`` the numba pass where it applies.

        The numba pass's volumes are ``(B, D, H, W)`` views of ``(B, H, W, D)`` memory: each
        pixel's labels side by side, as the CRF's fused kernels and SGM's scan read them (a
        label-major unary costs the fused softmax a gather per pass; ``.contiguous()`` gives
        NCHW memory where that is needed).
        """
        from crfstereo.runtime._engine import resolve_engine

        left_features, right_features = self.network(left), self.network(right)
        if resolve_engine(engine, left_features, right_features, what="MCCNNCost") == "torch":
            volumes = _both_from_features(
                self.network, left_features, right_features, max_disparity, self.border_fix,
                self.chunk_size,
            )  # fmt: skip
            return (
                volumes.left.cost,
                volumes.right.cost,
                volumes.left.match_mask,
                volumes.right.match_mask,
            )
        from crfstereo.cost._numba import both_costs_kernel
        from crfstereo.runtime import numba_threads

        _check_features(left_features, right_features)
        _check_max_disparity(max_disparity)
        B, C, H, W = left_features.shape
        border_columns = _border_columns(self.network) if self.border_fix else 0
        if border_columns >= W:
            raise InputError(
                f"expected an image wider than the border fix's {border_columns} columns, got "
                f"width {W}"
            )
        # (B, C, H, W) -> (B, H, C, W): one row's channels, each over contiguous columns
        left_rows = left_features.detach().permute(0, 2, 1, 3).contiguous()
        right_rows = right_features.detach().permute(0, 2, 1, 3).contiguous()
        # pixel-major memory, seen as (B, D, H, W); the kernel writes any layout
        cost_left = left_features.new_empty(B, H, W, max_disparity).permute(0, 3, 1, 2)
        cost_right = left_features.new_empty(B, H, W, max_disparity).permute(0, 3, 1, 2)
        numba_threads()
        both_costs_kernel(
            left_rows.numpy(), right_rows.numpy(), max_disparity, border_columns,
            cost_left.numpy(), cost_right.numpy(),
        )  # fmt: skip
        device = left_features.device
        return (
            cost_left,
            cost_right,
            match_mask(max_disparity, W, reference="left", device=device),
            match_mask(max_disparity, W, reference="right", device=device),
        )

    def both(
        self, left: torch.Tensor, right: torch.Tensor, max_disparity: int
    ) -> StereoCostVolumes:
        """Both views' volumes from one descriptor pass (see :func:`stereo_cost_volumes`)."""
        return stereo_cost_volumes(
            self.network,
            left,
            right,
            max_disparity,
            border_fix=self.border_fix,
            chunk_size=self.chunk_size,
        )
