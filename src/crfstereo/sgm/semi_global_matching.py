"""Semi-Global Matching (Hirschmüller 2008) on any matching-cost volume.

Two penalty models share one dynamic program:

* :class:`ConstantPenalties` — the classical SGM: ``P1`` for a one-label step, ``P2`` for any
  larger jump, the same at every pixel (Hirschmüller; CNES libsgm with constant penalties).
* :class:`MCCNNPenalties` — the image-adaptive penalties of MC-CNN's ``sgm2`` kernel (Žbontar &
  LeCun): ``P1``/``P2`` shrink by ``Q1`` (one image edge) or ``Q1·Q2`` (edges in both images), and
  the downward (upward) pass divides the ``d-1 -> d`` (``d+1 -> d``) step by ``V``.

For each path direction ``r`` (a step ``(dy, dx)``; the predecessor of pixel ``p`` is ``p - r``)::

    L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d-1) + P1', L_r(p-r, d+1) + P1',
                              min_k L_r(p-r, k) + P2') - min_k L_r(p-r, k)

with ``L_r = C`` on the first pixel of every path; the result is the sum (or mean) over the
directions. Entries without a match (``match_mask`` False) are skipped by every minimum, exactly as
NaN-ignoring minima would skip the original program's NaN entries; internally they hold a large
finite value, and in the output they hold the input cost (finite and meaningless, see
``docs/conventions.md``).

The scan is vectorised over the axis perpendicular to the path and over disparities: the loop runs
only along the path (``W`` steps for horizontal and diagonal paths, ``H`` for vertical ones).
Without gradients it writes in place into one preallocated ``(B, H, W, D)`` buffer; with gradients
it builds the result from out-of-place ops so autograd can train through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from crfstereo.checks import check_broadcastable
from crfstereo.errors import InputError
from crfstereo.runtime._engine import resolve_engine

__all__ = [
    "ConstantPenalties",
    "MCCNNPenalties",
    "MCCNN_DIRECTIONS",
    "EIGHT_DIRECTIONS",
    "semi_global_matching",
    "SemiGlobalMatching",
]

#: MC-CNN's four passes, in the order the original program accumulates them: → ← ↓ ↑.
MCCNN_DIRECTIONS: tuple[tuple[int, int], ...] = ((0, 1), (0, -1), (1, 0), (-1, 0))
#: The classical eight directions ``(dy, dx)``, in CNES libsgm's customary order.
EIGHT_DIRECTIONS: tuple[tuple[int, int], ...] = (
    (0, 1),
    (1, 0),
    (1, 1),
    (1, -1),
    (0, -1),
    (-1, 0),
    (-1, -1),
    (-1, 1),
)

# Stands in for "no match" inside the recursion: any finite cost plus any penalty stays far
# below it, so every minimum skips it, and sums of eight of them stay finite in float32.
_NO_MATCH = 1e30
# Paths of the compiled scan that advance in lockstep (vertical and diagonal directions).
_PATH_GROUP = 16


@dataclass(frozen=True)
class ConstantPenalties:
    """Classical SGM penalties, the same at every pixel and direction.

    Attributes:
        p1: penalty for a one-label change between neighbours along a path.
        p2: penalty for any larger change (``p2 >= p1`` is customary, not required).
    """

    p1: float
    p2: float


@dataclass(frozen=True)
class MCCNNPenalties:
    """MC-CNN's image-adaptive penalties (the ``sgm2`` kernel of the original program).

    With ``D1 = |I1(p) - I1(p - r)|`` and ``D2 = |I2(q) - I2(q - r)|`` (``q`` the matching pixel of
    ``p`` at disparity ``d`` in the other image; ``D2 = outside_difference`` when ``q`` or ``q - r``
    leaves the image): both ``< d_threshold`` -> ``(p1, p2)``; both ``> d_threshold`` ->
    ``(p1, p2) / (q1 q2)``; otherwise ``(p1, p2) / q1``. In the downward pass (``r = (1, 0)``) the
    ``d-1 -> d`` step costs ``P1 / v``; in the upward pass the ``d+1 -> d`` step does.

    Attributes:
        p1: ``pi1``.
        p2: ``pi2`` exactly as the kernel uses it (the program prints ``pi1 * pi2`` instead; see
            ``crfstereo.postprocess.presets``).
        q1: ``sgm_q1``.
        q2: ``sgm_q2`` (the kernel divides by ``q1 * q2`` where both images have an edge).
        v: ``alpha1``.
        d_threshold: ``tau_so``, in units of the normalised grey image (image standard deviations).
        outside_difference: ``D2`` used when the other image's pixels leave the image (10).
        right_view_images: which images the right-referenced pass reads. ``"original"``: like the
            original program, ``D1`` from the left image at ``p`` and ``D2`` from the right image at
            ``p + d`` (the kernel is called with the same two images for both views);
            ``"consistent"``: ``D1`` from the right image at ``p``, ``D2`` from the left at
            ``p + d``.
    """

    p1: float
    p2: float
    q1: float
    q2: float
    v: float
    d_threshold: float
    outside_difference: float = 10.0
    right_view_images: str = "original"


def _resolve_directions(directions: int | Sequence[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
    if isinstance(directions, int) and not isinstance(directions, bool):
        if directions == 4:
            return MCCNN_DIRECTIONS
        if directions == 8:
            return EIGHT_DIRECTIONS
        raise InputError(
            f"expected directions 4 or 8, got {directions}; fix by passing 4 (→ ← ↓ ↑), 8, or a "
            "sequence of (dy, dx) steps"
        )
    resolved = tuple((int(dy), int(dx)) for dy, dx in directions)
    for dy, dx in resolved:
        if dy not in (-1, 0, 1) or dx not in (-1, 0, 1) or (dy, dx) == (0, 0):
            raise InputError(
                f"expected (dy, dx) steps with entries in -1, 0, 1, not both 0, got {(dy, dx)}; "
                "fix by passing steps such as (0, 1) for a left-to-right pass"
            )
    if not resolved:
        raise InputError("expected at least one direction, got none; fix by passing 4 or 8")
    return resolved


def _check_inputs(
    cost: torch.Tensor,
    match_mask: torch.Tensor | None,
    left_grey: torch.Tensor | None,
    right_grey: torch.Tensor | None,
    penalties: object,
    reference: str,
    reduction: str,
) -> None:
    if not isinstance(cost, torch.Tensor) or cost.dim() != 4:
        shape = tuple(cost.shape) if isinstance(cost, torch.Tensor) else type(cost).__name__
        raise InputError(
            f"expected a cost volume of shape (B, D, H, W), got {shape}; fix by adding the batch "
            "dimension with cost.unsqueeze(0)"
        )
    if not cost.is_floating_point():
        raise InputError(f"expected a floating-point cost volume, got {cost.dtype}")
    B, D, H, W = cost.shape
    if match_mask is not None:
        if match_mask.dtype != torch.bool:
            raise InputError(
                f"expected a bool match mask (True = a match exists), got {match_mask.dtype}; "
                "fix by passing mask.bool()"
            )
        check_broadcastable(match_mask, cost.shape, "a match mask broadcastable to the cost")
    if reference not in ("left", "right"):
        raise InputError(f"expected reference 'left' or 'right', got {reference!r}")
    if reduction not in ("sum", "mean"):
        raise InputError(f"expected reduction 'sum' or 'mean', got {reduction!r}")
    if isinstance(penalties, MCCNNPenalties):
        for name, image in (("left_grey", left_grey), ("right_grey", right_grey)):
            if image is None:
                raise InputError(
                    f"expected {name} for MCCNNPenalties (its penalties read both images), got "
                    "None; fix by passing crfstereo.cost.mccnn.normalize_grey(image)"
                )
            if image.shape not in ((B, 1, H, W), (1, 1, H, W)):
                raise InputError(
                    f"expected {name} of shape ({B}, 1, {H}, {W}), got {tuple(image.shape)}"
                )
        if penalties.right_view_images not in ("original", "consistent"):
            raise InputError(
                "expected right_view_images 'original' or 'consistent', got "
                f"{penalties.right_view_images!r}"
            )
    elif not isinstance(penalties, ConstantPenalties):
        raise InputError(
            f"expected ConstantPenalties or MCCNNPenalties, got {type(penalties).__name__}"
        )


def _penalty_tables(
    penalties: MCCNNPenalties, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(P1, P2, P1 / V)``, each ``(3,)`` per edge class (0: no edge in either image, 1: edges
    in both, 2: otherwise), divided in ``dtype`` exactly as the original kernel divides them."""

    def scalar(value: float) -> torch.Tensor:
        return torch.tensor(value, dtype=dtype, device=device)

    pi1, pi2, q1, q2 = (scalar(v) for v in (penalties.p1, penalties.p2, penalties.q1, penalties.q2))
    p1 = torch.stack([pi1, pi1 / (q1 * q2), pi1 / q1])
    p2 = torch.stack([pi2, pi2 / (q1 * q2), pi2 / q1])
    return p1, p2, p1 / scalar(penalties.v)


