"""Disparity read-out from a cost volume or label scores, honouring the match mask.

Integer read-out: :func:`winner_take_all` (lowest cost) and :func:`argmax_disparity` (highest
score). Sub-pixel refinement of an integer map, :func:`refine_subpixel`, by one of
:data:`SUBPIXEL_METHODS`:

- ``"parabola"``: MC-CNN's rule, :func:`crfstereo.postprocess.subpixel_enhancement`, on the volume
  the read-out sees (``-log Q`` after the dense CRF, SGM's aggregated ``-Q`` in MC-CNN–CRF–SGM);
- ``"cost-parabola"``: the same parabola on the *matching cost before regularisation* (MC-CNN's
  ``-dot``) at the integer the regulariser chose: the prior picks the label, the data refine it;
- ``"expectation"``: the mean of the CRF marginals ``Q`` over the labels ``d - k .. d + k``
  around the integer ``d`` (a soft-argmax restricted to a window, :func:`local_expectation`);
- ``"q-parabola"``: the parabola on ``-Q`` itself;
- ``"sgm-window"``: the lowest label of MC-CNN's SGM-aggregated matching cost within
  ``d - k .. d + k`` (:func:`window_argmin`), then the parabola on that aggregated cost: the CRF
  picks the neighbourhood, SGM's aggregation of the data picks the label and its fraction (one
  more SGM pass, left view only);
- ``"none"``: the integer map.

A parabola on the CRF's logits equals the parabola on ``-log Q`` (``log Q`` is the logits minus a
per-pixel constant, and the fit ignores constants), so it is not a separate method.

See ``docs/conventions.md``: volumes are ``(B, D, H, W)``, label ``d`` is disparity ``d`` pixels,
``match_mask`` (bool, broadcastable, True = a match exists) marks the entries that may be chosen.
"""

from __future__ import annotations

import numpy as np
import torch

from crfstereo._engine import resolve_engine
from crfstereo.errors import InputError

__all__ = [
    "SUBPIXEL_METHODS",
    "argmax_disparity",
    "check_volume",
    "local_expectation",
    "refine_subpixel",
    "window_argmin",
    "winner_take_all",
]

SUBPIXEL_METHODS = ("parabola", "cost-parabola", "expectation", "q-parabola", "sgm-window", "none")


def check_volume(volume: torch.Tensor, match_mask: torch.Tensor | None, *, what: str) -> None:
    """Raise :class:`InputError` unless ``volume`` is ``(B, D, H, W)`` and the mask broadcasts."""
    if volume.dim() != 4:
        raise InputError(f"expected {what} of shape (B, D, H, W), got {tuple(volume.shape)}")
    if match_mask is not None:
        if match_mask.dtype != torch.bool:
            raise InputError(f"expected a bool match_mask, got {match_mask.dtype}")
        try:
            torch.broadcast_shapes(match_mask.shape, volume.shape)
        except RuntimeError as error:
            raise InputError(
                f"match_mask of shape {tuple(match_mask.shape)} does not broadcast to {what} of "
                f"shape {tuple(volume.shape)}"
            ) from error


def _masked(volume: torch.Tensor, match_mask: torch.Tensor | None, fill: float) -> torch.Tensor:
    if match_mask is None:
        return volume
    return volume.masked_fill(~match_mask, fill)


