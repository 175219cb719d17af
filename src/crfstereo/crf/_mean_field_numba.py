"""Fused mean-field iteration on the CPU (Numba), used by ``mean_field`` when nothing needs a
gradient and the appearance lattice runs on the Numba engine.

One iteration (``docs/crf.md``, "Mean field without autograd") touches each ``(B, N, D)`` volume
only a few times and allocates nothing:

1. appearance message, fused into the lattice's slice:
   ``message = w1 * (n^-1/2 K n^-1/2 q - c1 q)`` (``_permutohedral_numba.slice_message``);
2. smoothness message, the separable Gaussian with the normalisation, the self term and the
   label weights fused into its two passes: ``message += w2 * (...)`` (:func:`separable_message`);
3. compatibility, unary, mask and softmax in one pass per pixel when ``mu`` is banded, as the
   paper's and the label-difference priors are (:func:`banded_softmax`: the logits written
   over the message, ``q`` from them while the row is in cache, with a polynomial ``exp`` that
   LLVM vectorises, as fast as torch's; Numba's ``np.exp`` calls a scalar ``expf``, 4x slower);
   a dense ``mu`` is one GEMM, then ``torch.softmax``.

Every kernel computes exactly what the PyTorch path computes, in another summation order
(and, for the softmax, with an ``exp`` of max relative error 0.85 eps in float32, 2.1 in float64).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange, types
from numba.extending import overload
from torch import Tensor

_BLOCK = 256  # pixels per parallel task


@njit(cache=True, parallel=True)
def separable_message(
    q, height, width, taps, scale, self_coefficient, label_weight, scratch, out, accumulate
):
    """``out (+)= label_weight * (scale * G(scale * q) - self_coefficient * q)``.

    ``q``, ``scratch``, ``out``: ``(B * H * W, D)`` pixel-major; ``G`` the separable Gaussian
    with ``taps`` ``(2 r + 1,)`` (zero padding); ``scale``, ``self_coefficient`` ``(B * H * W,)``.
    """
    M, D = q.shape
    radius = taps.shape[0] // 2
    rows = M // width  # B * H image rows
    # horizontal pass: scratch = G_x(scale * q)
    for row in prange(rows):
        for x in range(width):
            target = scratch[row * width + x]
            target[:] = 0.0
            for t in range(taps.shape[0]):
                column = x + t - radius
                if 0 <= column < width:
                    pixel = row * width + column
                    weight = taps[t] * scale[pixel]
                    source = q[pixel]
                    for label in range(D):
                        target[label] += weight * source[label]
    # vertical pass with the epilogue
    for row in prange(rows):
        image, y = row // height, row % height
        acc = np.empty(D, q.dtype)
        for x in range(width):
            acc[:] = 0.0
            for t in range(taps.shape[0]):
                line = y + t - radius
                if 0 <= line < height:
                    source = scratch[(image * height + line) * width + x]
                    for label in range(D):
                        acc[label] += taps[t] * source[label]
            pixel = row * width + x
            target = out[pixel]
            marginal = q[pixel]
            own, factor = self_coefficient[pixel], scale[pixel]
            if accumulate:
                for label in range(D):
                    target[label] += label_weight[label] * (
                        factor * acc[label] - own * marginal[label]
                    )
            else:
                for label in range(D):
                    target[label] = label_weight[label] * (
                        factor * acc[label] - own * marginal[label]
                    )


@njit(cache=True, inline="always")
def _logits_row(target, padded, unary, diagonals, row_mask, masked, fill):
    # target (D,) = -unary - the band of mu applied to target (copied into padded first)
    D = target.shape[0]
    K = diagonals.shape[0]
    half = K // 2
    if K > 0:  # target is not read otherwise: q0 writes fresh buffers, and reading a fresh
        # page before writing it (two faults: the zero page, then a copy) took q0 at KITTI size
        # from 0.4-0.5 s to 1.4-1.6 s here
        padded[half : half + D] = target
    for label in range(D):
        target[label] = -unary[label]
    # two diagonals per pass over the row: half the loads and stores of target
    for offset in range(0, K - 1, 2):
        first, second = diagonals[offset], diagonals[offset + 1]
        shifted, next_shifted = padded[offset : offset + D], padded[offset + 1 : offset + 1 + D]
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


@njit(cache=True, parallel=True)
def banded_logits(message, energy, diagonals, invalid, masked, fill):
    """``logits[p, l] = -energy[p, l] - sum_o diagonals[o, l] * message[p, l + o - K // 2]``,
    written over ``message`` ``(M, D)``, and ``fill`` where ``invalid`` (read only when
    ``masked``).

    ``diagonals`` ``(K, D)``: ``diagonals[o, l] = mu[l, l + o - K // 2]`` (0 outside the
    matrix), the band of ``mu`` by diagonal so that the inner loops run over labels.
    """
    M, D = message.shape
    K = diagonals.shape[0]
    last = invalid.shape[0] - 1
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        padded = np.zeros(D + 2 * (K // 2), message.dtype)  # the message row, zero margins
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            row_mask = invalid[min(pixel, last)]
            _logits_row(message[pixel], padded, energy[pixel], diagonals, row_mask, masked, fill)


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
    """``out = softmax(logits)`` for one ``(D,)`` row."""
    _exp_shifted(logits, _row_max(logits), out)
    inverse = _reciprocal(_row_sum(out))  # the sum is >= 1 (the peak's own term): finite
    for label in range(logits.shape[0]):
        out[label] *= inverse


@njit(cache=True, parallel=True)
def banded_softmax(message, energy, diagonals, invalid, masked, fill, q):
    """:func:`banded_logits` (the logits written over ``message``, bit for bit) and ``q =
    softmax(logits)`` over labels in the same pass, while each row is in cache. ``q``
    ``(M, D)``; with no diagonals (``(0, D)``) the logits are ``-energy`` (masked), as for the
    initial marginals."""
    M, D = message.shape
    K = diagonals.shape[0]
    last = invalid.shape[0] - 1
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        padded = np.zeros(D + 2 * (K // 2), message.dtype)
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            target = message[pixel]
            row_mask = invalid[min(pixel, last)]
            _logits_row(target, padded, energy[pixel], diagonals, row_mask, masked, fill)
            _softmax_row(target, q[pixel])


def band_of(matrix: Tensor, max_width: int = 33) -> np.ndarray | None:
    """The diagonals ``(K, D)`` of a ``(D, D)`` matrix whose non-zeros lie within ``|i - j| <=
    K // 2`` (``diagonals[o, l] = matrix[l, l + o - K // 2]``, 0 outside), or None when that
    band is wider than ``max_width`` (a dense GEMM is then cheaper)."""
    D = matrix.shape[0]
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


def _borrow_workspace(plans: list, M: int, D: int, dtype: np.dtype) -> np.ndarray:
    """An ``(M, D)`` scratch volume for the separable filter: a view of a lattice's workspace
    buffer where one is large enough (the two kernels run one after the other, so the lattice's
    buffers are free meanwhile: one 425 MB volume less at KITTI size), else a new array."""
    for kind, operator, *_ in plans:
        if kind != "lattice":
            continue
        buffer = operator._workspace(operator._block_width(D))[0]
        if buffer.dtype == dtype and buffer.size >= M * D:
            return buffer.reshape(-1)[: M * D].reshape(M, D)
    return np.empty((M, D), dtype)


def fused_mean_field(
    energy: Tensor,
    invalid: Tensor | None,
    kernels: list,
    matrix: Tensor,
    num_iterations: int,
    fill: float,
) -> tuple[Tensor, Tensor]:
    """Run ``num_iterations`` fused iterations; returns ``(q, logits)`` ``(B, N, D)``.

    ``energy`` ``(B, N, D)`` contiguous CPU; ``kernels``: ``(kernel, weight)`` pairs of
    :class:`~crfstereo.crf.mean_field._Kernel` whose filter is a Numba lattice (``fused``) or a
    :class:`~crfstereo.crf.separable.SeparableGaussian`; ``matrix`` the ``(D, D)`` ``mu``.
    """
    from crfstereo.runtime import numba_threads

    B, N, D = energy.shape
    M = B * N
    dtype = energy.dtype
    flat_energy = energy.reshape(M, D).contiguous().numpy()
    masked = invalid is not None
    mask = invalid.reshape(M, D).contiguous().numpy() if masked else np.zeros((1, D), np.bool_)
    q = torch.empty(M, D, dtype=dtype)
    logits = torch.empty(M, D, dtype=dtype)
    scratch = None
    numba_threads()
    mask_tensor = torch.from_numpy(mask) if masked else None
    q_np = q.numpy()
    # q0 = softmax(-U) (masked): the fused kernel with no diagonals
    no_band = np.zeros((0, D), flat_energy.dtype)
    banded_softmax(logits.numpy(), flat_energy, no_band, mask, masked, fill, q_np)
    band = band_of(matrix)
    if band is not None:
        band = band.astype(flat_energy.dtype)
    plans = []
    for kernel, weight in kernels:
        label_weight = torch.as_tensor(weight, dtype=dtype).expand(D).contiguous().numpy()
        own = kernel.self_coefficient.reshape(M).to(dtype).contiguous().numpy()
        if kernel.fused is not None:
            plans.append(("lattice", kernel.fused._numba, own, label_weight, None))
        else:
            scale = kernel.scale.reshape(M).to(dtype).contiguous().numpy()
            taps = kernel.gaussian._taps.to(dtype).numpy()
            plans.append(("separable", kernel.gaussian, own, label_weight, (scale, taps)))
    if any(plan[0] == "separable" for plan in plans):
        scratch = _borrow_workspace(plans, M, D, flat_energy.dtype)
    message = logits  # the logits of one iteration become the next one's message buffer
    spare = None if band is not None else torch.empty_like(logits)  # the GEMM's output
    for _ in range(num_iterations):
        message_np = message.numpy()
        for index, (kind, operator, own, label_weight, extra) in enumerate(plans):
            if kind == "lattice":
                operator.message(q_np, message_np, own, label_weight, accumulate=index > 0)
            else:
                scale, taps = extra
                separable_message(
                    q_np,
                    operator.height,
                    operator.width,
                    taps,
                    scale,
                    own,
                    label_weight,
                    scratch,
                    message_np,
                    index > 0,
                )
        if band is not None:
            banded_softmax(message_np, flat_energy, band, mask, masked, fill, q_np)
        else:
            # -U - message mu^T as one GEMM into the spare buffer, then the mask
            torch.addmm(
                torch.from_numpy(flat_energy), message, matrix.t(), beta=-1, alpha=-1, out=spare
            )
            message, spare = spare, message
            if masked:
                message.masked_fill_(mask_tensor, fill)
            torch.softmax(message, dim=-1, out=q)
    return q.reshape(B, N, D), message.reshape(B, N, D)
