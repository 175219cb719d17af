"""Procedural stereo pairs with exact dense disparity and occlusion masks (FlyingThings3D-like).

A scene is a stack of planar *layers* seen by a rectified stereo rig: a textured background plane
and ``num_objects`` textured objects (discs, ellipses, rotated rectangles, polygons) at random
depths. Every layer's disparity is affine in the left image, ``d(x, y) = a + b x + c y``
(fronto-parallel when ``b = c = 0``), which is exactly the disparity of a plane in 3-D. Its
texture is a continuous function of the left-image position of the surface point, so both views
see the same surface colour.

Each view is rendered by point sampling with a z-buffer: a ray of the left view at ``(x, y)`` meets
layer ``k`` at ``x_left = x``; a ray of the right view at ``(x_r, y)`` meets it at the ``x_left``
solving ``x_r = x_left - d_k(x_left, y)``, i.e. ``x_left = (x_r + a + c y) / (1 - b)``; the layer
containing that point with the largest disparity (nearest) wins. The right image is therefore
rendered from the scene, not warped from the left one: occlusions and disocclusions are real, and
for a left pixel visible in the right view the right image *at* ``x - d`` has exactly the left
colour (``SyntheticScene.render`` samples the views at any real position; with
``integer_disparity=True`` the pixels themselves match exactly).

Disparity follows ``docs/conventions.md``: left-referenced, ``x_right = x_left - d``, values in
``[0, max_disparity - 1]``. A left pixel is *non-occluded* when its surface point is the visible
one in the right view at ``x - d >= 0`` (the cost-volume match convention).

Example:
    >>> pair = make_synthetic_pair(height=64, width=96, max_disparity=16, seed=0)
    >>> pair.left.shape, pair.disparity.dtype, bool(pair.disparity.max() <= 15)
    ((64, 96, 3), dtype('float32'), True)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import Dataset

from crfstereo.data.sample import StereoSample
from crfstereo.errors import InputError

__all__ = [
    "SyntheticLayer",
    "SyntheticPair",
    "SyntheticScene",
    "SyntheticStereo",
    "make_synthetic_pair",
    "make_synthetic_scene",
]

SHAPES = ("disc", "ellipse", "rectangle", "polygon")
TEXTURES = ("noise", "stripes", "checkers", "marble")

# Value-noise lattices are periodic with this many cells; at the finest cell (2 px) a texture
# repeats only every 512 px, beyond typical disparity ranges.
_NOISE_LATTICE = 256


# --------------------------------------------------------------------------------------------
# Textures: continuous functions of the left-image position of a surface point.
# --------------------------------------------------------------------------------------------


def _smooth_value_noise(u: np.ndarray, v: np.ndarray, lattice: np.ndarray) -> np.ndarray:
    """Periodic value noise in [0, 1]: smoothstep-weighted bilinear lattice interpolation."""
    n = lattice.shape[0]
    u_floor = np.floor(u)
    v_floor = np.floor(v)
    fu = u - u_floor
    fv = v - v_floor
    fu = fu * fu * (3.0 - 2.0 * fu)
    fv = fv * fv * (3.0 - 2.0 * fv)
    i0 = u_floor.astype(np.int64) % n
    j0 = v_floor.astype(np.int64) % n
    i1 = (i0 + 1) % n
    j1 = (j0 + 1) % n
    top = lattice[j0, i0] * (1.0 - fu) + lattice[j0, i1] * fu
    bottom = lattice[j1, i0] * (1.0 - fu) + lattice[j1, i1] * fu
    return top * (1.0 - fv) + bottom * fv


@dataclass(frozen=True, eq=False)
class _Texture:
    kind: str
    origin: tuple[float, float]
    rotation: tuple[float, float]  # (cos, sin)
    palette: np.ndarray  # (3, 3) RGB stops
    period: float
    sharpness: float
    octaves: tuple[tuple[np.ndarray, float, float], ...]  # (lattice, cell px, amplitude)
    detail: tuple[np.ndarray, ...]  # three lattices at 2 px for per-channel colour detail
    detail_amplitude: float
    shading: tuple[float, float]  # multiplicative linear shading gradient (per px)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Colours ``(N, 3)`` float64 (not yet clipped) at left-image positions ``(N,)``."""
        cos, sin = self.rotation
        dx = x - self.origin[0]
        dy = y - self.origin[1]
        u = cos * dx - sin * dy
        v = sin * dx + cos * dy
        fbm = np.zeros_like(u)
        total = 0.0
        for lattice, cell, amplitude in self.octaves:
            fbm += amplitude * _smooth_value_noise(u / cell, v / cell, lattice)
            total += amplitude
        fbm /= total
        if self.kind == "noise":
            t = np.clip(0.5 + 2.2 * (fbm - 0.5), 0.0, 1.0)
        elif self.kind == "stripes":
            t = 0.5 + 0.5 * np.tanh(self.sharpness * np.sin(2.0 * math.pi * u / self.period))
        elif self.kind == "checkers":
            wave = np.sin(2.0 * math.pi * u / self.period) * np.sin(2.0 * math.pi * v / self.period)
            t = 0.5 + 0.5 * np.tanh(self.sharpness * wave)
        else:  # marble: stripes bent by the noise
            t = 0.5 + 0.5 * np.sin(2.0 * math.pi * (u / self.period + 3.0 * fbm))
        # Three-stop palette: t in [0, 0.5] blends stops 0-1, [0.5, 1] stops 1-2.
        low = np.clip(2.0 * t, 0.0, 1.0)[:, None]
        high = np.clip(2.0 * t - 1.0, 0.0, 1.0)[:, None]
        colour = self.palette[0] * (1.0 - low) + self.palette[1] * low
        colour = colour * (1.0 - high) + self.palette[2] * high
        # Fine multi-scale luminance modulation so that no surface is textureless.
        colour = colour * (0.75 + 0.5 * fbm)[:, None]
        detail = np.stack([_smooth_value_noise(u / 2.0, v / 2.0, lat) for lat in self.detail], 1)
        colour = colour + self.detail_amplitude * (detail - 0.5)
        shading = 1.0 + self.shading[0] * dx + self.shading[1] * dy
        return colour * np.clip(shading, 0.6, 1.4)[:, None]


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    """A random RGB colour from HSV with a bias towards saturated mid-tones."""
    hue = rng.uniform(0.0, 6.0)
    saturation = rng.uniform(0.2, 1.0)
    value = rng.uniform(0.25, 1.0)
    chroma = value * saturation
    second = chroma * (1.0 - abs(hue % 2.0 - 1.0))
    sector = int(hue) % 6
    rgb = [
        (chroma, second, 0.0),
        (second, chroma, 0.0),
        (0.0, chroma, second),
        (0.0, second, chroma),
        (second, 0.0, chroma),
        (chroma, 0.0, second),
    ][sector]
    return np.asarray(rgb) + (value - chroma)