def winner_take_all(
    cost: torch.Tensor, match_mask: torch.Tensor | None = None, *, engine: str = "auto"
) -> torch.Tensor:
    """Integer disparity of the lowest **cost** over the labels that have a match.

    Args:
        cost: ``(B, D, H, W)`` cost volume (lower is better).
        match_mask: bool, broadcastable to ``cost``; entries without a match are never chosen.
            Label 0 always has a match, so every pixel gets a disparity.
        engine: ``"numba"`` (compiled, CPU, reads any layout in place), ``"torch"`` (the
            reference: ``argmin`` of the masked volume, any device) or ``"auto"`` (numba on CPU
            without gradients when it imports). Ties go to the first label in both.

    Returns:
        ``(B, 1, H, W)`` float disparity in pixels (integer values).

    Example:
        >>> cost = torch.rand(1, 8, 4, 5)
        >>> winner_take_all(cost).shape
        torch.Size([1, 1, 4, 5])
    """
    check_volume(cost, match_mask, what="cost")
    if resolve_engine(engine, cost, what="winner_take_all") == "numba":
        from crfstereo._readout_numba import winner_take_all_kernel, winner_take_all_rows
        from crfstereo.runtime import numba_threads

        B, D, H, W = cost.shape
        out = torch.empty((B, 1, H, W), dtype=cost.dtype)
        mask = (
            match_mask.expand(B, D, H, W).numpy()
            if match_mask is not None
            else np.ones((1, 1, 1, 1), np.bool_)
        )
        numba_threads()
        # rows of x contiguous (label-major): a pass per label along each row; else (SGM's
        # disparity-last buffer) each pixel's labels in one pass
        rows = cost.stride(3) == 1 < cost.stride(1)
        kernel = winner_take_all_rows if rows else winner_take_all_kernel
        kernel(cost.detach().numpy(), mask, match_mask is not None, out[:, 0].numpy())
        return out
    masked = _masked(cost, match_mask, float("inf"))
    return masked.argmin(dim=1, keepdim=True).to(cost.dtype)


