"""The road-scene layout of the synthetic generator: ground plane, obstacles, skyline and sky.

A KITTI-like scene seen by a rig whose optical axis is parallel to a flat ground, built from the
planar layers of ``crfstereo.data.synthetic_scene`` (so the renderer and its exact occlusion
masks are unchanged):

- **sky** (``layers[0]``, shape ``"background"``): fronto-parallel, disparity in
  ``[0, 0.005 (D - 1)]``;
- **skyline** (``"skyline"``): a fronto-parallel wall of random building-like steps (some gaps)
  at disparity ``d_far`` in ``[0.01, 0.05] (D - 1)``, standing on the ground and reaching up
  to 35 % of the image height above the horizon;
- **ground** (``"ground"``): below the horizon row ``y_h`` (25-50 % of the height) the plane
  ``d = c (y - y_h)``, zero at the horizon and growing linearly to ``d_bottom`` in
  ``[0.3, 0.75] (D - 1)`` at the bottom row. For a camera at height ``h_cam`` over the ground
  this is exact with ``c = B / h_cam`` (B the baseline); its texture is mapped in perspective
  (foreshortened towards the horizon, at most 8 times);
- **obstacles** (``"obstacle"``, ``num_objects`` of them): upright rectangles standing on the
  ground, at a base disparity ``d_b`` log-uniform in ``[1.5 d_far, d_bottom]`` or, one in six,
  in ``[d_bottom, D - 1]`` (nearer than the bottom row, cut by the border like the cars beside
  KITTI's rig). An upright plane's disparity does not change along a column, so a
  fronto-parallel obstacle has ``d = d_b`` and its base row is where the ground has the same
  disparity, ``y_b = y_h + d_b / c``. Its height and width are ``ratio (y_b - y_h)`` pixels,
  ``ratio = size / h_cam`` (log-uniform: height 0.5-2.5, width 0.1-1.5 camera heights, at most
  40 % of the image width), the perspective size of an object of that size. With probability
  ``slant_probability`` it is slightly slanted (``d = d_b + b (x - x_c)``, ``|b| <= 0.08``;
  each column's base still lies on the ground, so its outline is a trapezoid). Two in five are
  **boxes**: the front face plus the side face turned to the optical axis, a plane through the
  viewing direction whose disparity ``d_b (x - c_x) / (x_edge - c_x)`` falls towards the
  principal column ``c_x`` (kept when its slope is at most 0.6 px per px).

Every obstacle face's vertices are ``(top left, top right, base right, base left)`` with the
base on the ground: ``face.disparity_at(base) == ground.disparity_at(base)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from crfstereo.data.synthetic_scene import SyntheticLayer

__all__ = ["make_road_layers"]

# Half-extent of the ground and skyline polygons beyond the image: "everywhere" for the renderer.
_FAR = 1.0e6

Texture = Callable[[np.ndarray, np.ndarray], np.ndarray]
TextureSampler = Callable[[np.random.Generator, tuple[float, float], float], Texture]


@dataclass(frozen=True, eq=False)
class _GroundTexture:
    """A texture laid on the ground plane in perspective: ``(x, y)`` -> ground coordinates."""

    texture: Texture
    center_column: float
    horizon: float
    reference: float  # rows below the horizon where one texture pixel is one image pixel

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        # Depth relative to the reference row (Z / Z_ref = reference / (y - y_h)), capped at 8 so
        # that the horizon is not point-sampled noise; continuous in (x, y).
        rows = np.maximum(y - self.horizon, self.reference / 8.0)
        depth = self.reference / rows
        u = self.center_column + (x - self.center_column) * depth
        v = self.horizon - self.reference * depth  # dv/dy = depth^2: 1 at the reference row
        return self.texture(u, v)


def _face(
    *,
    x_start: float,
    x_end: float,
    offset: float,
    slope_x: float,
    horizon: float,
    ground_slope: float,
    height_ratio: float,
    texture: Texture,
    shape: str,
) -> SyntheticLayer:
    """An upright planar face ``d(x) = offset + slope_x x`` on ``[x_start, x_end]`` that stands on
    the ground (its base row ``y_h + d / c`` in every column) and is ``height_ratio`` camera
    heights tall (its top ``y_h + (1 - height_ratio) d / c``)."""
    x_min, x_max = min(x_start, x_end), max(x_start, x_end)

    def row(x: float, level: float) -> float:  # level 1: the base, 1 - height_ratio: the top
        return horizon + level * (offset + slope_x * x) / ground_slope

    top = 1.0 - height_ratio
    vertices = [(x_min, row(x_min, top)), (x_max, row(x_max, top))]
    vertices += [(x_max, row(x_max, 1.0)), (x_min, row(x_min, 1.0))]
    vertices = np.asarray(vertices)
    return SyntheticLayer(
        shape=shape,
        plane=(float(offset), float(slope_x), 0.0),
        center=(float(vertices[:, 0].mean()), float(vertices[:, 1].mean())),
        bounds=(
            float(vertices[:, 0].min()),
            float(vertices[:, 0].max()),
            float(vertices[:, 1].min()),
            float(vertices[:, 1].max()),
        ),
        texture=texture,
        vertices=vertices,
    )


def _skyline(
    rng: np.random.Generator,
    *,
    width: int,
    height: int,
    max_disparity: int,
    horizon: float,
    base: float,
    disparity: float,
    texture: Texture,
) -> SyntheticLayer:
    """A fronto-parallel wall of random steps from beyond both image borders, base on the ground."""
    x = -float(max_disparity) - 1.0
    end = float(width + max_disparity) + 1.0
    vertices = [(x, base)]
    while x < end:
        step = float(rng.uniform(0.05, 0.25) * width)
        gap = rng.uniform() < 0.2
        top = base if gap else horizon - float(rng.uniform(0.0, 0.35) * height)
        vertices += [(x, top), (min(x + step, end), top)]
        x += step
    vertices.append((vertices[-1][0], base))
    vertices = np.asarray(vertices)
    return SyntheticLayer(
        shape="skyline",
        plane=(disparity, 0.0, 0.0),
        center=(width / 2.0, float(vertices[:, 1].min() + base) / 2.0),
        bounds=(
            float(vertices[:, 0].min()),
            float(vertices[:, 0].max()),
            float(vertices[:, 1].min()),
            base,
        ),
        texture=texture,
        vertices=vertices,
    )


def make_road_layers(
    rng: np.random.Generator,
    *,
    height: int,
    width: int,
    max_disparity: int,
    num_objects: int,
    slant_probability: float,
    texture: TextureSampler,
) -> tuple[SyntheticLayer, ...]:
    """Draw the layers of a road scene (module docstring): sky, skyline, ground, obstacles.

    Args:
        rng: the random generator (consumed in a fixed order, so a seed gives one scene).
        height, width, max_disparity: image size and number of labels ``D``.
        num_objects: obstacles standing on the ground.
        slant_probability: chance that an obstacle's front is slightly slanted.
        texture: ``texture(rng, center, extent)`` draws a surface texture.
    """
    highest = float(max_disparity - 1)
    center_column = float(rng.uniform(0.3, 0.7) * width)
    horizon = float(rng.uniform(0.25, 0.5) * height)
    bottom = float(rng.uniform(0.3, 0.75) * highest)
    ground_slope = bottom / (height - 1 - horizon)
    sky_disparity = float(rng.uniform(0.0, 0.005) * highest)
    far_disparity = float(rng.uniform(0.01, 0.05) * highest)
    image_center = (width / 2.0, height / 2.0)

    sky = SyntheticLayer(
        shape="background",
        plane=(sky_disparity, 0.0, 0.0),
        center=image_center,
        bounds=(-math.inf, math.inf, -math.inf, math.inf),
        texture=texture(rng, image_center, float(max(height, width))),
    )
    skyline = _skyline(
        rng,
        width=width,
        height=height,
        max_disparity=max_disparity,
        horizon=horizon,
        base=horizon + far_disparity / ground_slope,
        disparity=far_disparity,
        texture=texture(rng, (width / 2.0, horizon), float(width)),
    )
    ground_vertices = np.array([[-_FAR, horizon], [_FAR, horizon], [_FAR, _FAR], [-_FAR, _FAR]])
    ground = SyntheticLayer(
        shape="ground",
        plane=(-ground_slope * horizon, 0.0, ground_slope),
        center=(center_column, float(height - 1)),
        bounds=(-_FAR, _FAR, horizon, _FAR),
        texture=_GroundTexture(
            texture=texture(rng, (center_column, float(height - 1)), float(width)),
            center_column=center_column,
            horizon=horizon,
            reference=float(height - 1) - horizon,
        ),
        vertices=ground_vertices,
    )
    layers = [sky, skyline, ground]
    low = 1.5 * far_disparity
    for _ in range(num_objects):
        # Mostly on the visible ground (log-uniform: more far than near); one in six nearer than
        # the bottom row, up to D - 1, cut by the border like the cars beside KITTI's rig.
        near = rng.uniform() < 1.0 / 6.0
        start, stop = (bottom, highest) if near else (max(low, 1e-3), bottom)
        base_disparity = float(math.exp(rng.uniform(math.log(start), math.log(stop))))
        base_disparity = min(max(base_disparity, low), highest)
        rows = base_disparity / ground_slope  # base row - horizon
        width_ratio = float(math.exp(rng.uniform(math.log(0.1), math.log(1.5))))
        half_width = 0.5 * min(width_ratio * rows, 0.4 * width)
        height_ratio = float(math.exp(rng.uniform(math.log(0.5), math.log(2.5))))
        x_center = float(rng.uniform(-0.1, 1.1) * width)
        x_start, x_end = x_center - half_width, x_center + half_width
        is_box = rng.uniform() < 0.4
        slope = 0.0
        if rng.uniform() < slant_probability:
            slope = float(rng.uniform(-0.08, 0.08))
            # Keep d in [low, D - 1] over the face: shrink the slope like bounded_plane does.
            allowed = 0.999 * min(base_disparity - low, highest - base_disparity)
            if abs(slope) * half_width > allowed:
                slope = math.copysign(allowed / half_width, slope)
        front_texture = texture(rng, (x_center, horizon + rows), 2.0 * half_width)
        layers.append(
            _face(
                x_start=x_start,
                x_end=x_end,
                offset=base_disparity - slope * x_center,
                slope_x=slope,
                horizon=horizon,
                ground_slope=ground_slope,
                height_ratio=height_ratio,
                texture=front_texture,
                shape="obstacle",
            )
        )
        if not is_box or x_start <= center_column <= x_end:
            continue  # no side face visible when the box straddles the optical axis
        # The side turned to the axis: a plane through the viewing direction, d ∝ (x - c_x).
        edge = x_end if x_end < center_column else x_start
        edge_disparity = base_disparity + slope * (edge - x_center)
        side_slope = edge_disparity / (edge - center_column)
        depth_ratio = float(rng.uniform(0.6, 0.9))  # far edge's disparity / near edge's
        if abs(side_slope) > 0.6:
            continue
        layers.append(
            _face(
                x_start=edge,
                x_end=center_column + depth_ratio * (edge - center_column),
                offset=-side_slope * center_column,
                slope_x=side_slope,
                horizon=horizon,
                ground_slope=ground_slope,
                height_ratio=height_ratio,
                texture=texture(rng, (edge, horizon + rows), 2.0 * half_width),
                shape="obstacle",
            )
        )
    return tuple(layers)
