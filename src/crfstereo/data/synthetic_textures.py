"""Surface textures of the synthetic scenes: procedural patterns and photographs.

A texture is a callable ``texture(x, y) -> (N, 3)`` float64 colours (not yet clipped) of the
surface points whose *left-image* positions are ``x``, ``y`` ``(N,)``. Because the colour is a
continuous function of that position, both views of a rendered scene see the same surface colour
(``crfstereo.data.synthetic`` evaluates a layer's texture at the left-image position of the point
each ray meets), and with integer disparities the right image is an exact shift of the left one.

Two kinds:

- *procedural* (:func:`random_procedural_texture`): value noise, stripes, checkers or marble
  under a random palette, as before;
- *photo* (:func:`random_photo_texture`): a photograph sampled bilinearly at a random affine map
  (rotation, scale 0.5-2 photo pixels per image pixel, anisotropy, mirror) of ``(x, y)``, mirrored
  at its borders so the map stays continuous everywhere, with a random colour gain. Photos come
  from a :class:`PhotoLibrary`: the photographs scikit-image ships in its wheel
  (:data:`BUILTIN_PHOTOS`, read offline) and image files in user folders. Each process caches the
  photos it has loaded, so a photo file is decoded once per process (per DataLoader worker), not
  once per pair.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import numpy as np

from crfstereo.errors import InputError

__all__ = [
    "BUILTIN_PHOTOS",
    "PHOTO_EXTENSIONS",
    "TEXTURE_SOURCES",
    "PhotoLibrary",
    "TextureSampler",
    "random_photo_texture",
    "random_procedural_texture",
]

TEXTURES = ("noise", "stripes", "checkers", "marble")
TEXTURE_SOURCES = ("procedural", "photo", "mixed")

# --------------------------------------------------------------------------------------------
# Procedural textures
# --------------------------------------------------------------------------------------------

# Value-noise lattices are periodic with this many cells; at the finest cell (2 px) a texture
# repeats only every 512 px, beyond typical disparity ranges.
_NOISE_LATTICE = 256


def _smooth_value_noise_many(
    u: np.ndarray, v: np.ndarray, lattices: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """Periodic value noise in [0, 1] of each ``(n, n)`` lattice at the same positions:
    smoothstep-weighted bilinear lattice interpolation (weights and indices computed once)."""
    n = lattices[0].shape[0]
    u_floor = np.floor(u)
    v_floor = np.floor(v)
    fu = u - u_floor
    fv = v - v_floor
    fu = fu * fu * (3.0 - 2.0 * fu)
    fv = fv * fv * (3.0 - 2.0 * fv)
    assert n & (n - 1) == 0, "lattice size must be a power of two"
    wrap = n - 1  # x & (n - 1) == x % n for a power of two n, negative x included; faster
    i0 = u_floor.astype(np.int64) & wrap
    j0 = v_floor.astype(np.int64) & wrap
    i1 = (i0 + 1) & wrap
    j1 = (j0 + 1) & wrap
    # Flat indices into the lattice: same values as lattice[j, i], gathered faster.
    row0, row1 = j0 * n, j1 * n
    corners = (row0 + i0, row0 + i1, row1 + i0, row1 + i1)
    one_minus_fu = 1.0 - fu
    one_minus_fv = 1.0 - fv
    values = []
    for lattice in lattices:
        flat = lattice.ravel()
        c00, c01, c10, c11 = (flat.take(corner) for corner in corners)
        top = c00 * one_minus_fu + c01 * fu
        bottom = c10 * one_minus_fu + c11 * fu
        values.append(top * one_minus_fv + bottom * fv)
    return values


def _smooth_value_noise(u: np.ndarray, v: np.ndarray, lattice: np.ndarray) -> np.ndarray:
    """Periodic value noise in [0, 1]: smoothstep-weighted bilinear lattice interpolation."""
    return _smooth_value_noise_many(u, v, (lattice,))[0]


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
        detail = np.stack(_smooth_value_noise_many(u / 2.0, v / 2.0, self.detail), 1)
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


def random_procedural_texture(
    rng: np.random.Generator, center: tuple[float, float], extent: float
) -> _Texture:
    """A random procedural texture for a surface of size ``extent`` px around ``center``."""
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
# Photographs
# --------------------------------------------------------------------------------------------

# skimage.data loaders whose photographs are inside the scikit-image wheel (no pooch download),
# natural colour or grey photographs with a stated free licence (public domain, CC0 or no known
# copyright restrictions; docs/synthetic.md lists them). Verified offline with scikit-image 0.26.
BUILTIN_PHOTOS = (
    "astronaut",
    "camera",
    "coffee",
    "chelsea",
    "rocket",
    "immunohistochemistry",
    "brick",
    "grass",
    "gravel",
    "coins",
)
PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


def _as_rgb8(array: np.ndarray, source: str) -> np.ndarray:
    """``(H, W, 3)`` uint8, read-only: grey repeated, alpha dropped, 16 bit scaled to 8 bit."""
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 2, 3, 4) or min(array.shape[:2]) < 2:
        raise InputError(
            f"expected a grey or colour image of at least 2 x 2 pixels in {source}, "
            f"got an array of shape {array.shape}"
        )
    if array.shape[2] in (2, 4):  # drop alpha
        array = array[..., :-1]
    if array.shape[2] == 1:
        array = np.repeat(array, 3, axis=2)
    if array.dtype == np.bool_:
        array = array.astype(np.uint8) * 255
    elif array.dtype != np.uint8:
        if np.issubdtype(array.dtype, np.floating):
            scaled = np.clip(array, 0.0, 1.0) * 255.0
        else:  # 16-bit files (conventions: divided by 65535)
            scaled = array.astype(np.float64) * (255.0 / 65535.0)
        array = np.round(scaled).astype(np.uint8)
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array


@cache
def _builtin_photo(name: str) -> np.ndarray:
    import skimage.data  # lazy: only photo textures need it

    return _as_rgb8(np.asarray(getattr(skimage.data, name)()), f"skimage.data.{name}()")


@lru_cache(maxsize=64)
def _file_photo(path: str) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return _as_rgb8(np.asarray(image), repr(path))


@cache
def _photo_files(folder: str) -> tuple[str, ...]:
    """The image files directly inside ``folder``, sorted by name."""
    path = Path(folder)
    if not path.is_dir():
        raise InputError(
            f"photo folder {folder!r} does not exist or is not a folder; "
            "pass folders of images (e.g. the left views of a stereo data set) in photo_roots"
        )
    files = sorted(
        str(entry)
        for entry in path.iterdir()
        if entry.is_file() and entry.suffix.lower() in PHOTO_EXTENSIONS
    )
    if not files:
        raise InputError(
            f"photo folder {folder!r} has no images: looked for files ending in "
            f"{', '.join(PHOTO_EXTENSIONS)} (any case) directly inside it, not in subfolders"
        )
    return tuple(files)


@dataclass(frozen=True)
class PhotoLibrary:
    """The photographs photo textures are drawn from, in a fixed order (so a seed picks the same
    photo in every process).

    Attributes:
        sources: ``"skimage:NAME"`` for a photo of :data:`BUILTIN_PHOTOS`, else a file path.
    """

    sources: tuple[str, ...]

    @classmethod
    def from_options(
        cls, *, photo_roots: Sequence[str | os.PathLike] = (), scikit_image_photos: bool = True
    ) -> PhotoLibrary:
        """The scikit-image photos (when ``scikit_image_photos``) followed by the images directly
        inside each folder of ``photo_roots`` (sorted by name).

        Raises:
            InputError: a folder that does not exist or holds no image, or no photo at all.
        """
        if isinstance(photo_roots, (str, os.PathLike)):
            raise InputError(
                f"expected photo_roots to be a list of folders, got the single path "
                f"{photo_roots!r}; fix by passing [{str(photo_roots)!r}]"
            )
        sources = [f"skimage:{name}" for name in BUILTIN_PHOTOS] if scikit_image_photos else []
        for root in photo_roots:
            sources.extend(_photo_files(os.fspath(root)))
        if not sources:
            raise InputError(
                "photo textures need photos: got scikit_image_photos=False and no photo_roots; "
                "pass photo_roots=[folder, ...] or scikit_image_photos=True"
            )
        return cls(tuple(sources))

    def __len__(self) -> int:
        return len(self.sources)

    def load(self, index: int) -> np.ndarray:
        """Photo ``index`` as ``(H, W, 3)`` uint8 (read-only, cached per process)."""
        source = self.sources[index]
        if source.startswith("skimage:"):
            return _builtin_photo(source.removeprefix("skimage:"))
        return _file_photo(source)


def _mirror(t: np.ndarray, size: int) -> np.ndarray:
    """Fold coordinates into ``[0, size - 1]`` by mirror repetition (continuous everywhere)."""
    period = 2.0 * (size - 1)
    t = np.mod(t, period)
    return np.where(t > size - 1, period - t, t)


@dataclass(frozen=True, eq=False)
class _PhotoTexture:
    photo: np.ndarray  # (h, w, 3) uint8
    origin: tuple[float, float]
    matrix: tuple[float, float, float, float]  # image px -> photo px, row-major 2 x 2
    offset: tuple[float, float]  # photo position of the origin
    gain: np.ndarray  # (3,)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Colours ``(N, 3)`` float64 at left-image positions ``(N,)``: bilinear photo samples."""
        h, w = self.photo.shape[:2]
        dx = x - self.origin[0]
        dy = y - self.origin[1]
        m00, m01, m10, m11 = self.matrix
        u = _mirror(m00 * dx + m01 * dy + self.offset[0], w)
        v = _mirror(m10 * dx + m11 * dy + self.offset[1], h)
        i0 = np.minimum(u.astype(np.int64), w - 2)
        j0 = np.minimum(v.astype(np.int64), h - 2)
        fu = (u - i0)[:, None]
        fv = (v - j0)[:, None]
        flat = self.photo.reshape(h * w, 3)
        index = j0 * w + i0
        top = flat[index] * (1.0 - fu) + flat[index + 1] * fu
        bottom = flat[index + w] * (1.0 - fu) + flat[index + w + 1] * fu
        return (top * (1.0 - fv) + bottom * fv) * (self.gain / 255.0)


