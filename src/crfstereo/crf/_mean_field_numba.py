"""Fused mean-field iteration on the CPU (Numba), used by ``mean_field`` when nothing needs a
gradient and the appearance lattice runs on the Numba engine.

One iteration (``docs/crf.md``, "Mean field without autograd") touches each ``(B, N, D)`` volume
only a few times and allocates nothing:

1. appearance message, fused into the lattice's slice:
   ``message = w1 * (n^-1/2 K n^-1/2 q - c1 q)`` (``_permutohedral_numba.slice_message``);
2. smoothness message, the separable Gaussian with the normalisation, the self term and the
   label weights fused into its two passes: ``message += w2 * (...)`` (:func:`separable_message`);
3. compatibility, unary and mask in one pass per pixel (:func:`banded_logits` when ``mu`` is
   banded, as the paper's and the label-difference priors are; otherwise one GEMM), written
   over the message, then ``torch.softmax`` into ``q`` (its vectorised ``exp`` is 4x faster
   than a Numba loop calling ``expf``: 0.12 against 0.52 CPU-s at 465750 x 228, measured).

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
            if masked:
                row_mask = invalid[min(pixel, last)]
                for label in range(D):
                    if row_mask[label]:
                        target[label] = fill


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
    torch.neg(torch.from_numpy(flat_energy), out=logits)
    if masked:
        logits.masked_fill_(mask_tensor, fill)
    torch.softmax(logits, dim=-1, out=q)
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
    q_np = q.numpy()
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
            banded_logits(message_np, flat_energy, band, mask, masked, fill)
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
