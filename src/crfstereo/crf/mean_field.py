"""Dense-CRF mean field unrolled as a network (CRF-as-RNN), written in **energy space**.

Model (DESIGN.md section 3, ``docs/conventions.md`` "Mean-field sign", ``docs/crf.md``):

- unary energy ``U (B, D, H, W)``: lower = more likely; :class:`MeanFieldCRF` maps MC-CNN's
  similarity to it as ``U = -s * similarity`` with a learnable scale ``s``;
- ``Q0 = softmax(-U)`` over the labels;
- each iteration (paper eq. 4), with ``k_1`` the appearance kernel over
  ``(x / theta_alpha, y / theta_alpha, 255 r / theta_beta, 255 g / theta_beta, 255 b / theta_beta)``
  (image in ``[0, 1]``, so ``theta_beta`` is in 8-bit units) and ``k_2`` the smoothness kernel
  over ``(x / theta_gamma, y / theta_gamma)``:

  1. message passing ``m_k(l) = sum_{j != i} k(f_i, f_j) Q_j(l)`` (self excluded), normalised
     (default ``"symmetric"``: ``n^-1/2 K n^-1/2 Q`` with ``n_i = sum_{j != i} k_ij``);
  2. per-label weighting ``message(l) = w_1(l) m_1(l) + w_2(l) m_2(l)`` (the paper's 1x1
     convolution over the label channels);
  3. compatibility transform ``pairwise(l) = sum_l' mu(l, l') message(l')``;
  4. ``logits = -U - pairwise``; labels without a match get a large negative finite logit;
  5. ``Q = softmax(logits)`` over the labels.

A negative ``mu(l, l')`` therefore attracts (lowers the energy of ``l`` next to ``l'``), which
is what the paper's ``mu(i, j) = -1 + 0.2 |i - j|`` needs to smooth.

Internally everything runs pixel-major ``(B, N, D)`` (labels contiguous) so that the filters,
the compatibility matmul and the softmax stream through memory; the returned ``q`` and ``logits``
are ``(B, D, H, W)`` views of that storage (call ``.contiguous()`` if you need NCHW memory).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch
import torch.utils.checkpoint
from torch import Tensor, nn

from crfstereo.checks import check_broadcastable
from crfstereo.crf.compatibility import (
    FullCompatibility,
    ToeplitzCompatibility,
    apply_compatibility,
    paper_compatibility,
)
from crfstereo.crf.filtering import (
    ENGINES,
    FILTERS,
    LATTICE_FILTERS,
    build_gaussian_filter,
    filter_with_buffers,
)
from crfstereo.crf.messages import (
    _can_fuse,
    _Kernel,
    _label_weight,
    _masked_logit,
    appearance_features,
    smoothness_features,
)
from crfstereo.crf.permutohedral import resolve_lattice_engine
from crfstereo.crf.unmatched import check_unmatched, fill_unmatched, output_label_mask
from crfstereo.errors import InputError
from crfstereo.runtime import LATTICE_BUFFER_CHOICES
from crfstereo.runtime.timing import stage

__all__ = [
    "NORMALIZATIONS",
    "MeanFieldCRF",
    "MeanFieldConfig",
    "MeanFieldResult",
    "appearance_features",
    "mean_field",
    "smoothness_features",
]

NORMALIZATIONS = ("symmetric", "row", "none")
_CHECKPOINT_ELEMENTS = 2**24


class MeanFieldResult(NamedTuple):
    """Marginals ``q`` (similarity: higher = more likely) and energy-space ``logits``, both
    ``(B, D, H, W)``; ``q = softmax(logits, dim=1)``."""

    q: Tensor
    logits: Tensor


def _check_inputs(unary: Tensor, image: Tensor, match_mask: Tensor | None) -> None:
    if not isinstance(unary, Tensor) or unary.ndim != 4 or not unary.is_floating_point():
        raise InputError(
            "expected a floating-point unary energy (B, D, H, W), got "
            f"{getattr(unary, 'shape', type(unary).__name__)}; fix by passing a cost volume"
        )
    B, D, H, W = unary.shape
    if (
        not isinstance(image, Tensor)
        or image.ndim != 4
        or image.shape[0] != B
        or (image.shape[2:] != (H, W))
    ):
        raise InputError(
            f"expected an image (B, 3, H, W) = ({B}, 3, {H}, {W}) matching the unary, got "
            f"{getattr(image, 'shape', type(image).__name__)}"
        )
    if image.shape[1] != 3:
        raise InputError(
            f"expected an RGB image with 3 channels, got {image.shape[1]}; fix by repeating a "
            "grey image to 3 channels"
        )
    if match_mask is not None:
        if not isinstance(match_mask, Tensor) or match_mask.dtype != torch.bool:
            raise InputError(
                "expected a boolean match_mask (True = a match exists), got "
                f"{getattr(match_mask, 'dtype', type(match_mask).__name__)}"
            )
        check_broadcastable(match_mask, unary.shape, "a match_mask broadcastable to")


def mean_field(
    unary: Tensor,
    image: Tensor,
    *,
    num_iterations: int = 5,
    theta_alpha: float = 18.65,
    theta_beta: float = 4.39,
    theta_gamma: float = 2.13,
    kernel_weights: tuple = (18.68, 68.68),
    compatibility: Tensor | Callable[[Tensor], Tensor] | None = None,
    match_mask: Tensor | None = None,
    bilateral_filter: str = "permutohedral-onepass",
    spatial_filter: str = "separable",
    normalization: str = "symmetric",
    self_connection: bool = False,
    checkpoint: bool | None = None,
    engine: str = "auto",
    compatibility_band: int | None = None,
    unary_scale: float | Tensor | None = None,
) -> MeanFieldResult:
    """Mean-field inference of the dense CRF, in energy space (see the module docstring).

    Args:
        unary: ``(B, D, H, W)`` unary **energy** (lower = better), e.g. a cost volume.
        image: ``(B, 3, H, W)`` RGB in ``[0, 1]`` driving the appearance kernel.
        num_iterations: ``T`` unrolled iterations (0 returns ``softmax(-unary)``).
        theta_alpha, theta_beta: appearance widths (pixels, 8-bit colour units).
        theta_gamma: smoothness width (pixels).
        kernel_weights: ``(w1, w2)``: appearance and smoothness weights, each a scalar or a
            ``(D,)`` tensor of per-label weights; a scalar 0 or ``None`` skips that kernel.
        compatibility: ``mu`` as a ``(D, D)`` tensor, or a callable ``(..., D) -> (..., D)``
            applying it (e.g. :class:`~crfstereo.crf.compatibility.ToeplitzCompatibility`);
            default :func:`~crfstereo.crf.compatibility.paper_compatibility`.
        match_mask: bool, broadcastable to ``(B, D, H, W)``, True = a match exists (see
            ``docs/conventions.md``); masked labels get probability 0.
        bilateral_filter, spatial_filter: names in :data:`crfstereo.crf.filtering.FILTERS`.
            The appearance kernel's default is the one-pass lattice (Krähenbühl's blur order;
            its backward applies the reverse order, the exact adjoint), ~20 % faster than the
            exactly symmetric ``"permutohedral"``.
        normalization: ``"symmetric"`` (default, Krähenbühl's ``NORMALIZE_SYMMETRIC``),
            ``"row"`` (weighted mean of the neighbours) or ``"none"`` (raw sums).
        self_connection: include ``j = i`` in the messages (pydensecrf does; the paper's eq. 4
            does not, hence the default False).
        checkpoint: recompute each iteration in the backward pass instead of storing its
            intermediates (``torch.utils.checkpoint``): memory ~ one volume per iteration
            instead of ~8, for ~1.5x the backward time. None (default): on when autograd is
            recording and ``B * N * D > 2^24``. On the fused CPU path (below) it means
            recomputing the kernels' messages from the kept marginals (one volume per
            iteration instead of ``1 + K``); None: on when keeping them would exceed 2 GiB.
        engine: the lattice filters' engine, ``"auto"`` (Numba kernels on the CPU, PyTorch on
            CUDA), ``"numba"`` or ``"torch"``. With the Numba lattice, the symmetric
            normalisation and a ``(D, D)`` compatibility the iterations run fused in Numba:
            without gradients, message, compatibility, unary and softmax in a few passes and no
            fresh volumes; with gradients, the whole mean field is one autograd Function whose
            backward is the written-out adjoint (``docs/crf.md``).
        compatibility_band: ``K``: the ``(D, D)`` compatibility is zero outside ``|i - j| <=
            K`` by construction, as the label-difference prior's matrix
            (:class:`~crfstereo.crf.compatibility.ToeplitzCompatibility`, which
            :class:`MeanFieldCRF` passes): the fused CPU training path then applies it by its
            ``2 K + 1`` diagonals instead of GEMMs and differentiates only those entries (the
            others get a zero gradient there, which the prior's matrix discards anyway; the
            other paths differentiate every entry). Checked: an entry outside the band raises
            ``InputError``. None (default): every entry is differentiated everywhere.
        unary_scale: a scalar (float or one-element tensor, which may require grad): the
            energy is ``unary_scale * unary``. On the fused inference path the kernels apply
            the factor as they read the unary (no scaled volume is made, the same values);
            elsewhere it is one multiplication. None (default): the unary as given.

    Returns:
        :class:`MeanFieldResult` ``(q, logits)``, both ``(B, D, H, W)``.
    """
    _check_inputs(unary, image, match_mask)
    scale = None
    if unary_scale is not None:
        scale = torch.as_tensor(unary_scale, dtype=unary.dtype, device=unary.device)
        if scale.numel() != 1:
            raise InputError(
                f"expected a scalar unary_scale, got shape {tuple(scale.shape)}; fix by "
                "passing a float or a one-element tensor"
            )
        scale = scale.reshape(())
    if num_iterations < 0:
        raise InputError(f"expected num_iterations >= 0, got {num_iterations}")
    if normalization not in NORMALIZATIONS:
        raise InputError(f"expected normalization in {NORMALIZATIONS}, got {normalization!r}")
    for name in (bilateral_filter, spatial_filter):
        if name not in FILTERS:
            raise InputError(
                f"expected a filter name in {sorted(FILTERS)}, got {name!r}; fix by choosing one"
            )
    B, D, H, W = unary.shape
    N = H * W
    image = image.to(unary.dtype)
    # (B, D, H, W) -> (B, N, D): a copy unless the unary is pixel-major; made only where needed
    pixel_major = unary.permute(0, 2, 3, 1)
    like = torch.empty((), dtype=unary.dtype, device=unary.device).expand(B, N, D)
    invalid = None  # (B, N, D) bool, True = no match
    if match_mask is not None:
        # (.., D?, H, W) -> (B, N, D)
        invalid = ~match_mask.expand(B, D, H, W).permute(0, 2, 3, 1).reshape(B, N, D)
    if compatibility is None:
        compatibility = paper_compatibility(D, dtype=unary.dtype, device=unary.device)
    matrix = None
    if isinstance(compatibility, Tensor):
        matrix = compatibility.to(unary.dtype)
        if matrix.shape != (D, D):
            raise InputError(
                f"expected a ({D}, {D}) compatibility for {D} labels, got {tuple(matrix.shape)}"
            )

        def transform(message: Tensor) -> Tensor:
            return apply_compatibility(message, matrix)
    else:
        transform = compatibility
    if compatibility_band is not None:
        if matrix is None or isinstance(compatibility_band, bool) or compatibility_band < 0:
            raise InputError(
                "expected compatibility_band >= 0 with a (D, D) compatibility tensor, got "
                f"{compatibility_band!r} with {type(compatibility).__name__}"
            )
        outside = torch.triu(matrix, compatibility_band + 1) + torch.tril(
            matrix, -compatibility_band - 1
        )
        if bool(outside.detach().ne(0).any()):
            raise InputError(
                f"expected a compatibility that is zero outside |i - j| <= {compatibility_band} "
                "(compatibility_band); fix by passing compatibility_band=None"
            )

    weight_appearance = _label_weight(kernel_weights[0], D, unary, "w1 (appearance weight)")
    weight_smoothness = _label_weight(kernel_weights[1], D, unary, "w2 (smoothness weight)")
    kernels = []
    with torch.no_grad(), stage("filter_build"):  # the lattice build, the normalisations
        if weight_appearance is not None and num_iterations > 0:
            features = appearance_features(
                image.detach(), theta_alpha=theta_alpha, theta_beta=theta_beta
            )
            gaussian = build_gaussian_filter(bilateral_filter, features, engine=engine)
            kernels.append((gaussian, weight_appearance))
        if weight_smoothness is not None and num_iterations > 0:
            features = smoothness_features(image.detach(), theta_gamma=theta_gamma)
            gaussian = build_gaussian_filter(spatial_filter, features, engine=engine)
            kernels.append((gaussian, weight_smoothness))
        kernels = [
            (_Kernel(gaussian, normalization, self_connection, like), weight)
            for gaussian, weight in kernels
        ]

    fill = _masked_logit(unary.dtype)

    def normalise(logits: Tensor, q_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        if invalid is not None:
            logits = (
                logits.masked_fill_(invalid, fill)
                if not torch.is_grad_enabled()
                else logits.masked_fill(invalid, fill)
            )
        if q_out is not None:
            return logits, torch.softmax(logits, dim=-1, out=q_out)
        return logits, torch.softmax(logits, dim=-1)

    # Without autograd the iteration reuses its buffers in place (peak memory, not results).
    inplace = not torch.is_grad_enabled()
    tracked = [unary, *([matrix] if matrix is not None else []), *[w for _, w in kernels]]
    tracked += [scale] if scale is not None else []
    recording = torch.is_grad_enabled() and any(t.requires_grad for t in tracked)
    if not recording and matrix is not None and kernels and _can_fuse(kernels, like):
        from crfstereo.crf._mean_field_numba import fused_mean_field

        factor = 1.0 if scale is None else float(scale)
        with torch.no_grad():  # nothing to differentiate: the inference path
            q, logits = fused_mean_field(
                unary, invalid, kernels, matrix, num_iterations, fill, energy_scale=factor
            )
        q = q.reshape(B, H, W, D).permute(0, 3, 1, 2)  # (B, N, D) -> (B, D, H, W) views
        logits = logits.reshape(B, H, W, D).permute(0, 3, 1, 2)
        return MeanFieldResult(q, logits)
    if scale is not None:
        unary = scale * unary
        pixel_major = unary.permute(0, 2, 3, 1)
    energy = pixel_major.reshape(B, N, D)
    if recording and matrix is not None and kernels and _can_fuse(kernels, energy):
        # training on the CPU: the whole unrolled mean field as one autograd Function
        from crfstereo.crf import _mean_field_numba as fused

        M = B * N
        if checkpoint is None:
            saved = num_iterations * len(kernels) * M * D * energy.element_size()
            checkpoint = saved > fused._SAVED_MESSAGE_BYTES
        setup = {
            "plans": fused._kernel_plans(kernels, M, energy.dtype),
            "invalid": None if invalid is None else invalid.reshape(M, D).contiguous(),
            "num_iterations": num_iterations,
            "fill": fill,
            "recompute": bool(checkpoint),
            # by diagonals where the band is narrow (else the dense GEMMs)
            "band": compatibility_band
            if compatibility_band is not None and 2 * compatibility_band + 1 <= fused.MAX_BAND
            else None,
        }
        q, logits = fused.FusedMeanFieldFunction.apply(
            energy.reshape(M, D).contiguous(), matrix, setup, *[w for _, w in kernels]
        )
        q = q.reshape(B, H, W, D).permute(0, 3, 1, 2)
        logits = logits.reshape(B, H, W, D).permute(0, 3, 1, 2)
        return MeanFieldResult(q, logits)
    if checkpoint is None:
        checkpoint = torch.is_grad_enabled() and B * N * D > _CHECKPOINT_ELEMENTS

    def step(q: Tensor) -> tuple[Tensor, Tensor]:
        # Without autograd the new marginals go into q's storage (dead once the messages are
        # computed): one fresh (B, N, D) volume less per iteration, whose page faults cost more
        # than the arithmetic on it (docs/crf.md). The previous logits are freed before the
        # filtering instead of reused, which would keep one more volume alive at the peak.
        message = None
        for kernel, weight in kernels:
            if inplace:
                if message is None:
                    message = kernel(q, inplace=True).mul_(weight)
                else:
                    message.addcmul_(kernel(q, inplace=True), weight)
            else:
                term = kernel(q) * weight
                message = term if message is None else message + term
        if matrix is not None:
            # logits = -U - message mu^T as one GEMM with beta = alpha = -1
            logits = torch.addmm(
                energy.reshape(B * N, D), message.reshape(B * N, D), matrix.t(), beta=-1, alpha=-1
            ).reshape(B, N, D)
            del message
            return normalise(logits, q if inplace else None)
        pairwise = transform(message)
        del message
        if inplace:
            return normalise(pairwise.neg_().sub_(energy), q)
        return normalise(-energy - pairwise)

    logits, q = normalise(-energy)
    for _ in range(num_iterations if kernels else 0):
        del logits
        if checkpoint and torch.is_grad_enabled():
            # keep only each iteration's input; recompute its inside during backward
            logits, q = torch.utils.checkpoint.checkpoint(step, q, use_reentrant=False)
        else:
            logits, q = step(q)
    # (B, N, D) -> (B, H, W, D) -> (B, D, H, W) views
    q = q.reshape(B, H, W, D).permute(0, 3, 1, 2)
    logits = logits.reshape(B, H, W, D).permute(0, 3, 1, 2)
    return MeanFieldResult(q, logits)


def cost_from_logits(
    logits: Tensor, *, output: str = "negative_log_q", clamp: float = 69.0, marginals: bool = True
) -> tuple[Tensor, Tensor | None]:
    """``(cost, q)`` from a CRF's logits ``(B, D, H, W)``: ``q = softmax`` over the labels and
    ``cost = min(-log q, clamp)`` (``output="negative_log_q"``) or ``-q``
    (``"negative_q"``), both ``(B, D, H, W)`` contiguous; ``q`` is None with
    ``marginals=False`` (the fused pass then writes the cost alone: one volume fewer).

    On the CPU without autograd, for float32 / float64 logits that are pixel-major in memory
    (as :func:`mean_field` returns them), one Numba pass
    (``_softmax_numba.marginal_volumes``) replaces ``log_softmax``, ``exp``, the negation,
    the clamp and two layout copies; otherwise that composite runs (the reference; equal to
    float rounding, tests/crf/test_mean_field_numba.py).
    """
    if output not in ("negative_log_q", "negative_q"):
        raise InputError(f"expected output 'negative_log_q' or 'negative_q', got {output!r}")
    from crfstereo.runtime import numba_available

    B, D, H, W = logits.shape
    rows = logits.permute(0, 2, 3, 1)
    if (
        logits.device.type == "cpu"
        and logits.dtype in (torch.float32, torch.float64)
        and not (torch.is_grad_enabled() and logits.requires_grad)
        and rows.is_contiguous()
        and numba_available()
    ):
        from crfstereo.crf._mean_field_numba import marginal_volumes
        from crfstereo.runtime import numba_threads

        numba_threads()
        cost = torch.empty(B, D, H, W, dtype=logits.dtype)
        q = torch.empty_like(cost) if marginals else cost[:, :, :0, :0]  # no pixels: unwritten
        flat = rows.detach().reshape(B * H * W, D).numpy()
        bound = flat.dtype.type(clamp)
        negate = output == "negative_q"
        marginal_volumes(
            flat,
            B,
            bound,
            negate,
            cost.reshape(B, D, H * W).numpy(),
            q.reshape(B, D, -1).numpy(),
        )
        return cost, q if marginals else None
    log_q = torch.log_softmax(logits, dim=1)
    q = log_q.exp().contiguous()
    if output == "negative_q":
        return -q, q if marginals else None
    return (-log_q).clamp(max=clamp).contiguous(), q if marginals else None


@dataclass(frozen=True)
class MeanFieldConfig:
    """Settings of :class:`MeanFieldCRF` (saved inside checkpoints).

    ``unary_scale`` is the initial ``s`` of ``U = -s * similarity``; ``appearance_weight`` and
    ``smoothness_weight`` initialise every entry of ``w1``, ``w2``; ``compatibility`` is
    ``"full"`` (a ``(D, D)`` matrix) or ``"toeplitz"`` (one prior over ``|i - j| <= max_offset``).
    Both start from the paper's ``mu``. The widths are fixed (not learned), as in the paper.
    ``engine`` chooses the lattice's engine (``"auto"``: Numba on the CPU, PyTorch on CUDA).
    ``unmatched`` treats the labels whose match leaves the other image
    (:mod:`crfstereo.crf.unmatched`): ``"mask"`` (the paper: probability 0) or ``"mean"`` (the
    pixel's mean unary over its matched labels, so the pairwise terms decide them; the CRF then
    returns every label, and :meth:`MeanFieldCRF.label_mask` says which the next stage reads).
    """

    num_iterations: int = 5
    theta_alpha: float = 18.65
    theta_beta: float = 4.39
    theta_gamma: float = 2.13
    appearance_weight: float = 18.68
    smoothness_weight: float = 68.68
    unary_scale: float = 1.0
    compatibility: str = "full"
    max_offset: int = 4
    bilateral_filter: str = "permutohedral-onepass"
    spatial_filter: str = "separable"
    normalization: str = "symmetric"
    engine: str = "auto"
    unmatched: str = "mask"

    def __post_init__(self) -> None:
        check_unmatched(self.unmatched)
        if self.compatibility not in ("full", "toeplitz"):
            raise InputError(
                f"expected compatibility 'full' or 'toeplitz', got {self.compatibility!r}"
            )
        if self.normalization not in NORMALIZATIONS:
            raise InputError(
                f"expected normalization in {NORMALIZATIONS}, got {self.normalization!r}"
            )
        for name in (self.bilateral_filter, self.spatial_filter):
            if name not in FILTERS:
                raise InputError(f"expected a filter name in {sorted(FILTERS)}, got {name!r}")
        if self.num_iterations < 0:
            raise InputError(f"expected num_iterations >= 0, got {self.num_iterations}")
        if self.engine not in ENGINES:
            raise InputError(f"expected a lattice engine in {ENGINES}, got {self.engine!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class MeanFieldCRF(nn.Module):
    """Learnable dense CRF (thin module over :func:`mean_field`).

    Parameters: ``unary_scale`` ``s`` (scalar, ``U = -s * similarity``), ``appearance_weight``
    ``w1`` and ``smoothness_weight`` ``w2`` (``(D,)`` each), and ``compatibility`` (a
    :class:`FullCompatibility` or :class:`ToeplitzCompatibility`).

    Example:
        >>> import torch
        >>> crf = MeanFieldCRF(MeanFieldConfig(num_iterations=2), num_labels=8)
        >>> result = crf(torch.rand(1, 8, 12, 16), torch.rand(1, 3, 12, 16))
        >>> result.q.shape
        torch.Size([1, 8, 12, 16])
    """

    def __init__(self, config: MeanFieldConfig | None = None, num_labels: int = 228) -> None:
        super().__init__()
        config = MeanFieldConfig() if config is None else config
        if num_labels < 1:
            raise InputError(f"expected num_labels >= 1, got {num_labels}")
        self.config = config
        self.num_labels = num_labels
        self.unary_scale = nn.Parameter(torch.tensor(float(config.unary_scale)))
        self.appearance_weight = nn.Parameter(torch.full((num_labels,), config.appearance_weight))
        self.smoothness_weight = nn.Parameter(torch.full((num_labels,), config.smoothness_weight))
        if config.compatibility == "full":
            self.compatibility = FullCompatibility(num_labels)
        else:
            self.compatibility = ToeplitzCompatibility(config.max_offset)

    def with_num_labels(self, num_labels: int) -> MeanFieldCRF:
        """This CRF for another label count: the per-label kernel weights are cut to the first
        ``num_labels`` disparities, or extended with the last one's value; the label-difference
        (Toeplitz) compatibility is shared by every ``D``, so it carries over as is. A full
        ``(D, D)`` compatibility belongs to its ``D`` and raises ``InputError``."""
        if num_labels == self.num_labels:
            return self
        if self.config.compatibility != "toeplitz":
            raise InputError(
                f"this CRF has a full ({self.num_labels}, {self.num_labels}) compatibility, "
                f"which does not transfer to {num_labels} labels; run with --max-disparity "
                f"{self.num_labels}, or train with compatibility='toeplitz'"
            )
        other = MeanFieldCRF(self.config, num_labels=num_labels).to(self.unary_scale.device)
        with torch.no_grad():
            other.unary_scale.copy_(self.unary_scale)
            other.compatibility.prior.copy_(self.compatibility.prior)
            for name in ("appearance_weight", "smoothness_weight"):
                values = getattr(self, name)
                index = torch.arange(num_labels, device=values.device).clamp(max=values.numel() - 1)
                getattr(other, name).copy_(values[index])
        return other

    def label_mask(self, match_mask: Tensor | None) -> Tensor | None:
        """The labels this CRF's output ranges over: ``match_mask`` with ``unmatched="mask"``,
        every label (a mask of True of its shape) with ``"mean"``."""
        return output_label_mask(self.config.unmatched, match_mask)

    def forward(
        self,
        similarity: Tensor,
        image: Tensor,
        match_mask: Tensor | None = None,
        *,
        from_cost: bool = False,
        lattice_buffers: str | None = None,
    ) -> MeanFieldResult:
        """``similarity`` ``(B, D, H, W)`` (higher = better), ``image`` ``(B, 3, H, W)`` in
        ``[0, 1]`` -> :class:`MeanFieldResult` ``(q, logits)``, each ``(B, D, H, W)``.

        ``from_cost``: the volume is a matching cost (lower = better) standing for the
        similarity ``-cost``; the negation goes into the unary scale (the energy ``s * cost``,
        the same values), so no negated volume is made. ``lattice_buffers``: the precision of
        the appearance lattice's buffers for this call instead of the one the config's filter
        names (:func:`run_bilateral_filter`; the pipelines pass ``"auto"``)."""
        if not isinstance(similarity, Tensor) or similarity.ndim != 4:
            raise InputError(
                "expected a similarity volume (B, D, H, W), got "
                f"{getattr(similarity, 'shape', type(similarity).__name__)}"
            )
        if similarity.shape[1] != self.num_labels:
            raise InputError(
                f"expected {self.num_labels} labels (dim 1 of the similarity volume), got "
                f"{similarity.shape[1]}; fix by building MeanFieldCRF(num_labels="
                f"{similarity.shape[1]})"
            )
        config = self.config
        dtype = similarity.dtype
        if config.unmatched == "mean" and match_mask is not None:
            similarity, match_mask = fill_unmatched(similarity, match_mask), None

        def compatibility(message: Tensor) -> Tensor:
            return self.compatibility(message.to(dtype))

        if not torch.is_grad_enabled() or (
            similarity.device.type == "cpu" and config.engine != "torch"
        ):
            # the (D, D) matrix (differentiable in the parameters) lets mean_field fuse the
            # compatibility with the unary and the softmax: in inference (banded for the
            # label-difference prior) and in CPU training (the fused autograd Function)
            compatibility = self.compatibility.as_matrix(self.num_labels).to(dtype)
        band = None
        if isinstance(self.compatibility, ToeplitzCompatibility) and isinstance(
            compatibility, Tensor
        ):
            band = self.compatibility.max_offset  # its matrix is zero outside the band

        scale = self.unary_scale.to(dtype)
        return mean_field(
            similarity,
            image,
            unary_scale=scale if from_cost else -scale,
            num_iterations=config.num_iterations,
            theta_alpha=config.theta_alpha,
            theta_beta=config.theta_beta,
            theta_gamma=config.theta_gamma,
            kernel_weights=(self.appearance_weight.to(dtype), self.smoothness_weight.to(dtype)),
            compatibility=compatibility,
            match_mask=match_mask,
            bilateral_filter=config.bilateral_filter
            if lattice_buffers is None
            else run_bilateral_filter(
                config.bilateral_filter, lattice_buffers, similarity.device, config.engine
            ),
            spatial_filter=config.spatial_filter,
            normalization=config.normalization,
            engine=config.engine,
            compatibility_band=band,
        )


def run_bilateral_filter(
    name: str, lattice_buffers: str, device: torch.device, engine: str = "auto"
) -> str:
    """The appearance filter to run for a config's filter ``name`` under ``lattice_buffers``.

    ``"auto"`` (what the pipelines pass by default) gives float16 buffers to a lattice filter
    whose name sets no precision (``permutohedral``, ``permutohedral-onepass``) in inference
    (autograd off) where the compiled Numba engine runs them (``engine`` not ``"torch"``, a
    CPU ``device`` with float16 conversions in hardware): half the lattice's memory traffic,
    and results on the dev pairs that differ from float32's in the third decimal of bad3 at
    most (docs/crf.md). Training, CUDA, the PyTorch engine and names that set a precision
    keep the name. ``"float32"``, ``"float16"`` and ``"bfloat16"`` set that precision on any
    lattice filter (:func:`~crfstereo.crf.filtering.filter_with_buffers`).
    """
    if lattice_buffers not in LATTICE_BUFFER_CHOICES:
        raise InputError(
            f"expected lattice buffers in {LATTICE_BUFFER_CHOICES}, got {lattice_buffers!r}"
        )
    if lattice_buffers != "auto":
        return filter_with_buffers(name, lattice_buffers)
    if name not in LATTICE_FILTERS or filter_with_buffers(name, "float32") != name:
        return name
    if torch.is_grad_enabled() or engine == "torch":
        return name
    if resolve_lattice_engine("auto", torch.device(device), torch.float16) != "numba":
        return name
    return filter_with_buffers(name, "float16")