def _random_texture(
    rng: np.random.Generator, center: tuple[float, float], extent: float
) -> _Texture:
    kind = TEXTURES[int(rng.integers(len(TEXTURES)))]
    angle = rng.uniform(0.0, 2.0 * math.pi)
    palette = np.stack([_random_colour(rng) for _ in range(3)])
    if rng.uniform() < 0.5:  # a dark and a bright stop for strong contrast
        palette[0] *= rng.uniform(0.1, 0.5)
        palette[2] = 1.0 - (1.0 - palette[2]) * rng.uniform(0.1, 0.5)
    coarsest = max(4.0, min(64.0, extent / rng.uniform(1.5, 4.0)))
    octaves = []
    cell = coarsest
    amplitude = 1.0
    persistence = rng.uniform(0.5, 0.8)
    while cell >= 2.0:
        lattice = rng.uniform(0.0, 1.0, size=(_NOISE_LATTICE, _NOISE_LATTICE))
        octaves.append((lattice, cell, amplitude))
        cell /= 2.0
        amplitude *= persistence
    detail = tuple(rng.uniform(0.0, 1.0, size=(_NOISE_LATTICE, _NOISE_LATTICE)) for _ in range(3))
    shading_strength = rng.uniform(0.0, 0.3) / max(extent, 1.0)
    shading_angle = rng.uniform(0.0, 2.0 * math.pi)
    return _Texture(
        kind=kind,
        origin=(center[0] + rng.uniform(-1e3, 1e3), center[1] + rng.uniform(-1e3, 1e3)),
        rotation=(math.cos(angle), math.sin(angle)),
        palette=palette,
        period=float(rng.uniform(4.0, max(6.0, min(40.0, extent / 2.0)))),
        sharpness=float(rng.uniform(1.5, 6.0)),
        octaves=tuple(octaves),
        detail=detail,
        detail_amplitude=float(rng.uniform(0.06, 0.2)),
        shading=(
            shading_strength * math.cos(shading_angle),
            shading_strength * math.sin(shading_angle),
        ),
    )


