"""Fused mean-field iterations on the CPU (Numba), used by ``mean_field`` when the appearance
lattice runs on the Numba engine: :func:`fused_mean_field` when nothing needs a gradient, and
:class:`FusedMeanFieldFunction` (the whole unrolled mean field as one autograd Function, its
backward written out) when training.

One inference iteration (``docs/crf.md``, "Engines") touches each ``(B, N, D)`` volume
only a few times and allocates no volume (the smoothness kernel's buffers are per column strip,
about 1 MB each):

1. appearance message, fused into the lattice's slice:
   ``message = w1 * (n^-1/2 K n^-1/2 q - c1 q)`` (``_permutohedral_numba.slice_message``);
2. smoothness message, the separable Gaussian with the normalisation, the self term and the
   label weights fused into its two passes, which run together per column strip so that no
   intermediate volume exists: ``message += w2 * (...)`` (:func:`separable_message`);
3. compatibility, unary, mask and softmax in one pass per pixel when ``mu`` is banded, as the
   paper's and the label-difference priors are (:func:`banded_softmax`: the logits written
   over the message in the last iteration only, ``q`` from them while the row is in cache,
   with a polynomial ``exp`` that LLVM vectorises, as fast as torch's; Numba's ``np.exp`` calls
   a scalar ``expf``, 4x slower); a dense ``mu`` is one GEMM (``M mu^T``), then the same pass
   with the identity as its band (``-U - M mu^T``, the mask, the softmax). A Toeplitz band
   (constant diagonals: both priors) is applied with one coefficient per diagonal
   (:func:`toeplitz_band`), the same sums in the same order.

In training, a compatibility banded by construction (``mean_field(compatibility_band=K)``, the
label-difference prior) is applied by its diagonals in the forward and the backward
(:func:`banded_softmax`, :func:`banded_product`, :func:`banded_outer`) instead of GEMMs, and
the kept messages and scratch volumes come from :data:`POOL` (:class:`BufferPool`), so that a
training step does not write fresh pages for them.

Every kernel computes exactly what the PyTorch path computes, in another summation order
(and, for the softmax, with an ``exp`` of max relative error 0.85 eps in float32, 2.1 in float64).
"""

from __future__ import annotations

import math
import threading

import numpy as np
import torch
from numba import njit, prange, types
from numba.extending import overload
from torch import Tensor

from crfstereo.timing import stage

_BLOCK = 256  # pixels per parallel task
_RING_BYTES = 1 << 20  # one strip's horizontally filtered rows: stays in L2 (2 MiB per core)


@njit(cache=True, fastmath={"contract"})
def _add_rows8(target, a, b, c, d, e, f, g, h, taps, t, overwrite):
    """``target (+)= sum_k taps[t + k] * row_k`` over the 8 rows ``a .. h`` (1-D, one length):
    one pass over ``target`` for 8 taps keeps the loads per multiply-add low."""
    w0, w1, w2, w3 = taps[t], taps[t + 1], taps[t + 2], taps[t + 3]
    w4, w5, w6, w7 = taps[t + 4], taps[t + 5], taps[t + 6], taps[t + 7]
    if overwrite:
        for i in range(target.shape[0]):
            target[i] = (w0 * a[i] + w1 * b[i] + w2 * c[i] + w3 * d[i]) + (
                w4 * e[i] + w5 * f[i] + w6 * g[i] + w7 * h[i]
            )
    else:
        for i in range(target.shape[0]):
            target[i] += (w0 * a[i] + w1 * b[i] + w2 * c[i] + w3 * d[i]) + (
                w4 * e[i] + w5 * f[i] + w6 * g[i] + w7 * h[i]
            )