def random_photo_texture(
    rng: np.random.Generator, library: PhotoLibrary, center: tuple[float, float]
) -> _PhotoTexture:
    """A random photo of ``library`` under a random affine map anchored at ``center``.

    Mostly upright (rotation within +-15 degrees, else any angle), 0.5-2 photo pixels per image
    pixel (log-uniform), aspect 0.8-1.25, mirrored half of the time, gain 0.8-1.2 (+-5 % per
    channel).
    """
    photo = library.load(int(rng.integers(len(library))))
    h, w = photo.shape[:2]
    upright = rng.uniform() < 0.7
    angle = rng.uniform(-0.26, 0.26) if upright else rng.uniform(0.0, 2.0 * math.pi)
    scale = math.exp(rng.uniform(math.log(0.5), math.log(2.0)))
    aspect = math.sqrt(rng.uniform(0.8, 1.25))
    mirror = -1.0 if rng.uniform() < 0.5 else 1.0
    cos, sin = math.cos(angle), math.sin(angle)
    scale_x, scale_y = mirror * scale * aspect, scale / aspect
    return _PhotoTexture(
        photo=photo,
        origin=center,
        matrix=(scale_x * cos, -scale_x * sin, scale_y * sin, scale_y * cos),
        offset=(float(rng.uniform(0.0, w - 1)), float(rng.uniform(0.0, h - 1))),
        gain=rng.uniform(0.8, 1.2) * rng.uniform(0.95, 1.05, size=3),
    )


@dataclass(frozen=True)
class TextureSampler:
    """Draws the texture of each surface: ``sampler(rng, center, extent) -> texture``.

    Attributes:
        textures: ``"procedural"``, ``"photo"`` or ``"mixed"`` (each surface a photo with
            probability 1/2).
        library: the photos (needed unless ``textures == "procedural"``).
    """

    textures: str = "procedural"
    library: PhotoLibrary | None = None

    def __post_init__(self) -> None:
        if self.textures not in TEXTURE_SOURCES:
            raise InputError(
                f"unknown textures {self.textures!r}; expected one of: {', '.join(TEXTURE_SOURCES)}"
            )
        if self.textures != "procedural" and self.library is None:
            raise InputError(f"textures={self.textures!r} needs a PhotoLibrary")

    def __call__(self, rng: np.random.Generator, center: tuple[float, float], extent: float):
        if self.textures == "procedural":  # no extra draw: the default seeds keep their pairs
            return random_procedural_texture(rng, center, extent)
        if self.textures == "mixed" and rng.uniform() < 0.5:
            return random_procedural_texture(rng, center, extent)
        assert self.library is not None
        return random_photo_texture(rng, self.library, center)