# --------------------------------------------------------------------------------------------
# Layers and scenes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SyntheticLayer:
    """One planar surface of a synthetic scene.

    Attributes:
        shape: ``"background"`` (covers everything), ``"disc"``, ``"ellipse"``, ``"rectangle"`` or
            ``"polygon"``.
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


def _bounded_plane(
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


def _random_object(
    rng: np.random.Generator,
    *,
    height: int,
    width: int,
    max_disparity: int,
    slant_probability: float,
    integer_disparity: bool,
) -> SyntheticLayer:
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    size = min(height, width)
    radius = float(math.exp(rng.uniform(math.log(0.06 * size), math.log(0.3 * size))))
    radius = max(radius, 2.0)
    center = (float(rng.uniform(-0.05, 1.05) * width), float(rng.uniform(-0.05, 1.05) * height))
    vertices = None
    axes = None
    if shape in ("disc", "ellipse"):
        across = radius if shape == "disc" else radius * rng.uniform(0.35, 0.9)
        axes = (radius, float(across), float(rng.uniform(0.0, math.pi)))
        extent = radius
    elif shape == "rectangle":
        half_width = radius
        half_height = radius * rng.uniform(0.3, 1.0)
        angle = rng.uniform(0.0, math.pi)
        corners = np.array(
            [[-half_width, -half_height], [half_width, -half_height], [half_width, half_height]]
            + [[-half_width, half_height]]
        )
        rotation = np.array(
            [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
        )
        vertices = corners @ rotation.T + np.asarray(center)
        extent = radius
    else:  # star-shaped random polygon
        count = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0.0, 2.0 * math.pi, size=count))
        radii = radius * rng.uniform(0.45, 1.0, size=count)
        vertices = np.stack([np.cos(angles) * radii, np.sin(angles) * radii], 1) + center
        extent = radius
    if vertices is not None:
        bounds = (
            float(vertices[:, 0].min()),
            float(vertices[:, 0].max()),
            float(vertices[:, 1].min()),
            float(vertices[:, 1].max()),
        )
    else:
        bounds = (center[0] - radius, center[0] + radius, center[1] - radius, center[1] + radius)
    highest = float(max_disparity - 1)
    # Objects sit anywhere between just in front of the farthest background and the rig.
    disparity = float(rng.uniform(0.3, 1.0) * highest)
    if integer_disparity:
        plane = (float(round(disparity)), 0.0, 0.0)
    else:
        plane = _bounded_plane(
            rng,
            center=center,
            box=bounds,
            disparity=disparity,
            low=0.0,
            high=highest,
            max_slope=0.3,
            slanted=rng.uniform() < slant_probability,
        )
    return SyntheticLayer(
        shape=shape,
        plane=plane,
        center=center,
        bounds=bounds,
        texture=_random_texture(rng, center, 2.0 * extent),
        vertices=vertices,
        axes=axes,
    )


def _check_options(height: int, width: int, max_disparity: int, num_objects: int) -> None:
    for name, value, minimum in (
        ("height", height, 8),
        ("width", width, 8),
        ("max_disparity", max_disparity, 2),
        ("num_objects", num_objects, 0),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
            raise InputError(f"expected an integer {name} >= {minimum}, got {value!r}")


def _generator(seed: int | np.random.SeedSequence | np.random.Generator) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed < 0:
        raise InputError(f"expected a non-negative integer seed, got {seed}")
    return np.random.default_rng(seed)


def make_synthetic_scene(
    *,
    height: int,
    width: int,
    max_disparity: int,
    num_objects: int = 10,
    seed: int | np.random.SeedSequence | np.random.Generator,
    slant_probability: float = 0.5,
    integer_disparity: bool = False,
) -> SyntheticScene:
    """Draw a random scene: a slanted background plane plus ``num_objects`` textured objects.

    Args:
        height, width: image size in pixels (at least 8).
        max_disparity: number of disparity labels ``D``; disparities lie in ``[0, D - 1]``, the
            background in its lower third, objects in ``[0.3 (D - 1), D - 1]``.
        num_objects: objects in front of the background (each a disc, ellipse, rotated rectangle
            or polygon).
        seed: an integer, a ``numpy.random.SeedSequence`` or a ``numpy.random.Generator``.
        slant_probability: probability that an object is a slanted plane (|slope| <= 0.3 px per
            px) rather than fronto-parallel.
        integer_disparity: make every surface fronto-parallel at an integer disparity, so that
            the right image is an exact pixel shift of the left one wherever both see a surface.
    """
    _check_options(height, width, max_disparity, num_objects)
    if not 0.0 <= slant_probability <= 1.0:
        raise InputError(f"expected slant_probability in [0, 1], got {slant_probability}")
    rng = _generator(seed)
    highest = float(max_disparity - 1)
    background_high = highest / 3.0
    background_center = (width / 2.0, height / 2.0)
    background_disparity = float(rng.uniform(0.15, 0.75) * background_high)
    if integer_disparity:
        background_plane = (float(round(background_disparity)), 0.0, 0.0)
    else:
        # The right view sees the background up to x_left = (W - 1) + (D - 1): bound it there.
        box = (0.0, float(width - 1 + max_disparity), 0.0, float(height - 1))
        background_plane = _bounded_plane(
            rng,
            center=background_center,
            box=box,
            disparity=background_disparity,
            low=0.0,
            high=background_high,
            max_slope=0.5,
            slanted=True,
        )
    background = SyntheticLayer(
        shape="background",
        plane=background_plane,
        center=background_center,
        bounds=(-math.inf, math.inf, -math.inf, math.inf),
        texture=_random_texture(rng, background_center, float(max(height, width))),
    )
    objects = [
        _random_object(
            rng,
            height=height,
            width=width,
            max_disparity=max_disparity,
            slant_probability=slant_probability,
            integer_disparity=integer_disparity,
        )
        for _ in range(num_objects)
    ]
    return SyntheticScene(
        height=height, width=width, max_disparity=max_disparity, layers=(background, *objects)
    )


@dataclass(frozen=True, eq=False)
class SyntheticPair:
    """A rendered synthetic pair (NumPy, ``(H, W, ...)`` layout).

    Attributes:
        left, right: ``(H, W, 3)`` float32 in ``[0, 1]``.
        disparity: ``(H, W)`` float32, left-referenced (``x_right = x_left - d``), dense.
        nonoccluded_mask: ``(H, W)`` bool, False where the left pixel is hidden in the right view
            or ``x - d < 0``.
        disparity_right: ``(H, W)`` float32, right-referenced (``x_left = x_right + d``).
        nonoccluded_mask_right: ``(H, W)`` bool, False where the right pixel is hidden in the left
            view or ``x + d > W - 1``.
        layer_index: ``(H, W)`` int64, index into ``scene.layers`` of the surface seen in the
            left view (0 = background), like KITTI's object map.
        scene: the scene that was rendered.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    nonoccluded_mask: np.ndarray
    disparity_right: np.ndarray
    nonoccluded_mask_right: np.ndarray
    layer_index: np.ndarray
    scene: SyntheticScene = field(repr=False)