@njit(cache=True, fastmath={"contract"})
def _add_rows3(target, a, b, c, taps, t, overwrite):
    """``target (+)= taps[t] * a + taps[t + 1] * b + taps[t + 2] * c``."""
    w0, w1, w2 = taps[t], taps[t + 1], taps[t + 2]
    if overwrite:
        for i in range(target.shape[0]):
            target[i] = w0 * a[i] + w1 * b[i] + w2 * c[i]
    else:
        for i in range(target.shape[0]):
            target[i] += w0 * a[i] + w1 * b[i] + w2 * c[i]


@njit(cache=True, fastmath={"contract"})
def _add_rows2(target, a, b, taps, t, overwrite):
    """``target (+)= taps[t] * a + taps[t + 1] * b``."""
    w0, w1 = taps[t], taps[t + 1]
    if overwrite:
        for i in range(target.shape[0]):
            target[i] = w0 * a[i] + w1 * b[i]
    else:
        for i in range(target.shape[0]):
            target[i] += w0 * a[i] + w1 * b[i]


@njit(cache=True, fastmath={"contract"})
def _add_row(target, a, taps, t, overwrite):
    """``target (+)= taps[t] * a``."""
    w0 = taps[t]
    if overwrite:
        for i in range(target.shape[0]):
            target[i] = w0 * a[i]
    else:
        for i in range(target.shape[0]):
            target[i] += w0 * a[i]


@njit(cache=True, fastmath={"contract"})
def _horizontal(target, padded, taps, D):
    """One strip row along W: ``target[j] = sum_t taps[t] padded[j + t]`` for the ``n`` pixels
    ``j`` of ``target`` ``(n * D,)``, ``padded`` ``((n + 2 r) * D,)`` the scaled row with its
    halo (zeros outside the image). Pixel ``j + t``'s labels start at ``(j + t) * D``, so tap
    ``t`` is one contiguous slice: the whole strip row is one long vector per tap."""
    K = taps.shape[0]
    size = target.shape[0]
    t = 0
    while t + 8 <= K:
        _add_rows8(
            target,
            padded[t * D : t * D + size],
            padded[(t + 1) * D : (t + 1) * D + size],
            padded[(t + 2) * D : (t + 2) * D + size],
            padded[(t + 3) * D : (t + 3) * D + size],
            padded[(t + 4) * D : (t + 4) * D + size],
            padded[(t + 5) * D : (t + 5) * D + size],
            padded[(t + 6) * D : (t + 6) * D + size],
            padded[(t + 7) * D : (t + 7) * D + size],
            taps,
            t,
            t == 0,
        )
        t += 8
    while t + 3 <= K:
        _add_rows3(
            target,
            padded[t * D : t * D + size],
            padded[(t + 1) * D : (t + 1) * D + size],
            padded[(t + 2) * D : (t + 2) * D + size],
            taps,
            t,
            t == 0,
        )
        t += 3
    if t + 2 <= K:
        _add_rows2(
            target,
            padded[t * D : t * D + size],
            padded[(t + 1) * D : (t + 1) * D + size],
            taps,
            t,
            t == 0,
        )
        t += 2
    if t < K:
        _add_row(target, padded[t * D : t * D + size], taps, t, t == 0)


@njit(cache=True, fastmath={"contract"})
def _vertical(target, ring, taps, row, height):
    """One strip row along H: ``target = sum_t taps[t] G_x row (row + t - r)`` over the rows
    inside the image (zero padding); image row ``y`` is ``ring[y % (2 r + 1)]``."""
    K = taps.shape[0]
    radius = K // 2
    t = max(0, radius - row)
    end = min(K, height - row + radius)
    first = True
    while t + 8 <= end:
        s = row + t - radius
        _add_rows8(
            target,
            ring[s % K],
            ring[(s + 1) % K],
            ring[(s + 2) % K],
            ring[(s + 3) % K],
            ring[(s + 4) % K],
            ring[(s + 5) % K],
            ring[(s + 6) % K],
            ring[(s + 7) % K],
            taps,
            t,
            first,
        )
        first = False
        t += 8
    while t + 3 <= end:
        s = row + t - radius
        _add_rows3(target, ring[s % K], ring[(s + 1) % K], ring[(s + 2) % K], taps, t, first)
        first = False
        t += 3
    if t + 2 <= end:
        s = row + t - radius
        _add_rows2(target, ring[s % K], ring[(s + 1) % K], taps, t, first)
        first = False
        t += 2
    if t < end:
        _add_row(target, ring[(row + t - radius) % K], taps, t, first)


