"""The separable Gaussian smoothness message of the fused mean field (Numba, CPU), beside
:mod:`crfstereo.crf.separable` (the operator it speeds up, :class:`SeparableGaussian`).

:func:`separable_message` runs the horizontal and the vertical pass together per column strip
(a ring of horizontally filtered rows that stays in L2), with the normalisation, the self term
and the label weights fused in, so no intermediate volume exists
(``crfstereo.crf._mean_field_numba``, step 2 of an iteration).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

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
    t = np.int64(0)  # not the literal 0: one compiled _add_rows8 serves both passes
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
