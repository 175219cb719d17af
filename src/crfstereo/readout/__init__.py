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

from crfstereo.readout.subpixel import (
    SUBPIXEL_METHODS,
    local_expectation,
    refine_subpixel,
    window_argmin,
)
from crfstereo.readout.winner_take_all import argmax_disparity, check_volume, winner_take_all

__all__ = [
    "SUBPIXEL_METHODS",
    "argmax_disparity",
    "check_volume",
    "local_expectation",
    "refine_subpixel",
    "window_argmin",
    "winner_take_all",
]