@njit(cache=True, parallel=True, fastmath={"contract"})
def separable_message(
    q, height, width, taps, scale, self_coefficient, label_weight, out, accumulate, strip
):
    """``out (+)= label_weight * (scale * G(scale * q) - self_coefficient * q)``.

    ``q``, ``out``: ``(B * H * W, D)`` pixel-major; ``G`` the separable Gaussian with ``taps``
    ``(2 r + 1,)`` (zero padding), along W then H; ``scale``, ``self_coefficient``
    ``(B * H * W,)``; ``label_weight`` ``(D,)``; ``strip``: pixels per column strip (0: the
    widest whose ``2 r + 1`` filtered rows fit in ``_RING_BYTES``).

    Both passes are fused per column strip of one image, walking down the rows: each image row
    of the strip (with ``r`` halo pixels each side) is scaled and filtered along W into a ring of
    the last ``2 r + 1`` such rows, and as soon as an output row's window is complete it is
    filtered along H from the ring and the epilogue written. The ring stays in L2, so no
    ``(M, D)`` intermediate is written or read back; strips run in parallel. Sums in ``q``'s
    dtype, multiply-adds may be fused (FMA): the same operator in another rounding.
    """
    M, D = q.shape
    K = taps.shape[0]
    radius = K // 2
    images = M // (height * width)
    if strip <= 0:
        strip = max(8, min(256, _RING_BYTES // (K * D * q.itemsize)))
    strips = (width + strip - 1) // strip
    for task in prange(images * strips):
        image = task // strips
        x0 = (task % strips) * strip
        x1 = min(width, x0 + strip)
        size = (x1 - x0) * D
        begin, end = max(0, x0 - radius), min(width, x1 + radius)  # source columns
        ring = np.empty((K, size), q.dtype)  # G_x (scale q) of image rows y % K, strip only
        padded = np.zeros((x1 - x0 + 2 * radius) * D, q.dtype)  # columns x0 - r .. x1 + r
        summed = np.empty(size, q.dtype)
        for y in range(height + radius):
            if y < height:
                base = (image * height + y) * width
                for column in range(begin, end):
                    factor = scale[base + column]
                    source = q[base + column]
                    offset = (column - x0 + radius) * D
                    target = padded[offset : offset + D]
                    for label in range(D):
                        target[label] = factor * source[label]
                _horizontal(ring[y % K], padded, taps, D)
            row = y - radius  # rows row - r .. row + r (those inside the image) are in the ring
            if row < 0:
                continue
            _vertical(summed, ring, taps, row, height)
            base = (image * height + row) * width
            for x in range(x0, x1):
                pixel = base + x
                target = out[pixel]
                marginal = q[pixel]
                filtered = summed[(x - x0) * D : (x - x0 + 1) * D]
                own, factor = self_coefficient[pixel], scale[pixel]
                if accumulate:
                    for label in range(D):
                        target[label] += label_weight[label] * (
                            factor * filtered[label] - own * marginal[label]
                        )
                else:
                    for label in range(D):
                        target[label] = label_weight[label] * (
                            factor * filtered[label] - own * marginal[label]
                        )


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
        padded[half : half + D] = source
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
            padded[half : half + D] = values[pixel]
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
            padded[half : half + D] = right[pixel]
            row = left[pixel]
            for offset in range(K):
                target, shifted = sums[offset], padded[offset : offset + D]
                for label in range(D):
                    target[label] += row[label] * shifted[label]


def _compatibility_softmax(
    message, energy, energy_scale, diagonals, mu_t, spare, mask, masked, fill, q, logits
):
    """``q = softmax(-energy_scale * energy - message mu^T)`` with the mask (``energy_scale`` a
    scalar of ``q``'s dtype), the logits into ``logits`` (NumPy ``(M, D)``, or ``(0, D)``:
    none), for ``message`` ``(M, D)`` (a tensor): by ``mu``'s
    ``diagonals`` in one pass when given, else ``message mu^T`` by one GEMM into ``spare`` and
    the same pass with the identity as its band."""
    if diagonals is not None:
        banded_softmax(
            message.numpy(), energy, energy_scale, diagonals, mask, masked, fill, q, logits
        )
    else:
        torch.mm(message, mu_t, out=spare)
        identity = np.ones((1, q.shape[1]), q.dtype)
        banded_softmax(spare.numpy(), energy, energy_scale, identity, mask, masked, fill, q, logits)


def fused_mean_field(
    unary: Tensor,
    invalid: Tensor | None,
    kernels: list,
    matrix: Tensor,
    num_iterations: int,
    fill: float,
    *,
    energy_scale: float = 1.0,
) -> tuple[Tensor, Tensor]:
    """Run ``num_iterations`` fused iterations on the energy ``energy_scale * unary``; returns
    ``(q, logits)`` ``(B, N, D)``.

    ``unary`` ``(B, D, H, W)`` CPU energy, read in its own layout (pixel-major when its
    ``(B, H, W, D)`` permutation is contiguous, else label-major: no ``(B, N, D)`` copy);
    ``kernels``: ``(kernel, weight)`` pairs of :class:`~crfstereo.crf.mean_field._Kernel` whose
    filter is a Numba lattice (``fused``) or a :class:`~crfstereo.crf.separable.SeparableGaussian`;
    ``matrix`` the ``(D, D)`` ``mu``.
    """
    from crfstereo.runtime import numba_threads

    B, D, H, W = unary.shape
    N = H * W
    M = B * N
    dtype = unary.dtype
    pixel_major = unary.permute(0, 2, 3, 1)
    if pixel_major.is_contiguous():
        flat_energy = pixel_major.reshape(M, D).numpy()
    else:  # (B, D, N), read block by block by the kernels
        flat_energy = unary.contiguous().reshape(B, D, N).numpy()
    masked = invalid is not None
    mask = invalid.reshape(M, D).contiguous().numpy() if masked else np.zeros((1, D), np.bool_)
    scale = flat_energy.dtype.type(energy_scale)  # the product in the energy's dtype
    q = torch.empty(M, D, dtype=dtype)
    logits = torch.empty(M, D, dtype=dtype)
    numba_threads()
    q_np = q.numpy()
    # q0 = softmax(-U) (masked): the fused kernel with no diagonals; an array of no rows also
    # means "write no logits"
    empty = np.zeros((0, D), flat_energy.dtype)
    first_logits = logits.numpy() if num_iterations == 0 else empty
    with stage("softmax"):
        banded_softmax(
            logits.numpy(), flat_energy, scale, empty, mask, masked, fill, q_np, first_logits
        )
    band = band_of(matrix)
    if band is not None:
        band = toeplitz_band(band.astype(flat_energy.dtype))
    plans = _kernel_plans(kernels, M, dtype)
    label_weights = [
        torch.as_tensor(weight, dtype=dtype).expand(D).contiguous().numpy() for _, weight in kernels
    ]
    message = logits  # the logits of one iteration become the next one's message buffer
    spare = None if band is not None else torch.empty_like(logits)  # the GEMM's output
    for iteration in range(num_iterations):
        message_np = message.numpy()
        for index, (plan, label_weight) in enumerate(zip(plans, label_weights, strict=True)):
            with stage(plan[0]):  # "lattice" or "separable"
                _kernel_message(
                    plan, q_np, message_np, label_weight, accumulate=index > 0, value_bound=1.0
                )
        # the logits in the last iteration only (the result): over the message when banded,
        # over the GEMM's output otherwise (which then becomes the message buffer)
        result = message if band is not None else spare
        out = result.numpy() if iteration == num_iterations - 1 else empty
        with stage("softmax"):
            _compatibility_softmax(
                message, flat_energy, scale, band, matrix.t(), spare, mask, masked, fill, q_np,
                out,
            )  # fmt: skip
        if band is None:
            message, spare = spare, message
    return q.reshape(B, N, D), message.reshape(B, N, D)


# ---------------------------------------------------------------------------- training
# Mean field with autograd as ONE torch.autograd.Function: the forward runs the Numba kernels
# (no autograd graph, no per-operation volumes) and saves the marginals of every iteration
# (and, unless recomputing, each kernel's message); the backward is the exact adjoint of the
# iteration, written out (docs/crf.md, "Training: the whole unrolled mean field as one
# autograd Function"):
#
#   logits_{t+1} = -E - M_t mu^T,   M_t = sum_k w_k * m_k(q_t),   m_k(q) = Kt_k q - c_k q,
#   q_{t+1} = softmax(logits_{t+1}) (masked labels: logit = fill, q = 0),
#
# so with g_l the gradient at logits_{t+1}:  dE -= g_l,  g_M = -g_l mu,  dmu -= g_l^T M_t,
# dw_k += sum_p g_M * m_k,  g_q_t = sum_k w_k * (Kt_k^T g_M - c_k g_M)  (Kt_k^T: the lattice's
# reverse blur order; the symmetrised lattice and the separable Gaussian are symmetric), and
# the softmax's adjoint g_l = q * (g_q - <g_q, q>) gives the gradient at logits_t.
_SAVED_MESSAGE_BYTES = 2 << 30  # keep every iteration's messages up to this size, else recompute


class BufferPool:
    """Large scratch tensors handed from one training step to the next.

    Every tensor above glibc's mmap threshold (32 MiB at most) comes from fresh pages, which
    the kernel zeroes on first touch: on this project's VM that was 1.3 s of a 7.2 s training
    step at 256x512x228 (docs/crf.md). The fused Function takes its kept messages and its
    temporaries from here and gives them back when its backward ends (or, for temporaries,
    when the pass ends), so the next step writes pages that are already mapped. A tensor is
    only ever held by one pass: ``take`` removes it from the pool, so two graphs built before
    either backward get distinct buffers. The marginals are saved for autograd and never pooled
    (a second backward with ``retain_graph`` reads them). At most ``limit_bytes`` are kept
    between passes, the oldest dropped first; :meth:`clear` frees them all.
    """

    def __init__(self, limit_bytes: int) -> None:
        self.limit_bytes = limit_bytes
        self._free: list[Tensor] = []
        self._lock = threading.Lock()

    def take(self, *shape: int, dtype: torch.dtype) -> Tensor:
        """A tensor of this shape and dtype (uninitialised): a pooled one, else a new one."""
        size = torch.Size(shape)
        with self._lock:
            for index, tensor in enumerate(self._free):
                if tensor.shape == size and tensor.dtype == dtype:
                    return self._free.pop(index)
        return torch.empty(size, dtype=dtype)

    def give(self, *tensors: Tensor | None) -> None:
        """Return tensors for a later :meth:`take` (None is skipped)."""
        with self._lock:
            self._free.extend(t for t in tensors if t is not None)
            while self._free and sum(t.nbytes for t in self._free) > self.limit_bytes:
                self._free.pop(0)

    def clear(self) -> None:
        with self._lock:
            self._free.clear()

    @property
    def nbytes(self) -> int:
        with self._lock:
            return sum(t.nbytes for t in self._free)


POOL = BufferPool(_SAVED_MESSAGE_BYTES + (1 << 30))


@njit(cache=True, parallel=True)
def combine_messages(messages, weights, grad_message, combined, grad_weights, with_grads):
    """``combined = sum_k weights[k] * messages[k]`` and, when ``with_grads``, ``grad_weights[k]
    += sum_p grad_message[p] * messages[k, p]``, in one pass over the ``(K, M, D)``
    ``messages`` (``weights``, ``grad_weights`` ``(K, D)``; ``combined``, ``grad_message``
    ``(M, D)``)."""
    K, M, D = messages.shape
    blocks = (M + _BLOCK - 1) // _BLOCK
    # no array expressions outside the prange body: Numba would run each as its own parallel
    # loop, handed out one element at a time (chunk size 1), measured 10x slower
    partial = np.empty((blocks, K, D), grad_weights.dtype)
    for block in prange(blocks):
        sums = partial[block]
        sums[:] = 0.0
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            target = combined[pixel]
            for k in range(K):
                source, weight = messages[k, pixel], weights[k]
                if k == 0:
                    for label in range(D):
                        target[label] = weight[label] * source[label]
                else:
                    for label in range(D):
                        target[label] += weight[label] * source[label]
                if with_grads:
                    gradient, total = grad_message[pixel], sums[k]
                    for label in range(D):
                        total[label] += gradient[label] * source[label]
    if with_grads:
        for block in range(blocks):  # fixed order: the same sums for any thread count
            for k in range(K):
                for label in range(D):
                    grad_weights[k, label] += partial[block, k, label]


@njit(cache=True, parallel=True)
def softmax_adjoint(q, grad_q, grad_energy):
    """``grad_q <- q * (grad_q - <grad_q, q>)`` per pixel (the gradient at the logits of ``q =
    softmax(logits)``; 0 where ``q`` is 0, i.e. on masked labels) and ``grad_energy -=`` it
    (``logits = -energy - ...``). All ``(M, D)``."""
    M, D = q.shape
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            marginal, gradient, energy = q[pixel], grad_q[pixel], grad_energy[pixel]
            inner = 0.0
            for label in range(D):
                inner += gradient[label] * marginal[label]
            for label in range(D):
                value = marginal[label] * (gradient[label] - inner)
                gradient[label] = value
                energy[label] -= value


def _kernel_plans(kernels: list, M: int, dtype: torch.dtype) -> list:
    """``(kind, operator, self_coefficient (M,), extra)`` per kernel, as NumPy buffers; ``extra``
    is ``(scale (M,), taps)`` for the separable Gaussian, None for a lattice."""
    plans = []
    for kernel, _ in kernels:
        own = kernel.self_coefficient.reshape(M).to(dtype).contiguous().numpy()
        if kernel.fused is not None:
            plans.append(("lattice", kernel.fused._numba, own, None))
        else:
            scale = kernel.scale.reshape(M).to(dtype).contiguous().numpy()
            taps = kernel.gaussian._taps.to(dtype).numpy()
            plans.append(("separable", kernel.gaussian, own, (scale, taps)))
    return plans


def _kernel_message(
    plan, values, out, label_weight, *, accumulate, transpose=False, value_bound=None
):
    """``out (+)= label_weight * (Kt x - c x)`` for ``x = values`` ``(M, D)`` (NumPy), with the
    lattice's adjoint when ``transpose`` (the separable Gaussian is its own adjoint).
    ``value_bound`` bounds ``|x|`` where the caller knows it (1 for marginals: a lattice with
    float16 buffers then needs no pass over ``x`` to find it)."""
    kind, operator, own, extra = plan
    if kind == "lattice":
        operator.apply(
            values, out, transpose=transpose, epilogue=(values, own, label_weight, accumulate),
            value_bound=value_bound,
        )  # fmt: skip
    else:
        scale, taps = extra
        separable_message(
            values,
            operator.height,
            operator.width,
            taps,
            scale,
            own,
            label_weight,
            out,
            accumulate,
            0,
        )


class FusedMeanFieldFunction(torch.autograd.Function):
    """``(energy (M, D), mu (D, D), setup, *weights) -> (q (M, D), logits (M, D))`` of
    ``num_iterations`` mean-field iterations; ``weights``: one per kernel, a scalar or ``(D,)``
    tensor. ``setup`` holds what is not differentiated: the kernels' ``plans``
    (:func:`_kernel_plans`), the mask ``invalid`` ``(M, D)`` bool or None, ``num_iterations``,
    the mask ``fill`` and ``recompute`` (the backward recomputes the messages from the saved
    marginals instead of keeping them: one ``(M, D)`` volume per iteration instead of ``1 + K``).
    """

    @staticmethod
    def forward(ctx, energy: Tensor, matrix: Tensor, setup: dict, *weights: Tensor):  # type: ignore[override]
        from crfstereo.runtime import numba_threads

        plans, invalid, fill = setup["plans"], setup["invalid"], setup["fill"]
        M, D = energy.shape
        K = len(plans)
        dtype = energy.dtype
        numba_threads()
        ones = np.ones(D, energy.numpy().dtype)
        stacked = torch.stack([w.detach().to(dtype).expand(D) for w in weights]).numpy()
        unused = np.zeros((K, D), ones.dtype)
        masked = invalid is not None
        mask = invalid.numpy() if masked else np.zeros((1, D), np.bool_)
        empty = np.zeros((0, D), ones.dtype)  # no diagonals; "write no logits"
        logits, q_first = torch.empty(M, D, dtype=dtype), torch.empty(M, D, dtype=dtype)
        T = setup["num_iterations"]
        first = logits.numpy() if T == 0 else empty  # only the last logits are returned
        one = ones.dtype.type(1.0)  # the energy as given (scaled by autograd, upstream)
        banded_softmax(
            empty, energy.numpy(), one, empty, mask, masked, fill, q_first.numpy(), first
        )
        marginals = [q_first]
        # a compatibility zero outside |i - j| <= band by construction (the label-difference
        # prior): applied by its diagonals, fused with the mask and the softmax (no GEMM)
        diagonals = None
        if setup.get("band") is not None:
            diagonals = toeplitz_band(band_of(matrix.detach().to(dtype), half=setup["band"]))
        total = POOL.take(M, D, dtype=dtype) if diagonals is None else None
        combined = POOL.take(M, D, dtype=dtype)
        messages: list[Tensor] = []
        reused = POOL.take(K, M, D, dtype=dtype) if setup["recompute"] else None
        mu_t = matrix.detach().t()
        for iteration in range(T):
            q = marginals[-1].numpy()
            current = reused if reused is not None else POOL.take(K, M, D, dtype=dtype)
            for plan, buffer in zip(plans, current.numpy(), strict=True):
                _kernel_message(plan, q, buffer, ones, accumulate=False, value_bound=1.0)
            combine_messages(current.numpy(), stacked, q, combined.numpy(), unused, False)
            # logits = -(E + M mu^T) (written in the last iteration only), mask and softmax
            q_next = torch.empty(M, D, dtype=dtype)  # kept for the backward
            out = logits.numpy() if iteration == T - 1 else empty
            _compatibility_softmax(
                combined, energy.numpy(), one, diagonals, mu_t, total, mask, masked, fill,
                q_next.numpy(), out,
            )  # fmt: skip
            marginals.append(q_next)
            if reused is None:
                messages.append(current)
        POOL.give(total, combined, reused)
        ctx.setup = setup
        ctx.messages = messages
        ctx.weight_shapes = [w.shape for w in weights]
        ctx.save_for_backward(matrix, *marginals, *weights)
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None
        return marginals[-1], logits

    @staticmethod
    def backward(ctx, grad_q: Tensor | None, grad_logits: Tensor | None):  # type: ignore[override]
        from crfstereo.runtime import numba_threads

        setup = ctx.setup
        plans, invalid, T = setup["plans"], setup["invalid"], setup["num_iterations"]
        saved = ctx.saved_tensors
        matrix, marginals, weights = saved[0], saved[1 : T + 2], saved[T + 2 :]
        M, D = marginals[0].shape
        K = len(plans)
        dtype = marginals[0].dtype
        numba_threads()
        mu = matrix.detach().to(dtype)
        neg_mu = -mu
        stacked = torch.stack([w.detach().to(dtype).expand(D) for w in weights]).numpy()
        ones = np.ones(D, stacked.dtype)
        band = setup.get("band")
        # banded: g_M = -g_l mu by the diagonals of mu^T, and only mu's band differentiated
        transposed = None if band is None else band_of(mu.t(), half=band)
        grad_band = None if band is None else np.zeros((2 * band + 1, D), stacked.dtype)
        partial = None
        if band is not None:
            partial = np.empty((-(-M // _BLOCK), 2 * band + 1, D), stacked.dtype)
        grad_matrix = torch.zeros(D, D, dtype=dtype)
        grad_weights = np.zeros((K, D), stacked.dtype)
        grad_message, combined = POOL.take(M, D, dtype=dtype), POOL.take(M, D, dtype=dtype)
        recomputed = POOL.take(K, M, D, dtype=dtype) if not ctx.messages else None
        # g_l: the gradient at the last logits (the masked ones are constants); dE = -sum g_l
        g_logits = POOL.take(M, D, dtype=dtype)
        if grad_logits is not None:
            g_logits.copy_(grad_logits)
            if invalid is not None:
                g_logits.masked_fill_(invalid, 0.0)
            grad_energy = -g_logits
        else:
            g_logits.zero_()
            grad_energy = torch.zeros(M, D, dtype=dtype)
        if grad_q is not None:
            g_q = grad_message  # free until the first iteration below
            g_q.copy_(grad_q)
            softmax_adjoint(marginals[T].numpy(), g_q.numpy(), grad_energy.numpy())
            g_logits += g_q
        for t in range(T - 1, -1, -1):
            if transposed is not None:
                banded_product(g_logits.numpy(), transposed, grad_message.numpy())
            else:
                torch.mm(g_logits, neg_mu, out=grad_message)  # g_M = -g_l mu
            if recomputed is None:
                messages = ctx.messages[t]
            else:
                messages = recomputed
                q = marginals[t].numpy()
                for plan, buffer in zip(plans, messages.numpy(), strict=True):
                    _kernel_message(plan, q, buffer, ones, accumulate=False, value_bound=1.0)
            combine_messages(
                messages.numpy(), stacked, grad_message.numpy(), combined.numpy(), grad_weights,
                True,
            )  # fmt: skip
            if grad_band is not None:  # the band of dmu -= g_l^T M_t
                banded_outer(g_logits.numpy(), combined.numpy(), partial)
                grad_band -= partial.sum(axis=0)
            else:
                grad_matrix.addmm_(g_logits.t(), combined, alpha=-1)  # dmu -= g_l^T M_t
            # g_q_t = sum_k w_k * (Kt_k^T g_M - c_k g_M), written over g_logits (free now)
            for index, plan in enumerate(plans):
                _kernel_message(
                    plan, grad_message.numpy(), g_logits.numpy(), stacked[index],
                    accumulate=index > 0, transpose=True,
                )  # fmt: skip
            # the gradient at logits_t (t = 0: q_0 = softmax(-E)), and dE -= it
            softmax_adjoint(marginals[t].numpy(), g_logits.numpy(), grad_energy.numpy())
        POOL.give(grad_message, combined, recomputed, g_logits, *(ctx.messages or []))
        if grad_band is not None:
            half = band
            for offset in range(-half, half + 1):
                labels = torch.arange(max(0, -offset), min(D, D - offset))
                grad_matrix[labels, labels + offset] = torch.from_numpy(
                    grad_band[offset + half, labels.numpy()]
                )
        ctx.messages = None
        results = [grad_energy, grad_matrix.to(matrix.dtype), None]
        for grad, shape in zip(torch.from_numpy(grad_weights), ctx.weight_shapes, strict=True):
            results.append(grad.sum().reshape(shape) if len(shape) == 0 else grad)
        return tuple(results)
