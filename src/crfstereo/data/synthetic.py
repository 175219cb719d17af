"""Procedural stereo pairs with exact dense disparity and occlusion masks (FlyingThings3D-like).

A scene is a stack of planar *layers* seen by a rectified stereo rig: a textured background plane
and ``num_objects`` textured objects (discs, ellipses, rotated rectangles, polygons) at random
depths. Every layer's disparity is affine in the left image, ``d(x, y) = a + b x + c y``
(fronto-parallel when ``b = c = 0``), which is exactly the disparity of a plane in 3-D. Its
texture is a continuous function of the left-image position of the surface point, so both views
see the same surface colour. Two layouts: ``"objects"`` (this module) and ``"road"`` (a ground
plane with obstacles, skyline and sky: ``crfstereo.data.synthetic_road``); textures are procedural
patterns or photographs (``crfstereo.data.synthetic_textures``); layers and the renderer live in
``crfstereo.data.synthetic_scene``. See ``docs/synthetic.md``.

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
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from torch.utils.data import Dataset

from crfstereo.data.sample import StereoSample
from crfstereo.data.synthetic_road import make_road_layers
from crfstereo.data.synthetic_scene import SyntheticLayer, SyntheticScene, bounded_plane
from crfstereo.data.synthetic_textures import (
    TEXTURE_SOURCES,
    TEXTURES,  # noqa: F401  (re-exported)
    PhotoLibrary,
    TextureSampler,
)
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
LAYOUTS = ("objects", "road")


def _random_object(
    rng: np.random.Generator,
    *,
    height: int,
    width: int,
    max_disparity: int,
    slant_probability: float,
    integer_disparity: bool,
    texture: TextureSampler,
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
        plane = bounded_plane(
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
        texture=texture(rng, center, 2.0 * extent),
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


def _texture_sampler(
    *,
    layout: str,
    textures: str,
    photo_roots: Sequence[str | os.PathLike],
    scikit_image_photos: bool,
    integer_disparity: bool,
) -> TextureSampler:
    """Check the layout and texture options; the texture sampler they select."""
    if layout not in LAYOUTS:
        raise InputError(f"unknown layout {layout!r}; expected one of: {', '.join(LAYOUTS)}")
    if textures not in TEXTURE_SOURCES:
        raise InputError(
            f"unknown textures {textures!r}; expected one of: {', '.join(TEXTURE_SOURCES)}"
        )
    if layout == "road" and integer_disparity:
        raise InputError(
            "integer_disparity=True needs layout='objects': the road layout's ground is slanted"
        )
    if textures == "procedural":
        if photo_roots:
            raise InputError(
                "photo_roots is only used by photo textures; pass textures='photo' or 'mixed'"
            )
        return TextureSampler("procedural")
    library = PhotoLibrary.from_options(
        photo_roots=photo_roots, scikit_image_photos=scikit_image_photos
    )
    return TextureSampler(textures, library)


def make_synthetic_scene(
    *,
    height: int,
    width: int,
    max_disparity: int,
    num_objects: int = 10,
    seed: int | np.random.SeedSequence | np.random.Generator,
    slant_probability: float = 0.5,
    integer_disparity: bool = False,
    layout: str = "objects",
    textures: str = "procedural",
    photo_roots: Sequence[str | os.PathLike] = (),
    scikit_image_photos: bool = True,
) -> SyntheticScene:
    """Draw a random scene: a slanted background plane plus ``num_objects`` textured objects
    (``layout="objects"``), or a road scene (``layout="road"``, see
    ``crfstereo.data.synthetic_road``).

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
            the right image is an exact pixel shift of the left one wherever both see a surface
            (``"objects"`` layout only).
        layout: ``"objects"`` or ``"road"`` (ground plane, ``num_objects`` obstacles standing
            on it, skyline and sky; ``slant_probability`` slants obstacle fronts slightly).
        textures: ``"procedural"`` (patterns), ``"photo"`` (photographs sampled at a random
            affine map of the surface point) or ``"mixed"`` (each surface either, 1/2 each).
        photo_roots: folders whose images (directly inside, sorted by name) photo textures use,
            besides the scikit-image photos; read at run time, cached per process.
        scikit_image_photos: include the photographs shipped with scikit-image.
    """
    _check_options(height, width, max_disparity, num_objects)
    if not 0.0 <= slant_probability <= 1.0:
        raise InputError(f"expected slant_probability in [0, 1], got {slant_probability}")
    texture = _texture_sampler(
        layout=layout,
        textures=textures,
        photo_roots=photo_roots,
        scikit_image_photos=scikit_image_photos,
        integer_disparity=integer_disparity,
    )
    rng = _generator(seed)
    if layout == "road":
        layers = make_road_layers(
            rng,
            height=height,
            width=width,
            max_disparity=max_disparity,
            num_objects=num_objects,
            slant_probability=slant_probability,
            texture=texture,
        )
        return SyntheticScene(
            height=height, width=width, max_disparity=max_disparity, layers=layers
        )
    highest = float(max_disparity - 1)
    background_high = highest / 3.0
    background_center = (width / 2.0, height / 2.0)
    background_disparity = float(rng.uniform(0.15, 0.75) * background_high)
    if integer_disparity:
        background_plane = (float(round(background_disparity)), 0.0, 0.0)
    else:
        # The right view sees the background up to x_left = (W - 1) + (D - 1): bound it there.
        box = (0.0, float(width - 1 + max_disparity), 0.0, float(height - 1))
        background_plane = bounded_plane(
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
        texture=texture(rng, background_center, float(max(height, width))),
    )
    objects = [
        _random_object(
            rng,
            height=height,
            width=width,
            max_disparity=max_disparity,
            slant_probability=slant_probability,
            integer_disparity=integer_disparity,
            texture=texture,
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


def _view_differences(
    left: np.ndarray, right: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Two cameras: the right view's own exposure and response, independent sensor noise."""
    gain = rng.uniform(0.8, 1.2) * rng.uniform(0.97, 1.03, size=3)
    gamma = rng.uniform(0.8, 1.25)
    right = np.clip(gain * right**gamma, 0.0, 1.0)
    noisy = []
    for image in (left, right):
        std = rng.uniform(0.002, 0.02)
        noisy.append(np.clip(image + rng.normal(0.0, std, size=image.shape), 0.0, 1.0))
    return noisy[0], noisy[1]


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
    layout: str = "objects",
    textures: str = "procedural",
    photo_roots: Sequence[str | os.PathLike] = (),
    scikit_image_photos: bool = True,
    view_differences: bool = False,
    max_blur_sigma: float = 0.0,
) -> SyntheticPair:
    """Draw a scene (see :func:`make_synthetic_scene`) and render both views of it.

    Args:
        height, width, max_disparity, num_objects, seed, slant_probability, integer_disparity,
        layout, textures, photo_roots, scikit_image_photos: as in :func:`make_synthetic_scene`.
        photometric: give each view its own random gain (0.85-1.15, +-5 % per channel), bias
            (+-0.05) and gamma (0.85-1.15), like exposure and response differences between
            two cameras.
        noise_std: standard deviation of i.i.d. Gaussian noise added to each view (in [0, 1]
            intensity units) after the photometric change; images are clipped to [0, 1].
        view_differences: two different cameras: the right view gets a gain 0.8-1.2 (+-3 % per
            channel) and a gamma 0.8-1.25, then each view independent Gaussian noise of its own
            standard deviation (0.002-0.02), after ``photometric`` and ``noise_std``.
        max_blur_sigma: blur each view with a Gaussian of its own sigma, uniform in
            ``[0, max_blur_sigma]`` pixels (before the photometric changes; 0 = no blur).
            Ground truth is unchanged by all of these.

    Returns:
        A :class:`SyntheticPair`; the same arguments always give the same arrays.
    """
    if not noise_std >= 0.0:
        raise InputError(f"expected noise_std >= 0, got {noise_std}")
    if not 0.0 <= max_blur_sigma < math.inf:
        raise InputError(f"expected a finite max_blur_sigma >= 0 (pixels), got {max_blur_sigma}")
    if not isinstance(view_differences, bool):
        raise InputError(f"expected view_differences True or False, got {view_differences!r}")
    rng = _generator(seed)
    scene = make_synthetic_scene(
        height=height,
        width=width,
        max_disparity=max_disparity,
        num_objects=num_objects,
        seed=rng,
        slant_probability=slant_probability,
        integer_disparity=integer_disparity,
        layout=layout,
        textures=textures,
        photo_roots=photo_roots,
        scikit_image_photos=scikit_image_photos,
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
    if max_blur_sigma > 0:  # each option draws only when set: default seeds keep their pairs
        left, right = (
            gaussian_filter(
                image.reshape(*shape, 3), sigma=(sigma, sigma, 0.0), mode="nearest"
            ).reshape(-1, 3)
            for image, sigma in zip(
                (left, right), rng.uniform(0.0, max_blur_sigma, size=2), strict=True
            )
        )
    left = _photometric(left, rng, photometric=photometric, noise_std=noise_std)
    right = _photometric(right, rng, photometric=photometric, noise_std=noise_std)
    if view_differences:
        left, right = _view_differences(left, right, rng)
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
            ``photometric``, ``noise_std``, ``slant_probability``, ``integer_disparity``,
            ``layout``, ``textures``, ``photo_roots``, ``scikit_image_photos``,
            ``view_differences``, ``max_blur_sigma``), checked here (photo folders included).

    Each item is a :class:`~crfstereo.data.sample.StereoSample`: ``left``/``right`` ``(3, H, W)``
    float32 in ``[0, 1]``, ``disparity`` ``(1, H, W)``, ``valid_mask`` all True (dense ground
    truth), ``nonoccluded_mask`` ``(1, H, W)``, name ``"synthetic/{seed}/{index:06d}"``.

    Example:
        >>> dataset = SyntheticStereo(num_samples=4, height=32, width=48, max_disparity=8)
        >>> dataset[3].name, tuple(dataset[3].disparity.shape)
        ('synthetic/0/000003', (1, 32, 48))
    """

    _OPTIONS = (
        "num_objects",
        "photometric",
        "noise_std",
        "slant_probability",
        "integer_disparity",
        "layout",
        "textures",
        "photo_roots",
        "scikit_image_photos",
        "view_differences",
        "max_blur_sigma",
    )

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
        if "photo_roots" in options:
            roots = options["photo_roots"]
            if not isinstance(roots, (str, os.PathLike)):  # a single path: rejected below
                options["photo_roots"] = tuple(os.fspath(root) for root in roots)
        # Fail here, not in a DataLoader worker: unknown names, empty photo folders.
        _texture_sampler(
            layout=options.get("layout", "objects"),
            textures=options.get("textures", "procedural"),
            photo_roots=options.get("photo_roots", ()),
            scikit_image_photos=options.get("scikit_image_photos", True),
            integer_disparity=bool(options.get("integer_disparity", False)),
        )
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
