"""The compatibility, unary, mask and softmax pass of the fused mean field (Numba, CPU), and
the banded products of its backward.

:func:`banded_softmax` applies a banded ``mu`` by its diagonals (:func:`band_of`; one
coefficient per diagonal for a Toeplitz ``mu``, :func:`toeplitz_band`), adds the unary and
the mask and takes the softmax in one pass per pixel, with a polynomial ``exp`` that LLVM
vectorises (:func:`_exp`); :func:`marginal_volumes` turns the last logits into the pipelines'
volumes; :func:`banded_product` and :func:`banded_outer` are the backward's ``mu`` products
(``crfstereo.crf._mean_field_numba``, step 3 of an iteration).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange, types
from numba.extending import overload

if TYPE_CHECKING:  # PyTorch only in band_of: a compiling helper process imports no PyTorch
    from torch import Tensor

_BLOCK = 256  # pixels per parallel task


@njit(cache=True, inline="always")
def _logits_row(target, source, padded, unary, scale, diagonals, row_mask, masked, fill):
    # target (D,) = -(scale * unary) - the band of mu applied to source (copied into padded
    # first, so source may be target)
    D = target.shape[0]
    K = diagonals.shape[0]
    half = K // 2
    if K > 0:  # source is not read otherwise: q0 writes fresh buffers, and reading a fresh
        # page before writing it (two faults: the zero page, then a copy) took q0 at KITTI size
        # from 0.4-0.5 s to 1.4-1.6 s here
        for label in range(D):  # an element loop: no shape-mismatch error path to compile
            padded[half + label] = source[label]
    for label in range(D):
        target[label] = -(scale * unary[label])
    if diagonals.shape[1] == 1:  # Toeplitz: one coefficient per diagonal (toeplitz_band)
        # the same pairs of diagonals as below, in the same order (the same rounding), two
        # pairs per pass over the row and each coefficient in a register
        pairs = K // 2
        for pair in range(0, pairs - 1, 2):
            offset = 2 * pair
            a, b = diagonals[offset, 0], diagonals[offset + 1, 0]
            c, d = diagonals[offset + 2, 0], diagonals[offset + 3, 0]
            sa, sb = padded[offset : offset + D], padded[offset + 1 : offset + 1 + D]
            sc, sd = padded[offset + 2 : offset + 2 + D], padded[offset + 3 : offset + 3 + D]
            for label in range(D):
                first = target[label] - (a * sa[label] + b * sb[label])
                target[label] = first - (c * sc[label] + d * sd[label])
        if pairs % 2 == 1:
            offset = 2 * (pairs - 1)
            a, b = diagonals[offset, 0], diagonals[offset + 1, 0]
            sa, sb = padded[offset : offset + D], padded[offset + 1 : offset + 1 + D]
            for label in range(D):
                target[label] -= a * sa[label] + b * sb[label]
        if K % 2 == 1:
            a, sa = diagonals[K - 1, 0], padded[K - 1 : K - 1 + D]
            for label in range(D):
                target[label] -= a * sa[label]
    else:
        # two diagonals per pass over the row: half the loads and stores of target
        for offset in range(0, K - 1, 2):
            first, second = diagonals[offset], diagonals[offset + 1]
            shifted = padded[offset : offset + D]
            next_shifted = padded[offset + 1 : offset + 1 + D]
            for label in range(D):
                target[label] -= first[label] * shifted[label] + second[label] * next_shifted[label]
        if K % 2 == 1:
            coefficients, shifted = diagonals[K - 1], padded[K - 1 : K - 1 + D]
            for label in range(D):
                target[label] -= coefficients[label] * shifted[label]
    if masked:
        for label in range(D):
            if row_mask[label]:
                target[label] = fill


# ---------------------------------------------------------------------------- softmax
# exp(x) = 2^n exp(r), n = round(x / ln 2), r = x - n ln 2 (ln 2 split in a head, exact in
# n * head, and a tail), exp(r) by its Taylor series on |r| <= ln(2) / 2: degree 7 leaves a
# truncation error of 8e-9 relative (< 0.1 ulp of float32), degree 12 one of 2e-16 (float64);
# 2^n from its exponent bits. Every step is arithmetic that LLVM vectorises (no libm call, unlike
# np.exp / math.exp in Numba). Below exp(_EXP_FLOOR) (1.8e-35 in float32, 1e-304 in float64) the
# result is 0: no subnormal number is ever formed, neither here nor in q = exp / sum (D < 1500
# in float32): x86 handles subnormals in slow microcode (docs/crf.md, fused softmax).
_LOG2E = 1.4426950408889634
_LN2_HEAD_32, _LN2_TAIL_32 = 0.693359375, -2.12194440e-4
_LN2_HEAD_64, _LN2_TAIL_64 = 6.93147180369123816490e-01, 1.90821492927058770002e-10
_EXP_FLOOR_32, _EXP_FLOOR_64 = -80.0, -700.0


def _exp(x):
    """``exp(x)`` for ``x <= 0`` (a vectorisable polynomial; float32 or float64)."""


def _make_exp(ftype, itype, utype, degree, head, tail, floor, mantissa_bits, bias):
    # the implementation for one float type (every constant typed as it, so nothing widens)
    log2e, head, tail, floor = ftype(_LOG2E), ftype(head), ftype(tail), ftype(floor)
    half, zero = ftype(0.5), ftype(0.0)
    coefficients = tuple(ftype(1.0 / math.factorial(k)) for k in range(degree, -1, -1))
    shift, bias = utype(mantissa_bits), itype(bias)

    def exp(x):
        clamped = x if x > floor else floor
        n = np.floor(clamped * log2e + half)
        r = (clamped - n * head) - n * tail
        p = coefficients[0]
        for k in range(1, degree + 1):
            p = p * r + coefficients[k]
        scale = utype(utype(itype(n) + bias) << shift).view(ftype)  # 2^n
        return p * scale if x > floor else zero

    return exp


@overload(_exp, inline="always")
def _exp_typed(x):
    if x == types.float32:
        return _make_exp(
            np.float32, np.int32, np.uint32, 7, _LN2_HEAD_32, _LN2_TAIL_32, _EXP_FLOOR_32, 23, 127
        )
    if x == types.float64:
        return _make_exp(
            np.float64, np.int64, np.uint64, 12, _LN2_HEAD_64, _LN2_TAIL_64, _EXP_FLOOR_64, 52, 1023
        )
    return None


def _reciprocal(x):
    """``1 / x`` in the type of ``x``."""


@overload(_reciprocal, inline="always")
def _reciprocal_typed(x):
    if isinstance(x, types.Float):
        one = np.float32(1.0) if x == types.float32 else np.float64(1.0)
        return lambda x: one / x
    return None


def _row_max(row):
    """The largest entry of a finite ``(D,)`` float32 or float64 row."""


@overload(_row_max, inline="always")
def _row_max_typed(row):
    # On the bits as signed integers, with the magnitude bits of negative numbers flipped, the
    # order of finite floats is the integers' order: LLVM vectorises that integer max (not a
    # float max reduction): the fused kernel took 436 against 458 ns per 228-label float32 row
    # (in cache, one thread) with eight scalar running maxima instead, 475 with one.
    if row.dtype == types.float32:
        ftype, itype, sign, magnitude = np.float32, np.int32, 31, 0x7FFFFFFF
    elif row.dtype == types.float64:
        ftype, itype, sign, magnitude = np.float64, np.int64, 63, 0x7FFFFFFFFFFFFFFF
    else:
        return None
    sign, magnitude, lowest = itype(sign), itype(magnitude), np.iinfo(itype).min

    def row_max(row):
        bits = row.view(itype)
        peak = itype(lowest)
        for label in range(bits.shape[0]):
            value = bits[label]
            key = itype(value ^ itype(itype(value >> sign) & magnitude))
            peak = key if key > peak else peak
        return itype(peak ^ itype(itype(peak >> sign) & magnitude)).view(ftype)

    return row_max


# The row's sum may be taken in any order (reassociation lets LLVM keep vector partial sums;
# every order gives q to a few ulp): a function of its own, so that the flags touch nothing
# else (the exp's range reduction must stay exact).
@njit(cache=True, fastmath={"reassoc", "nsz", "nnan", "ninf"})
def _row_sum(row):
    total = row[0]
    for label in range(1, row.shape[0]):
        total += row[label]
    return total


@njit(cache=True, fastmath={"contract"})
def _exp_shifted(row, shift, out):
    # out = exp(row - shift); multiply-adds fused (one rounding fewer: as exact or more)
    for label in range(row.shape[0]):
        out[label] = _exp(row[label] - shift)


@njit(cache=True, inline="always")
def _softmax_row(logits, out):
    """``out = softmax(logits)`` for one ``(D,)`` row; returns ``(peak, total)``, the row's
    largest entry and ``sum exp(logits - peak)``, so that ``log sum exp = peak + log(total)``."""
    peak = _row_max(logits)
    _exp_shifted(logits, peak, out)
    total = _row_sum(out)  # >= 1 (the peak's own term): finite
    inverse = _reciprocal(total)
    for label in range(logits.shape[0]):
        out[label] *= inverse
    return peak, total


@njit(cache=True, parallel=True)
def banded_softmax(message, energy, energy_scale, diagonals, invalid, masked, fill, q, logits):
    """``logits[p, l] = -(energy_scale * energy[p, l]) - sum_o diagonals[o, l] * message[p, l +
    o - K // 2]`` (``fill`` where ``invalid``, read only when ``masked``) and ``q =
    softmax(logits)`` over labels in the same pass, while each row is in cache. ``logits``
    ``(M, D)`` may be ``message`` itself (written over it), or have no rows: then the logits stay
    in a row of scratch and only ``q`` is written (a mean-field iteration before the last needs
    no logits: one volume fewer written back to memory). ``diagonals`` ``(K, D)``:
    ``diagonals[o, l] = mu[l, l + o - K // 2]`` (0 outside the matrix), the band of ``mu`` by
    diagonal so that the inner loops run over labels, or ``(K, 1)`` for a Toeplitz ``mu``
    (:func:`toeplitz_band`).
    ``q`` ``(M, D)``; with no diagonals (``(0, D)``) the logits are ``-(energy_scale *
    energy)`` (masked), as for the initial marginals, and ``message`` is not read.
    ``energy``: pixel-major ``(M, D)``, or label-major ``(B, D, N)`` (the caller's
    ``(B, D, H, W)`` unary as it is: no pixel-major copy of it), see :func:`_energy_rows`;
    ``energy_scale``: a scalar of ``q``'s dtype (the CRF's unary scale, applied as the rows
    are read instead of in a scaled copy of the volume: the same product)."""
    M, D = q.shape
    K = diagonals.shape[0]
    last = invalid.shape[0] - 1
    write = logits.shape[0] > 0
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        padded = np.zeros(D + 2 * (K // 2), q.dtype)
        scratch = np.empty(D, q.dtype)
        local = np.empty((_BLOCK, D), q.dtype)
        start, stop = block * _BLOCK, min(M, (block + 1) * _BLOCK)
        rows = _energy_rows(energy, start, stop, local)
        for pixel in range(start, stop):
            target = logits[pixel] if write else scratch
            source = message[pixel] if K > 0 else target  # (not read without diagonals)
            row_mask = invalid[min(pixel, last)]
            _logits_row(
                target, source, padded, rows[pixel - start], energy_scale, diagonals, row_mask,
                masked, fill,
            )  # fmt: skip
            _softmax_row(target, q[pixel])


@njit(cache=True, parallel=True)
def marginal_volumes(logits, images, clamp, negate_q, cost, q):
    """From the pixel-major logits ``(M, D)`` (``M = images * N``), in one pass: ``q =
    softmax(logits)`` and ``cost = min(-log q, clamp)`` (or ``-q`` when ``negate_q``), both
    written label-major ``(images, D, N)`` (the pipeline's NCHW volumes); ``q`` of no pixels
    ``(images, D, 0)``: the cost alone."""
    M, D = logits.shape
    N = M // images
    with_q = q.shape[2] > 0
    blocks = (N + _BLOCK - 1) // _BLOCK
    for task in prange(images * blocks):
        image, first = task // blocks, (task % blocks) * _BLOCK
        count = min(N, first + _BLOCK) - first
        local_cost = np.empty((_BLOCK, D), logits.dtype)
        local_q = np.empty((_BLOCK, D), logits.dtype)
        for i in range(count):
            row, target, costs = logits[image * N + first + i], local_q[i], local_cost[i]
            peak, total = _softmax_row(row, target)
            normaliser = peak + math.log(total)
            for label in range(D):
                if negate_q:
                    costs[label] = -target[label]
                else:
                    value = normaliser - row[label]
                    costs[label] = value if value < clamp else clamp
        for label in range(D):  # contiguous runs of pixels per label
            cost_row = cost[image, label]
            for i in range(count):
                cost_row[first + i] = local_cost[i, label]
            if with_q:
                q_row = q[image, label]
                for i in range(count):
                    q_row[first + i] = local_q[i, label]


def _energy_rows(energy, start, stop, local):
    """The unary energy of pixels ``start ... stop - 1`` as ``(stop - start, D)`` rows: a view
    of a pixel-major ``(M, D)`` energy, or a label-major ``(B, D, N)`` one's block transposed
    into ``local`` ``(>= stop - start, D)`` (contiguous runs of pixels per label)."""


@overload(_energy_rows, inline="always")
def _energy_rows_typed(energy, start, stop, local):
    # chosen at compile time from the energy's layout
    if energy.ndim == 2:
        return lambda energy, start, stop, local: energy[start:stop]

    def transposed(energy, start, stop, local):
        N, D = energy.shape[2], energy.shape[1]
        count = stop - start
        image, first = start // N, start % N
        if first + count <= N:  # the block lies in one image
            for label in range(D):
                source = energy[image, label, first : first + count]
                for i in range(count):
                    local[i, label] = source[i]
        else:
            for i in range(count):
                pixel = start + i
                for label in range(D):
                    local[i, label] = energy[pixel // N, label, pixel % N]
        return local[:count]

    return transposed


MAX_BAND = 33  # widest band applied by diagonals; wider ones take the dense GEMM


def band_of(
    matrix: Tensor, max_width: int = MAX_BAND, half: int | None = None
) -> np.ndarray | None:
    """The diagonals ``(K, D)`` of a ``(D, D)`` matrix whose non-zeros lie within ``|i - j| <=
    K // 2`` (``diagonals[o, l] = matrix[l, l + o - K // 2]``, 0 outside), or None when that
    band is wider than ``max_width`` (a dense GEMM is then cheaper). ``half``: take the band
    ``|i - j| <= half`` as given (entries outside it are left out, not checked)."""
    import torch

    D = matrix.shape[0]
    if half is None:
        nonzero = torch.nonzero(matrix)
        half = int((nonzero[:, 0] - nonzero[:, 1]).abs().max()) if nonzero.numel() else 0
        if 2 * half + 1 > max_width:
            return None
    dense = matrix.detach().cpu().numpy()
    diagonals = np.zeros((2 * half + 1, D), dense.dtype)
    for offset in range(-half, half + 1):
        labels = np.arange(max(0, -offset), min(D, D - offset))
        diagonals[offset + half, labels] = dense[labels, labels + offset]
    return diagonals


def toeplitz_band(diagonals: np.ndarray | None) -> np.ndarray | None:
    """``(K, 1)``: one coefficient per diagonal when every diagonal of :func:`band_of`'s
    ``(K, D)`` band is constant inside the matrix (a Toeplitz ``mu``, as the paper's and the
    label-difference priors are), else ``diagonals`` as given. The padded row's zeros stand
    in for the entries outside the matrix, so :func:`banded_softmax` gives the same logits
    either way, with a scalar per diagonal instead of a row of them (fewer loads per label)."""
    if diagonals is None or diagonals.shape[1] <= 1:
        return diagonals
    K, D = diagonals.shape
    half = K // 2
    constants = np.empty((K, 1), diagonals.dtype)
    for index in range(K):
        offset = index - half
        inside = diagonals[index, max(0, -offset) : min(D, D - offset)]
        if inside.size == 0 or np.any(inside != inside[0]):
            return diagonals
        constants[index, 0] = inside[0]
    return constants


@njit(cache=True, parallel=True)
def banded_product(values, diagonals, out):
    """``out[p, l] = -sum_o diagonals[o, l] * values[p, l + o - K // 2]`` (``(M, D)``): minus
    the banded matrix (by diagonals, as :func:`banded_softmax`) applied to each row."""
    M, D = values.shape
    K = diagonals.shape[0]
    half = K // 2
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        padded = np.zeros(D + 2 * half, values.dtype)
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            row = values[pixel]
            for label in range(D):
                padded[half + label] = row[label]
            target = out[pixel]
            target[:] = 0.0
            for offset in range(K):
                coefficients, shifted = diagonals[offset], padded[offset : offset + D]
                for label in range(D):
                    target[label] -= coefficients[label] * shifted[label]


@njit(cache=True, parallel=True)
def banded_outer(left, right, partial):
    """``partial[block, o, l] = sum_p left[p, l] * right[p, l + o - K // 2]`` over each block's
    rows (0 where ``l + o - K // 2`` is outside ``[0, D)``): the band of ``left^T right`` by
    diagonals, in per-block partial sums (``partial`` ``(blocks, K, D)``, summed by the
    caller: the same order whatever the thread count)."""
    M, D = left.shape
    K = partial.shape[1]
    half = K // 2
    for block in prange(partial.shape[0]):
        padded = np.zeros(D + 2 * half, right.dtype)
        sums = partial[block]
        sums[:] = 0.0
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            source = right[pixel]
            for label in range(D):
                padded[half + label] = source[label]
            row = left[pixel]
            for offset in range(K):
                target, shifted = sums[offset], padded[offset : offset + D]
                for label in range(D):
                    target[label] += row[label] * shifted[label]