def _photometric(
    image: np.ndarray, rng: np.random.Generator, *, photometric: bool, noise_std: float
) -> np.ndarray:
    if photometric:
        gain = rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, size=3)
        bias = rng.uniform(-0.05, 0.05)
        gamma = rng.uniform(0.85, 1.15)
        image = np.clip(gain * image**gamma + bias, 0.0, 1.0)
    if noise_std > 0:
        image = np.clip(image + rng.normal(0.0, noise_std, size=image.shape), 0.0, 1.0)
    return image


def make_synthetic_pair(
    *,
    height: int,
    width: int,
    max_disparity: int,
    num_objects: int = 10,
    seed: int | np.random.SeedSequence | np.random.Generator,
    photometric: bool = False,
    noise_std: float = 0.0,
    slant_probability: float = 0.5,
    integer_disparity: bool = False,
) -> SyntheticPair:
    """Draw a scene (see :func:`make_synthetic_scene`) and render both views of it.

    Args:
        height, width, max_disparity, num_objects, seed, slant_probability, integer_disparity:
            as in :func:`make_synthetic_scene`.
        photometric: give each view its own random gain (0.85-1.15, +-5 % per channel), bias
            (+-0.05) and gamma (0.85-1.15), like exposure and response differences between
            two cameras.
        noise_std: standard deviation of i.i.d. Gaussian noise added to each view (in [0, 1]
            intensity units) after the photometric change; images are clipped to [0, 1].

    Returns:
        A :class:`SyntheticPair`; the same arguments always give the same arrays.
    """
    if not noise_std >= 0.0:
        raise InputError(f"expected noise_std >= 0, got {noise_std}")
    rng = _generator(seed)
    scene = make_synthetic_scene(
        height=height,
        width=width,
        max_disparity=max_disparity,
        num_objects=num_objects,
        seed=rng,
        slant_probability=slant_probability,
        integer_disparity=integer_disparity,
    )
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    x = x.ravel()
    y = y.ravel()
    left, disparity, layer = scene.render(x, y, view="left")
    right, disparity_right, layer_right = scene.render(x, y, view="right")
    # A left pixel is visible in the right view iff the right ray through x - d meets its layer.
    x_right = x - disparity
    _, seen_from_right, _ = scene._visible(x_right, y, view="right")
    nonoccluded = (x_right >= 0.0) & (seen_from_right == layer)
    x_left = x + disparity_right
    _, seen_from_left, _ = scene._visible(x_left, y, view="left")
    nonoccluded_right = (x_left <= width - 1) & (seen_from_left == layer_right)

    shape = (height, width)
    left = _photometric(left, rng, photometric=photometric, noise_std=noise_std)
    right = _photometric(right, rng, photometric=photometric, noise_std=noise_std)
    assert disparity.min() >= 0.0 and disparity.max() <= max_disparity - 1, (
        disparity.min(),
        disparity.max(),
    )
    return SyntheticPair(
        left=left.reshape(*shape, 3).astype(np.float32),
        right=right.reshape(*shape, 3).astype(np.float32),
        disparity=disparity.reshape(shape).astype(np.float32),
        nonoccluded_mask=nonoccluded.reshape(shape),
        disparity_right=disparity_right.reshape(shape).astype(np.float32),
        nonoccluded_mask_right=nonoccluded_right.reshape(shape),
        layer_index=layer.reshape(shape),
        scene=scene,
    )


