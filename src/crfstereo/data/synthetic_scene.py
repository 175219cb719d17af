"""Planar layers and their z-buffered rendering: the geometry of the synthetic scenes.

A :class:`SyntheticScene` is a stack of :class:`SyntheticLayer` surfaces seen by a rectified
stereo rig. Each layer's disparity is affine in the left image, ``d(x, y) = a + b x + c y``, the
disparity of a 3-D plane, and its texture is a continuous function of the left-image position of
the surface point (``crfstereo.data.synthetic_textures``). Layouts that build scenes:
``crfstereo.data.synthetic`` (objects in front of a slanted background) and
``crfstereo.data.synthetic_road`` (ground plane, obstacles, skyline, sky). Disparity follows
``docs/conventions.md``: left-referenced, ``x_right = x_left - d``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from crfstereo.errors import InputError

__all__ = ["SyntheticLayer", "SyntheticScene", "bounded_plane"]


@dataclass(frozen=True, eq=False)
class SyntheticLayer:
    """One planar surface of a synthetic scene.

    Attributes:
        shape: ``"background"`` (covers everything), ``"disc"``, ``"ellipse"``, ``"rectangle"`` or
            ``"polygon"``; the road layout's ``"skyline"``, ``"ground"`` and ``"obstacle"`` are
            polygons too.
        plane: ``(a, b, c)``: disparity ``a + b x + c y`` in left-image pixel coordinates.
        center: shape centre ``(x, y)`` in the left image.
        bounds: ``(x_min, x_max, y_min, y_max)`` of the shape in the left image.
        vertices: ``(K, 2)`` outline for polygons and rectangles, else ``None``.
        axes: ``(semi-axis along, semi-axis across, angle)`` for discs and ellipses, else ``None``.
    """

    shape: str
    plane: tuple[float, float, float]
    center: tuple[float, float]
    bounds: tuple[float, float, float, float]
    texture: Callable[[np.ndarray, np.ndarray], np.ndarray] = field(repr=False)
    vertices: np.ndarray | None = field(default=None, repr=False)
    axes: tuple[float, float, float] | None = None

    def disparity_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Disparity of the plane at left-image positions ``x``, ``y``."""
        a, b, c = self.plane
        return a + b * np.asarray(x, dtype=np.float64) + c * np.asarray(y, dtype=np.float64)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask: left-image positions ``(N,)`` inside the shape."""
        if self.shape == "background":
            return np.ones(x.shape, dtype=bool)
        x_min, x_max, y_min, y_max = self.bounds
        inside = (x >= x_min) & (x <= x_max) & (y >= y_min) & (y <= y_max)
        index = np.flatnonzero(inside)
        px = x[index] - self.center[0]
        py = y[index] - self.center[1]
        if self.axes is not None:
            along, across, angle = self.axes
            cos, sin = math.cos(angle), math.sin(angle)
            u = (cos * px + sin * py) / along
            v = (-sin * px + cos * py) / across
            hit = u * u + v * v <= 1.0
        else:
            assert self.vertices is not None
            # Even-odd crossing rule over the polygon's edges (vertices relative to the centre).
            hit = np.zeros(index.shape, dtype=bool)
            vertices = self.vertices - np.asarray(self.center)
            previous = vertices[-1]
            for current in vertices:
                (x1, y1), (x2, y2) = current, previous
                crosses = (y1 > py) != (y2 > py)
                if y2 != y1:
                    x_cross = x1 + (x2 - x1) * (py - y1) / (y2 - y1)
                    hit ^= crosses & (px < x_cross)
                previous = current
        inside[index] = hit
        return inside


@dataclass(frozen=True, eq=False)
class SyntheticScene:
    """A stack of planar layers seen by a rectified stereo rig; ``layers[0]`` is the background.

    Attributes:
        height, width: image size in pixels.
        max_disparity: number of disparity labels; every visible disparity is in
            ``[0, max_disparity - 1]``.
        layers: the background followed by the objects.
    """

    height: int
    width: int
    max_disparity: int
    layers: tuple[SyntheticLayer, ...]

    def render(
        self, x: np.ndarray, y: np.ndarray, *, view: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point-sample one view at real-valued positions by z-buffering the layers.

        Args:
            x, y: ``(N,)`` positions in the ``view``'s pixel coordinates (pixel centres are the
                integers).
            view: ``"left"`` or ``"right"``.

        Returns:
            ``colour (N, 3)`` float64 in ``[0, 1]`` (no photometric effects or noise),
            ``disparity (N,)`` float64 of the visible surface (for the right view the
            right-referenced disparity, ``x_left = x_right + d``) and ``layer (N,)`` int64, the
            index of the visible layer.
        """
        x = np.asarray(x, dtype=np.float64).ravel()
        y = np.asarray(y, dtype=np.float64).ravel()
        best_disparity, best_layer, best_x_left = self._visible(x, y, view=view)
        colour = np.zeros((x.size, 3))
        for index, layer in enumerate(self.layers):
            where = np.flatnonzero(best_layer == index)
            if where.size:
                colour[where] = layer.texture(best_x_left[where], y[where])
        return np.clip(colour, 0.0, 1.0), best_disparity, best_layer

    def _visible(
        self, x: np.ndarray, y: np.ndarray, *, view: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Z-buffer: disparity, layer index and left-image x of the visible surface point."""
        if view not in ("left", "right"):
            raise InputError(f"expected view 'left' or 'right', got {view!r}")
        best_disparity = np.full(x.shape, -np.inf)
        best_layer = np.full(x.shape, -1, dtype=np.int64)
        best_x_left = np.zeros_like(x)
        for index, layer in enumerate(self.layers):
            a, b, c = layer.plane
            # Right ray: x_r = x_l - (a + b x_l + c y)  =>  x_l = (x_r + a + c y) / (1 - b).
            x_left = x if view == "left" else (x + a + c * y) / (1.0 - b)
            disparity = a + b * x_left + c * y
            nearer = layer.contains(x_left, y) & (disparity > best_disparity)
            best_disparity[nearer] = disparity[nearer]
            best_layer[nearer] = index
            best_x_left[nearer] = x_left[nearer]
        return best_disparity, best_layer, best_x_left


def bounded_plane(
    rng: np.random.Generator,
    *,
    center: tuple[float, float],
    box: tuple[float, float, float, float],
    disparity: float,
    low: float,
    high: float,
    max_slope: float,
    slanted: bool,
) -> tuple[float, float, float]:
    """An affine disparity through ``disparity`` at ``center`` staying in [low, high] on ``box``."""
    if not slanted:
        return (disparity, 0.0, 0.0)
    slope_x, slope_y = rng.uniform(-max_slope, max_slope, size=2)
    x_min, x_max, y_min, y_max = box
    reach_x = max(abs(x_min - center[0]), abs(x_max - center[0]))
    reach_y = max(abs(y_min - center[1]), abs(y_max - center[1]))
    excursion = abs(slope_x) * reach_x + abs(slope_y) * reach_y
    allowed = 0.999 * min(disparity - low, high - disparity)
    if excursion > allowed:
        scale = allowed / excursion
        slope_x *= scale
        slope_y *= scale
    offset = disparity - slope_x * center[0] - slope_y * center[1]
    return (float(offset), float(slope_x), float(slope_y))
