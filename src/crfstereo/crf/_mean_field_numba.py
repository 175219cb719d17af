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

import threading

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from crfstereo.crf._separable_numba import separable_message
from crfstereo.crf._softmax_numba import (
    _BLOCK,
    MAX_BAND,
    band_of,
    banded_outer,
    banded_product,
    banded_softmax,
    marginal_volumes,
    toeplitz_band,
)
from crfstereo.runtime.timing import stage

__all__ = [
    "MAX_BAND",
    "POOL",
    "BufferPool",
    "FusedMeanFieldFunction",
    "band_of",
    "banded_softmax",
    "fused_mean_field",
    "marginal_volumes",
    "separable_message",
    "toeplitz_band",
]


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
