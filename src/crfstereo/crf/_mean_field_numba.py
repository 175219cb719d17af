"""Fused mean-field iteration on the CPU (Numba), used by ``mean_field`` when nothing needs a
gradient and the appearance lattice runs on the Numba engine.

One iteration (``docs/crf.md``, "Mean field without autograd") touches each ``(B, N, D)`` volume
only a few times and allocates nothing:

1. appearance message, fused into the lattice's slice:
   ``message = w1 * (n^-1/2 K n^-1/2 q - c1 q)`` (``_permutohedral_numba.slice_message``);
2. smoothness message, the separable Gaussian with the normalisation, the self term and the
   label weights fused into its two passes: ``message += w2 * (...)`` (:func:`separable_message`);
3. compatibility, unary and softmax in one pass per pixel (:func:`banded_logits_softmax` when
   ``mu`` is banded, as the paper's and the label-difference priors are; otherwise one GEMM and
   :func:`masked_softmax`). The logits are written over the message.

Every kernel computes exactly what the PyTorch path computes, in another summation order.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange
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


@njit(cache=True)
def _softmax_row(logits, invalid_row, masked, fill, q_row):
    # masked fill, then q = exp(logits - max) / sum, as torch.softmax
    D = logits.shape[0]
    if masked:
        for label in range(D):
            if invalid_row[label]:
                logits[label] = fill
    largest = logits[0]
    for label in range(1, D):
        largest = max(largest, logits[label])
    total = 0.0  # float64 accumulation of the normaliser
    for label in range(D):
        value = np.exp(logits[label] - largest)
        q_row[label] = value
        total += value
    inverse = 1.0 / total
    for label in range(D):
        q_row[label] = q_row[label] * inverse


@njit(cache=True, parallel=True)
def banded_logits_softmax(message, energy, diagonals, invalid, masked, fill, q):
    """``logits[p, l] = -energy[p, l] - sum_o diagonals[o, l] * message[p, l + o - K // 2]``
    (written over ``message``), masked, then ``q = softmax(logits)``; all ``(M, D)``.

    ``diagonals`` ``(K, D)``: ``diagonals[o, l] = mu[l, l + o - K // 2]`` (0 outside the
    matrix), the band of ``mu`` by diagonal so that the inner loop runs over labels.
    ``invalid`` ``(M, D)`` bool, read only when ``masked``.
    """
    M, D = message.shape
    K = diagonals.shape[0]
    half = K // 2
    last = invalid.shape[0] - 1
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        padded = np.zeros(D + 2 * half, message.dtype)  # the message row with zero margins
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            target = message[pixel]
            padded[half : half + D] = target
            unary = energy[pixel]
            for label in range(D):
                target[label] = -unary[label]
            for offset in range(K):
                coefficients = diagonals[offset]
                shifted = padded[offset : offset + D]
                for label in range(D):
                    target[label] -= coefficients[label] * shifted[label]
            _softmax_row(target, invalid[min(pixel, last)], masked, fill, q[pixel])


@njit(cache=True, parallel=True)
def masked_softmax(logits, invalid, masked, fill, q):
    """Mask ``logits`` ``(M, D)`` in place (``invalid`` ``(M, D)`` bool, read only when
    ``masked``) and write ``q = softmax(logits)``."""
    M = logits.shape[0]
    last = invalid.shape[0] - 1
    for block in prange((M + _BLOCK - 1) // _BLOCK):
        for pixel in range(block * _BLOCK, min(M, (block + 1) * _BLOCK)):
            _softmax_row(logits[pixel], invalid[min(pixel, last)], masked, fill, q[pixel])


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
    torch.neg(torch.from_numpy(flat_energy), out=logits)
    masked_softmax(logits.numpy(), mask, masked, fill, q.numpy())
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
            plans.append(("separable", kernel.gaussian, own, label_weight, scale))
            if scratch is None:
                scratch = np.empty((M, D), flat_energy.dtype)
    message = logits  # the logits of one iteration become the next one's message buffer
    spare = None if band is not None else torch.empty_like(logits)  # the GEMM's output
    q_np = q.numpy()
    for _ in range(num_iterations):
        numba_threads()
        message_np = message.numpy()
        for index, (kind, operator, own, label_weight, scale) in enumerate(plans):
            if kind == "lattice":
                operator.message(q_np, message_np, own, label_weight, accumulate=index > 0)
            else:
                taps = operator._taps.to(dtype).numpy()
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
            banded_logits_softmax(message_np, flat_energy, band, mask, masked, fill, q_np)
            continue
        # -U - message mu^T as one GEMM into the spare buffer, then the masked softmax
        torch.addmm(
            torch.from_numpy(flat_energy), message, matrix.t(), beta=-1, alpha=-1, out=spare
        )
        message, spare = spare, message
        masked_softmax(message.numpy(), mask, masked, fill, q_np)
    return q.reshape(B, N, D), message.reshape(B, N, D)