class SyntheticStereo(Dataset):
    """A dataset of procedural stereo pairs (see :func:`make_synthetic_pair`), no download.

    Item ``i`` is drawn from ``numpy.random.SeedSequence([seed, i])``, so it does not depend on the
    order of access, on the worker that renders it, or on ``num_samples``.

    Args:
        num_samples: length of the dataset.
        height, width: image size.
        max_disparity: number of disparity labels; reported in each sample's ``max_disparity``.
        seed: dataset seed (non-negative integer).
        **options: further keyword options of :func:`make_synthetic_pair` (``num_objects``,
            ``photometric``, ``noise_std``, ``slant_probability``, ``integer_disparity``).

    Each item is a :class:`~crfstereo.data.sample.StereoSample`: ``left``/``right`` ``(3, H, W)``
    float32 in ``[0, 1]``, ``disparity`` ``(1, H, W)``, ``valid_mask`` all True (dense ground
    truth), ``nonoccluded_mask`` ``(1, H, W)``, name ``"synthetic/{seed}/{index:06d}"``.

    Example:
        >>> dataset = SyntheticStereo(num_samples=4, height=32, width=48, max_disparity=8)
        >>> dataset[3].name, tuple(dataset[3].disparity.shape)
        ('synthetic/0/000003', (1, 32, 48))
    """

    _OPTIONS = ("num_objects", "photometric", "noise_std", "slant_probability", "integer_disparity")

    def __init__(
        self,
        *,
        num_samples: int,
        height: int,
        width: int,
        max_disparity: int,
        seed: int = 0,
        **options: object,
    ) -> None:
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 0:
            raise InputError(f"expected a non-negative integer num_samples, got {num_samples!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"expected a non-negative integer seed, got {seed!r}")
        unknown = sorted(set(options) - set(self._OPTIONS))
        if unknown:
            raise InputError(
                f"unknown SyntheticStereo option(s) {unknown}; valid ones: {list(self._OPTIONS)}"
            )
        _check_options(height, width, max_disparity, int(options.get("num_objects", 0)))
        self.num_samples = num_samples
        self.height = height
        self.width = width
        self.max_disparity = max_disparity
        self.seed = seed
        self.options = dict(options)

    def __len__(self) -> int:
        return self.num_samples

    @property
    def sample_names(self) -> list[str]:
        """The names of the items, in order, without rendering them."""
        return [f"synthetic/{self.seed}/{index:06d}" for index in range(self.num_samples)]

    def pair(self, index: int) -> SyntheticPair:
        """The NumPy :class:`SyntheticPair` behind item ``index`` (with right-view GT, scene)."""
        if not -self.num_samples <= index < self.num_samples:
            raise IndexError(f"index {index} out of range for {self.num_samples} samples")
        index %= self.num_samples
        return make_synthetic_pair(
            height=self.height,
            width=self.width,
            max_disparity=self.max_disparity,
            seed=np.random.SeedSequence([self.seed, index]),
            **self.options,  # type: ignore[arg-type]
        )

    def __getitem__(self, index: int) -> StereoSample:
        pair = self.pair(index)
        index %= self.num_samples
        disparity = torch.from_numpy(pair.disparity)[None]
        return StereoSample(
            left=torch.from_numpy(pair.left).permute(2, 0, 1).contiguous(),
            right=torch.from_numpy(pair.right).permute(2, 0, 1).contiguous(),
            disparity=disparity,
            valid_mask=torch.ones_like(disparity, dtype=torch.bool),
            nonoccluded_mask=torch.from_numpy(pair.nonoccluded_mask)[None],
            name=f"synthetic/{self.seed}/{index:06d}",
            max_disparity=self.max_disparity,
        )

    def __repr__(self) -> str:
        options = "".join(f", {key}={value!r}" for key, value in self.options.items())
        return (
            f"SyntheticStereo(num_samples={self.num_samples}, height={self.height}, "
            f"width={self.width}, max_disparity={self.max_disparity}, seed={self.seed}{options})"
        )
