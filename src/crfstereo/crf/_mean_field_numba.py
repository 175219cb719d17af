"""Fused mean-field iteration on the CPU (Numba), used by ``mean_field`` when nothing needs a
gradient and the appearance lattice runs on the Numba engine.

One iteration (``docs/crf.md``, "Mean field without autograd") touches each ``(B, N, D)`` volume
only a few times and allocates no volume (the smoothness kernel's buffers are per column strip,
about 1 MB each):

1. appearance message, fused into the lattice's slice:
   ``message = w1 * (n^-1/2 K n^-1/2 q - c1 q)`` (``_permutohedral_numba.slice_message``);
2. smoothness message, the separable Gaussian with the normalisation, the self term and the
   label weights fused into its two passes, which run together per column strip so that no
   intermediate volume exists: ``message += w2 * (...)`` (:func:`separable_message`);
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
                    message_np,
                    index > 0,
                    0,  # the strip width that fits the cache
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


# ---------------------------------------------------------------------------- training
# Mean field with autograd as ONE torch.autograd.Function: the forward runs the Numba kernels
# (no autograd graph, no per-operation volumes) and saves the marginals of every iteration
# (and, unless recomputing, each kernel's message); the backward is the exact adjoint of the
# iteration, written out (docs/crf.md, "Training: the fused backward"):
#
#   logits_{t+1} = -E - M_t mu^T,   M_t = sum_k w_k * m_k(q_t),   m_k(q) = Kt_k q - c_k q,
#   q_{t+1} = softmax(logits_{t+1}) (masked labels: logit = fill, q = 0),
#
# so with g_l the gradient at logits_{t+1}:  dE -= g_l,  g_M = -g_l mu,  dmu -= g_l^T M_t,
# dw_k += sum_p g_M * m_k,  g_q_t = sum_k w_k * (Kt_k^T g_M - c_k g_M)  (Kt_k^T: the lattice's
# reverse blur order; the separable Gaussian is symmetric), and the softmax's adjoint
# g_l = q * (g_q - <g_q, q>) gives the gradient at logits_t.
_SAVED_MESSAGE_BYTES = 2 << 30  # keep every iteration's messages up to this size, else recompute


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


def _kernel_message(plan, values, out, label_weight, *, accumulate, transpose=False):
    """``out (+)= label_weight * (Kt x - c x)`` for ``x = values`` ``(M, D)`` (NumPy), with the
    lattice's adjoint when ``transpose`` (the separable Gaussian is its own adjoint)."""
    kind, operator, own, extra = plan
    if kind == "lattice":
        operator.apply(
            values, out, transpose=transpose, epilogue=(values, own, label_weight, accumulate)
        )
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


def _masked_softmax(logits: Tensor, invalid: Tensor | None, fill: float, out: Tensor) -> Tensor:
    if invalid is not None:
        logits.masked_fill_(invalid, fill)
    return torch.softmax(logits, dim=-1, out=out)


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
        marginals = [_masked_softmax(-energy, invalid, fill, torch.empty(M, D, dtype=dtype))]
        messages: list[Tensor] = []
        reused = torch.empty(K, M, D, dtype=dtype) if setup["recompute"] else None
        combined = torch.empty(M, D, dtype=dtype)
        mu_t = matrix.detach().t()
        for _ in range(setup["num_iterations"]):
            q = marginals[-1].numpy()
            current = reused if reused is not None else torch.empty(K, M, D, dtype=dtype)
            for plan, buffer in zip(plans, current.numpy(), strict=True):
                _kernel_message(plan, q, buffer, ones, accumulate=False)
            combine_messages(current.numpy(), stacked, q, combined.numpy(), unused, False)
            # logits = -E - M mu^T, then the mask and the softmax
            logits = torch.addmm(energy, combined, mu_t, beta=-1, alpha=-1)
            marginals.append(_masked_softmax(logits, invalid, fill, torch.empty_like(logits)))
            if reused is None:
                messages.append(current)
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
        stacked = torch.stack([w.detach().to(dtype).expand(D) for w in weights]).numpy()
        ones = np.ones(D, stacked.dtype)
        grad_matrix = torch.zeros(D, D, dtype=dtype)
        grad_weights = np.zeros((K, D), stacked.dtype)
        grad_message = torch.empty(M, D, dtype=dtype)
        combined = torch.empty(M, D, dtype=dtype)
        recomputed = torch.empty(K, M, D, dtype=dtype) if not ctx.messages else None
        # g_l: the gradient at the last logits (the masked ones are constants); dE = -sum g_l
        if grad_logits is not None:
            g_logits = grad_logits.contiguous().clone()
            if invalid is not None:
                g_logits.masked_fill_(invalid, 0.0)
            grad_energy = -g_logits
        else:
            g_logits = torch.zeros(M, D, dtype=dtype)
            grad_energy = torch.zeros(M, D, dtype=dtype)
        if grad_q is not None:
            g_q = grad_q.contiguous().clone()
            softmax_adjoint(marginals[T].numpy(), g_q.numpy(), grad_energy.numpy())
            g_logits += g_q
        for t in range(T - 1, -1, -1):
            torch.mm(g_logits, mu, out=grad_message).neg_()  # g_M = -g_l mu
            if recomputed is None:
                messages = ctx.messages[t]
            else:
                messages = recomputed
                q = marginals[t].numpy()
                for plan, buffer in zip(plans, messages.numpy(), strict=True):
                    _kernel_message(plan, q, buffer, ones, accumulate=False)
            combine_messages(
                messages.numpy(), stacked, grad_message.numpy(), combined.numpy(), grad_weights,
                True,
            )  # fmt: skip
            grad_matrix.addmm_(g_logits.t(), combined, alpha=-1)  # dmu -= g_l^T M_t
            # g_q_t = sum_k w_k * (Kt_k^T g_M - c_k g_M), written over g_logits (free now)
            for index, plan in enumerate(plans):
                _kernel_message(
                    plan, grad_message.numpy(), g_logits.numpy(), stacked[index],
                    accumulate=index > 0, transpose=True,
                )  # fmt: skip
            # the gradient at logits_t (t = 0: q_0 = softmax(-E)), and dE -= it
            softmax_adjoint(marginals[t].numpy(), g_logits.numpy(), grad_energy.numpy())
        ctx.messages = None
        results = [grad_energy, grad_matrix.to(matrix.dtype), None]
        for grad, shape in zip(torch.from_numpy(grad_weights), ctx.weight_shapes, strict=True):
            results.append(grad.sum().reshape(shape) if len(shape) == 0 else grad)
        return tuple(results)
