"""Sub-pixel refinement of an integer disparity map by one of :data:`SUBPIXEL_METHODS`
(:func:`refine_subpixel`; the methods are described in :mod:`crfstereo.readout`)."""

from __future__ import annotations

import torch

from crfstereo.errors import InputError
from crfstereo.readout.winner_take_all import check_volume

__all__ = ["SUBPIXEL_METHODS", "local_expectation", "refine_subpixel", "window_argmin"]

SUBPIXEL_METHODS = ("parabola", "cost-parabola", "expectation", "q-parabola", "sgm-window", "none")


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
