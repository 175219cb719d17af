"""Numba kernels of :func:`crfstereo.losses.disparity_distribution_loss_from_logits`: the CE / PL
loss plus ``alpha * H(Q)`` from the logits in one pass over the volume, and its gradient in one
more (the composite of ``log_softmax``, ``exp``, the entropy and the gathers makes ~15 passes
with their backward; docs/training.md).

Per supervised pixel with logits ``z`` ``(D,)``, ``log q = z - lse(z)``, target weights ``1 - f``
at ``lower`` and ``f`` at ``upper`` (CE: ``f = 0``)::

    loss_p = -((1 - f) log q[lower] + f log q[upper]) + alpha * H,   H = -sum_l q_l log q_l
    d loss_p / d z_k = q_k - t_k - alpha * q_k (log q_k + H)

(``t`` the target weights; ``0 log 0 = 0``). The loss is the mean over the supervised pixels.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from crfstereo.crf._softmax_numba import _exp, _softmax_row

__all__ = ["distribution_loss_forward", "distribution_loss_backward"]

_BLOCK = 256  # pixels per parallel task


@njit(cache=True, fastmath={"contract"})
def _entropy(row, q, normaliser):
    # H = -sum q log q, log q = row - normaliser (0 log 0 = 0)
    total = 0.0
    for label in range(row.shape[0]):
        if q[label] > 0:
            total -= q[label] * (row[label] - normaliser)
    return total


@njit(cache=True, parallel=True)
def distribution_loss_forward(
    logits, pixels, lower, upper, fraction, entropy_weight, normaliser, entropy, partial
):
    """Sum over ``pixels`` of the per-pixel loss, by block into ``partial`` (float64).

    ``logits`` ``(M, D)``; ``pixels`` ``(S,)`` int64 rows of the supervised pixels, ``lower``,
    ``upper`` ``(S,)`` int64 bins and ``fraction`` ``(S,)`` their split; ``normaliser`` and
    ``entropy`` ``(S,)`` receive ``lse(z)`` and ``H`` for the backward; ``partial`` ``(blocks,)``.
    """
    S = pixels.shape[0]
    D = logits.shape[1]
    for block in prange((S + _BLOCK - 1) // _BLOCK):
        scratch = np.empty(D, logits.dtype)
        total = 0.0
        for index in range(block * _BLOCK, min(S, (block + 1) * _BLOCK)):
            row = logits[pixels[index]]
            peak, exp_sum = _softmax_row(row, scratch)  # scratch = q
            lse = peak + math.log(exp_sum)
            h = _entropy(row, scratch, lse)
            f = fraction[index]
            picked = (1 - f) * (row[lower[index]] - lse) + f * (row[upper[index]] - lse)
            normaliser[index] = lse
            entropy[index] = h
            total += -picked + entropy_weight * h
        partial[block] = total


@njit(cache=True, parallel=True, fastmath={"contract"})
def distribution_loss_backward(
    logits, pixels, lower, upper, fraction, entropy_weight, normaliser, entropy, scale, grad
):
    """``grad`` ``(M, D)`` ``= scale * d loss / d logits`` on the rows of ``pixels`` (the other
    rows are not written: the caller zeroes them)."""
    S = pixels.shape[0]
    D = logits.shape[1]
    for block in prange((S + _BLOCK - 1) // _BLOCK):
        for index in range(block * _BLOCK, min(S, (block + 1) * _BLOCK)):
            row, target = logits[pixels[index]], grad[pixels[index]]
            lse, h = normaliser[index], entropy[index]
            for label in range(D):
                log_q = row[label] - lse
                q = _exp(log_q)
                # q log q -> 0 where q underflows to 0
                target[label] = scale * (q - entropy_weight * (q * log_q + q * h))
            f = fraction[index]
            target[lower[index]] -= scale * (1 - f)
            target[upper[index]] -= scale * f