def argmax_disparity(score: torch.Tensor, match_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Integer disparity of the highest **score** (e.g. CRF marginals ``Q``); see
    :func:`winner_take_all` for shapes."""
    check_volume(score, match_mask, what="score")
    masked = _masked(score, match_mask, float("-inf"))
    return masked.argmax(dim=1, keepdim=True).to(score.dtype)


def local_expectation(
    disparity: torch.Tensor,
    probability: torch.Tensor,
    match_mask: torch.Tensor | None = None,
    *,
    radius: int = 1,
) -> torch.Tensor:
    """Mean label of ``probability`` restricted to ``[d - radius, d + radius]`` around ``d``.

    ``sum_l l p(l) / sum_l p(l)`` over the window's labels inside ``[0, D - 1]`` that have a
    match; a pixel whose window holds no probability keeps ``d``. With ``radius = 0`` this is
    ``d`` itself; a large radius is the plain soft-argmax (which a second mode drags away).

    Args:
        disparity: ``(B, 1, H, W)`` integer-valued disparities (e.g. the CRF's argmax).
        probability: ``(B, D, H, W)`` non-negative **scores** per label (the CRF marginals ``Q``).
        match_mask: bool broadcastable to ``probability``, or ``None``.
        radius: ``k >= 0``, the half-width of the window in labels.

    Returns:
        ``(B, 1, H, W)`` float disparities in the probability's dtype.

    Example:
        >>> q = torch.tensor([0.0, 0.1, 0.6, 0.3, 0.0]).view(1, 5, 1, 1)
        >>> round(local_expectation(torch.full((1, 1, 1, 1), 2.0), q).item(), 3)
        2.2
    """
    check_volume(probability, match_mask, what="probability")
    if radius < 0:
        raise InputError(f"expected a window radius >= 0 labels, got {radius}")
    B, D, H, W = probability.shape
    if disparity.shape != (B, 1, H, W):
        raise InputError(
            f"expected disparity of shape {(B, 1, H, W)} for probability "
            f"{tuple(probability.shape)}, got {tuple(disparity.shape)}"
        )
    labels, inside, index = _window_labels(disparity, D, radius)
    weight = probability.gather(1, index) * inside
    if match_mask is not None:
        weight = weight * match_mask.expand(B, D, H, W).gather(1, index)
    total = weight.sum(dim=1, keepdim=True)
    mean = (weight * labels.to(probability.dtype)).sum(dim=1, keepdim=True)
    usable = total > 0
    safe_total = torch.where(usable, total, torch.ones_like(total))
    return torch.where(usable, mean / safe_total, disparity.to(probability.dtype))


def _window_labels(disparity: torch.Tensor, num_labels: int, radius: int):
    centre = disparity.to(torch.long)
    offsets = torch.arange(-radius, radius + 1, device=disparity.device).view(1, -1, 1, 1)
    labels = centre + offsets  # (B, 2k+1, H, W)
    return labels, (labels >= 0) & (labels < num_labels), labels.clamp(0, num_labels - 1)


def window_argmin(
    disparity: torch.Tensor,
    cost: torch.Tensor,
    match_mask: torch.Tensor | None = None,
    *,
    radius: int = 1,
) -> torch.Tensor:
    """The label of lowest ``cost`` within ``[d - radius, d + radius]`` around each ``d``.

    Args:
        disparity: ``(B, 1, H, W)`` integer-valued disparities.
        cost: ``(B, D, H, W)`` **cost** (lower is better).
        match_mask: bool broadcastable to ``cost``; labels without a match are never chosen
            (a window without any keeps ``d``).
        radius: ``k >= 0`` labels.

    Returns:
        ``(B, 1, H, W)`` integer-valued float disparities in the cost's dtype.
    """
    check_volume(cost, match_mask, what="cost")
    if radius < 0:
        raise InputError(f"expected a window radius >= 0 labels, got {radius}")
    B, D, H, W = cost.shape
    labels, inside, index = _window_labels(disparity, D, radius)
    usable = inside
    if match_mask is not None:
        usable = usable & match_mask.expand(B, D, H, W).gather(1, index)
    values = cost.gather(1, index).masked_fill(~usable, float("inf"))
    best = index.gather(1, values.argmin(dim=1, keepdim=True))
    keep = ~usable.any(dim=1, keepdim=True)
    return torch.where(keep, disparity.to(torch.long), best).to(cost.dtype)


def refine_subpixel(
    disparity: torch.Tensor,
    method: str,
    *,
    cost: torch.Tensor,
    match_mask: torch.Tensor | None = None,
    data_cost: torch.Tensor | None = None,
    marginals: torch.Tensor | None = None,
    aggregated_cost: torch.Tensor | None = None,
    radius: int = 1,
) -> torch.Tensor:
    """Refine an integer disparity map by ``method`` (one of :data:`SUBPIXEL_METHODS`).

    Args:
        disparity: ``(B, 1, H, W)`` integer-valued disparities.
        method: see the module docstring.
        cost: ``(B, D, H, W)`` the **cost** the integers were read from (``"parabola"``).
        match_mask: bool broadcastable to the volumes, or ``None``.
        data_cost: ``(B, D, H, W)`` the matching **cost** before regularisation
            (``"cost-parabola"``).
        marginals: ``(B, D, H, W)`` the CRF marginals ``Q`` (``"expectation"``, ``"q-parabola"``).
        aggregated_cost: ``(B, D, H, W)`` the SGM-aggregated matching **cost**
            (``"sgm-window"``).
        radius: half-width in labels of the ``"expectation"`` and ``"sgm-window"`` windows.

    Returns:
        ``(B, 1, H, W)`` float disparities.
    """
    from crfstereo.postprocess.subpixel import subpixel_enhancement

    if method not in SUBPIXEL_METHODS:
        raise InputError(
            f"unknown sub-pixel method {method!r}; valid methods: {', '.join(SUBPIXEL_METHODS)}"
        )
    needs = {"cost-parabola": ("data_cost", data_cost), "expectation": ("marginals", marginals)}
    needs["q-parabola"] = ("marginals", marginals)
    needs["sgm-window"] = ("aggregated_cost", aggregated_cost)
    if method in needs and needs[method][1] is None:
        raise InputError(
            f"sub-pixel method {method!r} needs {needs[method][0]}, got None; it applies to a "
            "dense CRF's output (the crf and crf-sgm pipelines)"
        )
    if method == "none":
        return disparity.to(cost.dtype)
    if method == "parabola":
        return subpixel_enhancement(disparity, cost, match_mask)
    if method == "cost-parabola":
        return subpixel_enhancement(disparity, data_cost, match_mask)
    if method == "q-parabola":
        return subpixel_enhancement(disparity, -marginals, match_mask)
    if method == "sgm-window":
        label = window_argmin(disparity, aggregated_cost, match_mask, radius=radius)
        return subpixel_enhancement(label, aggregated_cost, match_mask)
    return local_expectation(disparity, marginals, match_mask, radius=radius)
