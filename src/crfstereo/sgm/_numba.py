"""Numba kernels of :func:`crfstereo.sgm.semi_global_matching` (``engine="numba"``).

One kernel scans one path direction: every path (a row for horizontal directions, a column for
vertical ones, one path per start pixel for diagonals) is independent, so the paths run in a
``prange`` and the recursion over disparities is a tight inner loop on the contiguous ``D`` axis
of the ``(B, H, W, D)`` work buffer. Each path adds its path costs into the shared accumulator;
paths of one direction never share a pixel, so the adds do not race. The arithmetic is the
PyTorch scan's, in the buffer's dtype and in the same association (``(C + best) - min``), and the
directions are added in the same order, so the two engines agree to the last bit in practice
(the tests allow 1e-5 relative).

The kernels take plain contiguous NumPy buffers and allocate nothing per element; the thread
count is set by the caller from :func:`crfstereo.runtime.numba_threads`.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = [
    "edge_classes",
    "path_starts",
    "restore_unmatched",
    "restore_unmatched_pixel_major",
    "scan_direction",
    "to_path_layout",
    "to_path_layout_pixel_major",
]


def path_starts(batch: int, height: int, width: int, dy: int, dx: int) -> np.ndarray:
    """``(N, 3)`` int64 start pixels ``(b, y, x)`` of every path of direction ``(dy, dx)``.

    A path starts where its predecessor ``p - r`` leaves the image: the first column (``dx != 0``)
    and the first row (``dy != 0``) in the walking direction, each pixel once.
    """
    starts = set()
    if dx != 0:
        x0 = 0 if dx > 0 else width - 1
        starts.update((y, x0) for y in range(height))
    if dy != 0:
        y0 = 0 if dy > 0 else height - 1
        starts.update((y0, x) for x in range(width))
    pixels = sorted(starts)
    out = np.empty((batch * len(pixels), 3), np.int64)
    row = 0
    for b in range(batch):
        for y, x in pixels:
            out[row] = (b, y, x)
            row += 1
    return out


@njit(cache=True, parallel=True, fastmath={"nnan", "ninf", "nsz"})
def scan_direction(
    work,
    accumulator,
    scratch,
    state,
    starts,
    group,
    dy,
    dx,
    adaptive,
    first_class,
    second_class,
    outside_class,
    sign,
    p1_below,
    p1_above,
    p2,
    mode,
    divisor,
):
    """Adds the path costs ``L_r`` of direction ``(dy, dx)`` into ``accumulator`` in place.

    Args:
        work: ``(B, H, W, D)`` cost, ``1e30`` at entries without a match.
        accumulator: ``(B, H, W, D)``, same dtype; ``L_r`` is added to it.
        scratch: ``(N, 5, D)`` same dtype: two path-cost vectors and three penalty vectors per
            path.
        state: ``(N, 3)`` int64 work space (position and which scratch vector holds ``L_r``).
        starts: ``(N, 3)`` int64 path start pixels from :func:`path_starts`.
        group: paths ``[k * group, (k + 1) * group)`` advance in lockstep in one thread, so
            that paths starting side by side on a row (vertical and diagonal directions) read
            one contiguous block of memory per step.
        dy, dx: the step ``r``; the predecessor of ``p`` is ``p - r``.
        adaptive: MC-CNN's image-adaptive penalties (else entry 0 of the tables everywhere).
        first_class: ``(B, H, W)`` int8 class of ``D1 = |I1(p) - I1(p - r)|`` at ``p``: 0 below
            ``tau_so``, 1 above, 2 equal (adaptive only; from :func:`edge_classes`).
        second_class: ``(B, H, W)`` int8 class of ``D2 = |I2(q) - I2(q - r)|`` at ``q``; the
            match of ``p = (y, x)`` at disparity ``d`` is ``q = (y, x + sign * d)``.
        outside_class: the class of ``D2`` where ``q`` leaves the image.
        sign: -1 for a left-referenced volume, +1 for a right-referenced one.
        p1_below, p1_above, p2: ``(3,)`` penalties per edge class of the step (0: no edge in
            either image, 1: edges in both, 2: otherwise) for the ``d-1 -> d`` step, the
            ``d+1 -> d`` step and any larger jump.
        mode: 0 adds ``L_r`` to the accumulator; 1 stores it (the first direction: no zeroed
            buffer needed); 2 stores ``(accumulator + L_r) / divisor`` (the last direction of a
            mean; the same rounding as summing and then dividing).

    The flags allow no reassociation or contraction, so every sum is the PyTorch scan's; they
    only let the compiler vectorise the minima (no NaN can occur: masked entries are finite).
    """
    B, H, W, D = work.shape
    N = starts.shape[0]
    num_groups = (N + group - 1) // group
    for g in prange(num_groups):
        first_path = g * group
        last_path = min(first_path + group, N)
        for n in range(first_path, last_path):
            b = starts[n, 0]
            y = starts[n, 1]
            x = starts[n, 2]
            state[n, 0] = y
            state[n, 1] = x
            state[n, 2] = 0
            if not adaptive:
                for d in range(D):
                    scratch[n, 2, d] = p1_below[0]
                    scratch[n, 3, d] = p1_above[0]
                    scratch[n, 4, d] = p2[0]
            for d in range(D):
                value = work[b, y, x, d]
                scratch[n, 0, d] = value
            _store(scratch[n, 0], accumulator[b, y, x], mode, divisor)
        active = last_path - first_path
        while active > 0:
            active = 0
            for n in range(first_path, last_path):
                b = starts[n, 0]
                py = state[n, 0]
                px = state[n, 1]
                y = py + dy
                x = px + dx
                if y < 0 or y >= H or x < 0 or x >= W:
                    continue
                active += 1
                slot = state[n, 2]
                state[n, 0] = y
                state[n, 1] = x
                state[n, 2] = 1 - slot
                below = scratch[n, 2]
                above = scratch[n, 3]
                jump = scratch[n, 4]
                if adaptive:
                    _adaptive_penalties(
                        first_class[b, y, x], second_class[b, y], x, sign, outside_class,
                        p1_below, p1_above, p2, below, above, jump,
                    )  # fmt: skip
                _step(scratch[n, slot], scratch[n, 1 - slot], work[b, y, x], below, above, jump)
                _store(scratch[n, 1 - slot], accumulator[b, y, x], mode, divisor)


# Not inline="always" (Numba inlining its IR 24 times made scan_direction's compilation take
# 12-13 s instead of 7-9 s here): a function of its own, with the scan's flags, which LLVM
# inlines; the same comparisons and selects, bit-identical results on 160 cases.
@njit(cache=True, fastmath={"nnan", "ninf", "nsz"})
def _lesser(best, candidate):
    """``candidate`` where it is below ``best``, else ``best`` (one compare and select)."""
    return candidate if candidate < best else best


@njit(cache=True, inline="always", fastmath={"nnan", "ninf", "nsz"})
def _step(previous, current, cost, below, above, jump):
    """One step of the recursion: ``current`` from ``previous`` (each ``(D,)``), as
    ``(C + best) - min``, the association of the PyTorch scan and of the original."""
    D = previous.shape[0]
    minimum = _minimum(previous)
    # d = 0 and d = D - 1 have one neighbour less; the loop between has no branches.
    best = _lesser(previous[0], minimum + jump[0])
    if D > 1:
        best = _lesser(best, previous[1] + above[0])
    current[0] = (cost[0] + best) - minimum
    for e in range(D - 2):  # d = e + 1: offsets >= 0 keep the indexing free of wraparound
        best = _lesser(previous[e + 1], minimum + jump[e + 1])
        best = _lesser(best, previous[e] + below[e + 1])
        best = _lesser(best, previous[e + 2] + above[e + 1])
        current[e + 1] = (cost[e + 1] + best) - minimum
    if D > 1:
        last = D - 1
        best = _lesser(previous[last], minimum + jump[last])
        best = _lesser(best, previous[last - 1] + below[last])
        current[last] = (cost[last] + best) - minimum


@njit(cache=True, inline="always")
def _minimum(values):
    """``min(values)`` with eight independent running minima: one chain of dependent compares
    would be latency-bound, and the compiler vectorises no floating-point min reduction."""
    n = values.shape[0]
    m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = values[0]
    blocks = n // 8 * 8
    for start in range(0, blocks, 8):
        m0 = _lesser(m0, values[start])
        m1 = _lesser(m1, values[start + 1])
        m2 = _lesser(m2, values[start + 2])
        m3 = _lesser(m3, values[start + 3])
        m4 = _lesser(m4, values[start + 4])
        m5 = _lesser(m5, values[start + 5])
        m6 = _lesser(m6, values[start + 6])
        m7 = _lesser(m7, values[start + 7])
    for index in range(blocks, n):
        m0 = _lesser(m0, values[index])
    m0 = _lesser(m0, m1)
    m2 = _lesser(m2, m3)
    m4 = _lesser(m4, m5)
    m6 = _lesser(m6, m7)
    m0 = _lesser(m0, m2)
    m4 = _lesser(m4, m6)
    return _lesser(m0, m4)


@njit(cache=True, inline="always", fastmath={"nnan", "ninf", "nsz"})
def _store(value_of, total, mode, divisor):
    """``total += value_of`` (mode 0), ``total = value_of`` (1), ``(total + value_of) / divisor``
    (2)."""
    D = total.shape[0]
    if mode == 0:
        for d in range(D):
            total[d] += value_of[d]
    elif mode == 1:
        for d in range(D):
            total[d] = value_of[d]
    else:
        for d in range(D):
            total[d] = (total[d] + value_of[d]) / divisor


@njit(cache=True, inline="always")
def _adaptive_penalties(
    first_kind, second_row, x, sign, outside_class, p1_below, p1_above, p2, below, above, jump
):  # fmt: skip
    """MC-CNN's penalties of one step at column ``x`` for every disparity, into the ``below``,
    ``above`` and ``jump`` vectors (``(D,)``): class 0 (no edge) where both ``D1`` and ``D2``
    are below ``tau_so``, 1 (edges) where both are above, 2 otherwise."""
    W = second_row.shape[0]
    D = below.shape[0]
    if first_kind == 2:  # D1 equals tau_so: class 2 whatever D2 is
        for d in range(D):
            below[d] = p1_below[2]
            above[d] = p1_above[2]
            jump[d] = p2[2]
        return
    inside = min(D, x + 1) if sign < 0 else min(D, W - x)  # d with 0 <= x + sign * d < W
    # Class first_kind where D2 has the class of D1, else 2: selects, not table look-ups.
    same_below, same_above, same_jump = p1_below[first_kind], p1_above[first_kind], p2[first_kind]
    other_below, other_above, other_jump = p1_below[2], p1_above[2], p2[2]
    if sign < 0:  # two loops with a fixed stride each, so that both vectorise
        for d in range(inside):
            same = second_row[x - d] == first_kind
            below[d] = same_below if same else other_below
            above[d] = same_above if same else other_above
            jump[d] = same_jump if same else other_jump
    else:
        for d in range(inside):
            same = second_row[x + d] == first_kind
            below[d] = same_below if same else other_below
            above[d] = same_above if same else other_above
            jump[d] = same_jump if same else other_jump
    kind = first_kind if outside_class == first_kind else 2
    for d in range(inside, D):
        below[d] = p1_below[kind]
        above[d] = p1_above[kind]
        jump[d] = p2[kind]


@njit(cache=True)
def edge_classes(image, dy, dx, threshold, outside, has_outside, out):
    """Edge class of ``|I(p) - I(p - r)|`` at every pixel: 0 below ``threshold``, 1 above,
    2 equal (``out``: ``(B, H, W)`` int8; ``image``, ``threshold`` and ``outside`` in one
    dtype, compared as the torch scan compares).

    Where ``p - r`` leaves the image: the class of ``outside`` if ``has_outside`` (the other
    image's ``D2``), else 0 (the reference image, whose pixels there start a path).
    """
    B, H, W = image.shape
    if outside < threshold:
        outside_kind = 0
    elif outside > threshold:
        outside_kind = 1
    else:
        outside_kind = 2
    for row in range(B * H):  # one image: not worth a parallel region
        b = row // H
        y = row % H
        py = y - dy
        for x in range(W):
            px = x - dx
            if py < 0 or py >= H or px < 0 or px >= W:
                out[b, y, x] = outside_kind if has_outside else 0
                continue
            difference = image[b, y, x] - image[b, py, px]
            difference = -difference if difference < 0 else difference
            if difference < threshold:
                out[b, y, x] = 0
            elif difference > threshold:
                out[b, y, x] = 1
            else:
                out[b, y, x] = 2


@njit(cache=True, parallel=True)
def to_path_layout(cost, match_mask, masked, no_match, work):
    """``work[b, y, x, d] = cost[b, d, y, x]``, or ``no_match`` where ``match_mask`` is False.

    Args:
        cost: ``(B, D, H, W)``; match_mask: ``(B, D, H, W)`` bool (any strides, e.g. an
            expanded view), read only when ``masked``; work: ``(B, H, W, D)`` output.
    """
    B, D, H, W = cost.shape
    block = 16
    for row in prange(B * H):
        b = row // H
        y = row % H
        for x0 in range(0, W, block):
            x1 = min(x0 + block, W)
            for d in range(D):
                for x in range(x0, x1):
                    value = cost[b, d, y, x]
                    if masked and not match_mask[b, d, y, x]:
                        value = no_match
                    work[b, y, x, d] = value


def to_path_layout_pixel_major(cost, match_mask, masked, no_match, work):
    """:func:`to_path_layout` for a cost already in the scan's layout: ``cost`` ``(B, H, W,
    D)`` (``cost[b, y, x, d]`` the ``(B, D, H, W)`` volume's ``[b, d, y, x]``), copied row by
    row with ``no_match`` where ``match_mask`` (``(B, D, H, W)``, any strides) is False."""
    _copy_pixel_major(cost, match_mask, masked, no_match, work, False)


def restore_unmatched_pixel_major(accumulator, cost, match_mask):
    """:func:`restore_unmatched` for a cost in the scan's layout ``(B, H, W, D)``."""
    _copy_pixel_major(cost, match_mask, True, cost.dtype.type(0), accumulator, True)


@njit(cache=True, parallel=True)
def _copy_pixel_major(source, match_mask, masked, no_match, target, restore):
    # both copies between (B, H, W, D) volumes, one compiled kernel (a first run compiles one
    # fewer): restore: target = source where match_mask is False (else kept); else target =
    # source, no_match where match_mask (read when masked) is False
    B, H, W, D = source.shape
    for row in prange(B * H):
        b = row // H
        y = row % H
        for x in range(W):
            values = source[b, y, x]
            out = target[b, y, x]
            if restore:
                for d in range(D):
                    if not match_mask[b, d, y, x]:
                        out[d] = values[d]
            elif masked:
                for d in range(D):
                    out[d] = values[d] if match_mask[b, d, y, x] else no_match
            else:
                for d in range(D):
                    out[d] = values[d]


@njit(cache=True, parallel=True)
def restore_unmatched(accumulator, cost, match_mask):
    """``accumulator[b, y, x, d] = cost[b, d, y, x]`` where ``match_mask`` is False (the
    result's value at entries without a match: the input cost)."""
    B, H, W, D = accumulator.shape
    for row in prange(B * H):
        b = row // H
        y = row % H
        for x in range(W):
            total = accumulator[b, y, x]
            for d in range(D):
                if not match_mask[b, d, y, x]:
                    total[d] = cost[b, d, y, x]