class _AdaptivePenaltyTables:
    """Per-step penalties of MC-CNN's kernel for one direction (slices of shifted images)."""

    def __init__(
        self,
        penalties: MCCNNPenalties,
        first: torch.Tensor,
        shifted_second: torch.Tensor,
        second_inside: torch.Tensor,
        direction: tuple[int, int],
    ) -> None:
        self.p1, self.p2, self.p1_over_v = _penalty_tables(
            penalties, shifted_second.dtype, shifted_second.device
        )
        self.threshold = penalties.d_threshold
        self.outside = penalties.outside_difference
        self.first = first  # (B, H, W) image of the reference pixel p
        self.shifted_second = shifted_second  # (B, H, W, D): other image at p's match
        self.second_inside = second_inside  # (W, D): the match's column lies in the image
        self.direction = direction

    def step(
        self, index: int, current: tuple, previous: tuple
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """P1 for d-1 -> d, P1 for d+1 -> d, P2, each (B, N, D), at slice ``index``."""
        dy, dx = self.direction
        if dx != 0:  # stepping over columns x; slices hold rows (B, N=H[, D])
            first_current = self.first[:, :, index][current]
            first_previous = self.first[:, :, index - dx][previous]
            second_current = self.shifted_second[:, :, index][current]
            second_previous = self.shifted_second[:, :, index - dx][previous]
            inside = self.second_inside[index] & self.second_inside[index - dx]  # (D,)
        else:  # stepping over rows y; slices hold columns (B, N=W[, D])
            first_current = self.first[:, index]
            first_previous = self.first[:, index - dy]
            second_current = self.shifted_second[:, index]
            second_previous = self.shifted_second[:, index - dy]
            inside = self.second_inside  # (W, D)
        d1 = (first_current - first_previous).abs().unsqueeze(-1)  # (B, N, 1)
        d2 = (second_current - second_previous).abs()  # (B, N, D)
        d2 = torch.where(inside, d2, torch.full_like(d2, self.outside))
        both_small = (d1 < self.threshold) & (d2 < self.threshold)
        both_large = (d1 > self.threshold) & (d2 > self.threshold)

        def lookup(table: torch.Tensor) -> torch.Tensor:
            # torch.where, not table[kind]: advanced indexing is far slower on CPU here.
            return torch.where(both_small, table[0], torch.where(both_large, table[1], table[2]))

        p1, p2 = lookup(self.p1), lookup(self.p2)
        if (dy, dx) == (1, 0):  # downward pass: d-1 -> d uses P1 / V
            return lookup(self.p1_over_v), p1, p2
        if (dy, dx) == (-1, 0):  # upward pass: d+1 -> d uses P1 / V
            return p1, lookup(self.p1_over_v), p2
        return p1, p1, p2


def _shift_slices(size: int, shift: int) -> tuple[slice, slice, slice | None]:
    """(current rows with a predecessor, their predecessors, rows that start a path)."""
    if shift == 0:
        return slice(None), slice(None), None
    if shift > 0:
        return slice(1, size), slice(0, size - 1), slice(0, 1)
    return slice(0, size - 1), slice(1, size), slice(size - 1, size)


def _recursion(
    previous: torch.Tensor,
    current_cost: torch.Tensor,
    p1_from_below: torch.Tensor | float,
    p1_from_above: torch.Tensor | float,
    p2: torch.Tensor | float,
    out: torch.Tensor | None,
) -> torch.Tensor:
    """One step of the SGM recursion on (B, N, D) slices; writes into ``out`` when given."""
    minimum = previous.amin(dim=-1, keepdim=True)  # (B, N, 1)
    if out is not None:
        best = torch.minimum(previous, minimum + p2)
        below = previous[..., :-1] + (
            p1_from_below if isinstance(p1_from_below, float) else p1_from_below[..., 1:]
        )
        torch.minimum(best[..., 1:], below, out=best[..., 1:])
        above = previous[..., 1:] + (
            p1_from_above if isinstance(p1_from_above, float) else p1_from_above[..., :-1]
        )
        torch.minimum(best[..., :-1], above, out=best[..., :-1])
        # Same association as the kernel: (C + best) - min.
        torch.add(current_cost, best, out=out)
        out.sub_(minimum)
        return out
    best = torch.minimum(previous, minimum + p2)
    pad = previous.new_full(previous.shape[:-1] + (1,), _NO_MATCH)
    below = previous[..., :-1] + (
        p1_from_below if isinstance(p1_from_below, float) else p1_from_below[..., 1:]
    )
    above = previous[..., 1:] + (
        p1_from_above if isinstance(p1_from_above, float) else p1_from_above[..., :-1]
    )
    best = torch.minimum(best, torch.cat([pad, below], dim=-1))
    best = torch.minimum(best, torch.cat([above, pad], dim=-1))
    return (current_cost + best) - minimum


def _scan_direction(
    work: torch.Tensor,
    direction: tuple[int, int],
    penalties: ConstantPenalties | _AdaptivePenaltyTables,
    accumulator: torch.Tensor | None,
) -> torch.Tensor | None:
    """Aggregates one path direction over ``work`` (B, H, W, D).

    Adds into ``accumulator`` in place when given (no autograd); otherwise returns the
    direction's ``(B, H, W, D)`` aggregated cost built out of place.
    """
    B, H, W, D = work.shape
    dy, dx = direction
    if dx != 0:
        length, step, shift = W, dx, dy
        perpendicular = H

        def take(tensor: torch.Tensor, i: int) -> torch.Tensor:
            return tensor[:, :, i]  # (B, H, D)

    else:
        length, step, shift = H, dy, 0
        perpendicular = W

        def take(tensor: torch.Tensor, i: int) -> torch.Tensor:
            return tensor[:, i]  # (B, W, D)

    order = range(length) if step > 0 else range(length - 1, -1, -1)
    current_rows, previous_rows, start_rows = _shift_slices(perpendicular, shift)
    current_index = (slice(None), current_rows)
    previous_index = (slice(None), previous_rows)
    constant = isinstance(penalties, ConstantPenalties)
    inplace = accumulator is not None
    buffers = [torch.empty_like(take(work, 0)), torch.empty_like(take(work, 0))] if inplace else []
    outputs: list[torch.Tensor] = []
    previous: torch.Tensor | None = None
    for count, i in enumerate(order):
        cost_slice = take(work, i)
        if previous is None:
            current = cost_slice
        else:
            if constant:
                p_below = p_above = float(penalties.p1)
                p2: torch.Tensor | float = float(penalties.p2)
            else:
                p_below, p_above, p2 = penalties.step(i, current_index, previous_index)
            if inplace:
                current = buffers[count % 2]
                _recursion(
                    previous[previous_index],
                    cost_slice[current_index],
                    p_below,
                    p_above,
                    p2,
                    current[current_index],
                )
                if start_rows is not None:
                    current[:, start_rows] = cost_slice[:, start_rows]
            else:
                inner = _recursion(
                    previous[previous_index], cost_slice[current_index], p_below, p_above, p2, None
                )
                if start_rows is None:
                    current = inner
                elif shift > 0:
                    current = torch.cat([cost_slice[:, start_rows], inner], dim=1)
                else:
                    current = torch.cat([inner, cost_slice[:, start_rows]], dim=1)
        if inplace:
            take(accumulator, i).add_(current)
        else:
            outputs.append(current)
        previous = current
    if inplace:
        return None
    if step < 0:
        outputs.reverse()
    return torch.stack(outputs, dim=2 if dx != 0 else 1)


def _shifted_other_image(
    image: torch.Tensor, max_disparity: int, sign: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``image`` (B, H, W) sampled at ``x + sign * d``: (B, H, W, D) and inside mask (W, D)."""
    B, H, W = image.shape
    columns = torch.arange(W, device=image.device).unsqueeze(1) + sign * torch.arange(
        max_disparity, device=image.device
    )  # (W, D)
    inside = (columns >= 0) & (columns < W)
    shifted = image[:, :, columns.clamp(0, W - 1)]  # (B, H, W, D)
    return shifted, inside


def semi_global_matching(
    cost: torch.Tensor,
    *,
    penalties: ConstantPenalties | MCCNNPenalties,
    match_mask: torch.Tensor | None = None,
    left_grey: torch.Tensor | None = None,
    right_grey: torch.Tensor | None = None,
    directions: int | Sequence[tuple[int, int]] = 4,
    reference: str = "left",
    reduction: str | None = None,
    num_threads: int | None = None,
    engine: str = "auto",
) -> torch.Tensor:
    """Aggregates a matching-cost volume along scanlines (Semi-Global Matching).

    Args:
        cost: ``(B, D, H, W)`` **cost** (lower is better), e.g. MC-CNN's ``-<P_L, P_R>``.
        penalties: :class:`ConstantPenalties` (classical SGM) or :class:`MCCNNPenalties`
            (MC-CNN's image-adaptive penalties; needs ``left_grey`` and ``right_grey``).
        match_mask: bool, broadcastable to ``(B, D, H, W)``, True where a match exists; masked
            entries are skipped by every minimum. ``None``: every entry is valid.
        left_grey: ``(B, 1, H, W)`` MC-CNN-normalised grey left image (zero mean, unit std).
        right_grey: ``(B, 1, H, W)`` normalised grey right image.
        directions: 4 (MC-CNN's → ← ↓ ↑), 8 (adds the diagonals), or ``(dy, dx)`` steps.
        reference: ``"left"`` for a left-referenced volume (match at ``x - d``), ``"right"`` for a
            right-referenced one (match at ``x + d``); only the adaptive penalties care.
        reduction: ``"sum"`` or ``"mean"`` over directions. Default: ``"mean"`` for
            :class:`MCCNNPenalties` (the original divides the four passes by 4), ``"sum"`` for
            :class:`ConstantPenalties` (Hirschmüller and CNES libsgm).
        num_threads: CPU threads for the scan; ``None``: :func:`crfstereo.runtime.num_threads`
            (``crfstereo --threads``). The torch engine sets torch's intra-op pool for the scan
            and restores it afterwards.
        engine: ``"numba"`` (compiled scan, one parallel kernel per direction over independent
            paths; CPU tensors without gradients), ``"torch"`` (the reference scan of torch ops:
            any device, differentiable) or ``"auto"``: ``"numba"`` where it applies and Numba
            imports, else ``"torch"``. Both give the same result (``docs/sgm.md``).

    Returns:
        ``(B, D, H, W)`` aggregated **cost**, same dtype and device; at masked entries it holds
        the input cost. Differentiable with respect to ``cost`` when gradients are enabled.

    Example:
        >>> cost = torch.rand(1, 16, 20, 30)
        >>> penalties = ConstantPenalties(p1=0.1, p2=0.5)
        >>> semi_global_matching(cost, penalties=penalties, directions=8).shape
        torch.Size([1, 16, 20, 30])
    """
    if reduction is None:
        reduction = "mean" if isinstance(penalties, MCCNNPenalties) else "sum"
    _check_inputs(cost, match_mask, left_grey, right_grey, penalties, reference, reduction)
    steps = _resolve_directions(directions)
    if num_threads is not None and (not isinstance(num_threads, int) or num_threads < 1):
        raise InputError(f"expected num_threads >= 1 or None, got {num_threads!r}")
    engine = resolve_engine(engine, cost, what="semi_global_matching")
    B, D, H, W = cost.shape

    first = second = None
    sign = -1 if reference == "left" else 1
    if isinstance(penalties, MCCNNPenalties):
        assert left_grey is not None and right_grey is not None
        first, second = left_grey, right_grey
        if reference == "right" and penalties.right_view_images == "consistent":
            first, second = right_grey, left_grey
        first = first.to(cost.dtype).expand(B, 1, H, W)[:, 0]  # (B, 1, H, W) -> (B, H, W)
        second = second.to(cost.dtype).expand(B, 1, H, W)[:, 0]
    if engine == "numba":
        return _semi_global_matching_numba(
            cost, match_mask, steps, penalties, first, second, sign, reduction, num_threads
        )

    work = cost.permute(0, 2, 3, 1)  # (B, D, H, W) -> (B, H, W, D)
    if match_mask is not None:
        mask_bhwd = match_mask.expand(B, D, H, W).permute(0, 2, 3, 1)  # -> (B, H, W, D)
        work = torch.where(mask_bhwd, work, torch.full_like(work, _NO_MATCH))
    work = work.contiguous()
    adaptive: dict[tuple[int, int], _AdaptivePenaltyTables] = {}
    if isinstance(penalties, MCCNNPenalties):
        assert first is not None and second is not None
        shifted, inside = _shifted_other_image(second, D, sign)
        for direction in steps:
            adaptive[direction] = _AdaptivePenaltyTables(
                penalties, first, shifted, inside, direction
            )
    previous_threads = torch.get_num_threads()
    if cost.device.type == "cpu":
        from crfstereo.runtime import num_threads as runtime_threads

        torch.set_num_threads(num_threads or runtime_threads())
    try:
        aggregated = _aggregate(work, steps, adaptive, penalties, cost.requires_grad)
    finally:
        torch.set_num_threads(previous_threads)
    if reduction == "mean":
        aggregated = aggregated / len(steps)
    result = aggregated.permute(0, 3, 1, 2)  # (B, H, W, D) -> (B, D, H, W)
    if match_mask is not None:
        result = torch.where(match_mask, result, cost)
    return result


def _semi_global_matching_numba(
    cost: torch.Tensor,
    match_mask: torch.Tensor | None,
    steps: tuple[tuple[int, int], ...],
    penalties: ConstantPenalties | MCCNNPenalties,
    first: torch.Tensor | None,
    second: torch.Tensor | None,
    sign: int,
    reduction: str,
    num_threads: int | None,
) -> torch.Tensor:
    """The compiled scan (``engine="numba"``): same arguments and result as the torch scan."""
    import numba

    from crfstereo.runtime import numba_threads
    from crfstereo.sgm import _numba as kernels

    B, D, H, W = cost.shape
    dtype = cost.dtype
    # a pixel-major volume (MC-CNN's, seen as (B, D, H, W)) is read in place as (B, H, W, D);
    # any other is read as NCHW memory
    pixel_major = cost.permute(0, 2, 3, 1).is_contiguous()
    cost_np = (
        cost.detach().permute(0, 2, 3, 1).numpy()
        if pixel_major
        else cost.detach().contiguous().numpy()
    )
    to_path_layout = kernels.to_path_layout_pixel_major if pixel_major else kernels.to_path_layout
    restore_unmatched = (
        kernels.restore_unmatched_pixel_major if pixel_major else kernels.restore_unmatched
    )
    masked = match_mask is not None
    mask_np = (
        match_mask.expand(B, D, H, W).numpy() if masked else np.ones((1, 1, 1, 1), np.bool_)
    )  # a broadcast view (zero strides), read in place
    threads = numba_threads()
    if num_threads is not None:
        threads = min(num_threads, numba.config.NUMBA_NUM_THREADS)
        numba.set_num_threads(threads)
    no_match = torch.tensor(_NO_MATCH, dtype=dtype).numpy()[()]
    work = np.empty((B, H, W, D), cost_np.dtype)
    to_path_layout(cost_np, mask_np, masked, no_match, work)
    # The result in the scan's layout; returned as a (B, D, H, W) view of it.
    accumulator = torch.empty((B, H, W, D), dtype=dtype)
    accumulator_np = accumulator.numpy()
    divisor = torch.tensor(len(steps) if reduction == "mean" else 1, dtype=dtype).numpy()[()]
    adaptive = isinstance(penalties, MCCNNPenalties)
    if adaptive:
        assert first is not None and second is not None
        p1, p2, p1_over_v = (t.numpy() for t in _penalty_tables(penalties, dtype, cost.device))
        threshold = torch.tensor(penalties.d_threshold, dtype=dtype).numpy()[()]
        outside = torch.tensor(penalties.outside_difference, dtype=dtype).numpy()[()]
        outside_class = 0 if outside < threshold else 1 if outside > threshold else 2
        first_np = np.ascontiguousarray(first.detach().numpy())  # (B, H, W)
        second_np = np.ascontiguousarray(second.detach().numpy())
        first_class = np.empty(first_np.shape, np.int8)
        second_class = np.empty(first_np.shape, np.int8)
    else:
        scalars = torch.tensor([penalties.p1, penalties.p2], dtype=dtype).numpy()
        p1 = p1_over_v = np.full(3, scalars[0])
        p2 = np.full(3, scalars[1])
        first_class = second_class = np.zeros((1, 1, 1), np.int8)
        outside_class = 0
    scratch = state = None
    for index, (dy, dx) in enumerate(steps):
        # The first direction stores, the last of a mean divides (as summing, then dividing).
        mode = 1 if index == 0 else 2 if index == len(steps) - 1 and divisor != 1 else 0
        starts = kernels.path_starts(B, H, W, dy, dx)
        if scratch is None or scratch.shape[0] < len(starts):
            scratch = np.empty((len(starts), 5, D), work.dtype)
            state = np.empty((len(starts), 3), np.int64)
        # Vertical and diagonal paths starting side by side on a row step in lockstep, so each
        # step reads one contiguous block (GROUP * D values) instead of GROUP scattered ones.
        group = 1 if dy == 0 else _PATH_GROUP
        groups = -(-len(starts) // group)
        if adaptive:
            assert first is not None and second is not None
            kernels.edge_classes(first_np, dy, dx, threshold, outside, False, first_class)
            kernels.edge_classes(second_np, dy, dx, threshold, outside, True, second_class)
        below, above = p1, p1
        if adaptive and (dy, dx) == (1, 0):  # downward pass: d-1 -> d costs P1 / V
            below = p1_over_v
        elif adaptive and (dy, dx) == (-1, 0):  # upward pass: d+1 -> d costs P1 / V
            above = p1_over_v
        # Small chunks handed out as threads free up: diagonal paths differ in length, and a
        # thread that loses its core to another program leaves its share to the others.
        with numba.parallel_chunksize(max(1, min(16, groups // (8 * threads)))):
            kernels.scan_direction(
                work, accumulator_np, scratch, state, starts, group, dy, dx, adaptive,
                first_class, second_class, outside_class, sign, below, above, p2, mode, divisor,
            )  # fmt: skip
    del work
    if masked:
        restore_unmatched(accumulator_np, cost_np, mask_np)
    return accumulator.permute(0, 3, 1, 2)  # (B, H, W, D) -> (B, D, H, W) view


def _aggregate(
    work: torch.Tensor,
    steps: tuple[tuple[int, int], ...],
    adaptive: dict[tuple[int, int], _AdaptivePenaltyTables],
    penalties: ConstantPenalties | MCCNNPenalties,
    requires_grad: bool,
) -> torch.Tensor:
    """Sum over directions of the path costs, (B, H, W, D)."""
    needs_grad = torch.is_grad_enabled() and requires_grad
    if needs_grad:
        total: torch.Tensor | None = None
        for direction in steps:
            part = _scan_direction(work, direction, adaptive.get(direction, penalties), None)
            assert part is not None
            total = part if total is None else total + part
        assert total is not None
        aggregated = total
    else:
        with torch.no_grad():
            aggregated = torch.zeros_like(work)
            for direction in steps:
                _scan_direction(work, direction, adaptive.get(direction, penalties), aggregated)
    return aggregated


class SemiGlobalMatching(nn.Module):
    """Module form of :func:`semi_global_matching` (holds the options, no parameters).

    Example:
        >>> sgm = SemiGlobalMatching(ConstantPenalties(p1=0.1, p2=0.5), directions=8)
        >>> sgm(torch.rand(1, 8, 10, 12)).shape
        torch.Size([1, 8, 10, 12])
    """

    def __init__(
        self,
        penalties: ConstantPenalties | MCCNNPenalties,
        *,
        directions: int | Sequence[tuple[int, int]] = 4,
        reference: str = "left",
        reduction: str | None = None,
        num_threads: int | None = None,
        engine: str = "auto",
    ) -> None:
        super().__init__()
        self.num_threads = num_threads
        self.engine = engine
        self.penalties = penalties
        self.directions = directions
        self.reference = reference
        self.reduction = reduction

    def forward(
        self,
        cost: torch.Tensor,
        match_mask: torch.Tensor | None = None,
        left_grey: torch.Tensor | None = None,
        right_grey: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return semi_global_matching(
            cost,
            penalties=self.penalties,
            match_mask=match_mask,
            left_grey=left_grey,
            right_grey=right_grey,
            directions=self.directions,
            reference=self.reference,
            reduction=self.reduction,
            num_threads=self.num_threads,
            engine=self.engine,
        )
