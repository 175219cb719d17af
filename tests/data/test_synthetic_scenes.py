"""Tests of the synthetic generator's options: photo textures, the road layout, view differences,
their errors, determinism, and the default pairs they must leave unchanged."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from crfstereo.data import build_dataset
from crfstereo.data.sample import collate_samples
from crfstereo.data.synthetic import SyntheticStereo, make_synthetic_pair
from crfstereo.data.synthetic_textures import BUILTIN_PHOTOS, PhotoLibrary, _file_photo
from crfstereo.errors import InputError

SIZE = {"height": 48, "width": 96, "max_disparity": 24}
ROAD = {"layout": "road", "num_objects": 6}


@pytest.fixture(scope="module")
def photo_folder(tmp_path_factory):
    """Three small photos: 8-bit RGB, 8-bit grey, 16-bit grey (and a file that is no image)."""
    folder = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(0)
    smooth = np.cumsum(np.cumsum(rng.normal(size=(40, 64, 3)), 0), 1)
    smooth = (smooth - smooth.min()) / np.ptp(smooth)
    Image.fromarray((smooth * 255).astype(np.uint8)).save(folder / "a_rgb.png")
    Image.fromarray((smooth[..., 0] * 255).astype(np.uint8)).save(folder / "b_grey.PNG")
    Image.fromarray((smooth[..., 1] * 65535).astype(np.uint16)).save(folder / "c_grey16.png")
    (folder / "notes.txt").write_text("not an image")
    return folder


def _geometry_digest(pair) -> str:
    digest = hashlib.sha256()
    for array in (
        pair.disparity,
        pair.nonoccluded_mask,
        pair.disparity_right,
        pair.nonoccluded_mask_right,
        pair.layer_index,
    ):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


# Computed with the generator before photo textures, the road layout and view differences were
# added (commit 9b6598d). Geometry is exact arithmetic on the random draws, so its checksum is
# pinned exactly; images go through sin/tanh/exp, whose last bit may differ between CPUs, so they
# are pinned by their sums and a few pixels to 1e-6 (a changed random stream moves them by far
# more). Bit for bit, all three pairs were also checked equal on the development machine.
PINNED = {
    "default": (
        {"seed": 0, "index": 0},
        "daa5cd4e1e61bd79dce57553aaf4c1f930bd9dce5c0331548f65ded36889a3a4",
        (5892.655837537226, 5749.635250155174),
        ((0.0966954380273819, 0.5556790828704834, 0.5823200345039368),
         (0.08602144569158554, 0.5448028445243835, 0.4982483685016632)),
    ),
    "photometric": (
        {"seed": 0, "index": 1, "photometric": True, "noise_std": 0.02},
        "e96cd55fba0df7205d9e89f64160f69d870b4bb9bdf02feb65b4459f188c43e0",
        (4183.290266864002, 3514.1267658529105),
        ((0.36143264174461365, 0.09293634444475174, 0.1977064609527588),
         (0.24350133538246155, 0.045475106686353683, 0.167286679148674)),
    ),
    "integer": (
        {"seed": 5, "index": 0, "integer_disparity": True},
        "9e293f86fa866fa053d8d65e6963cea48ac9ef18d14f5930f5a51afea5adda5a",
        (3873.2362783889985, 3572.389897254645),
        ((0.30561497807502747, 0.2535492181777954, 0.22072139382362366),
         (0.4253001809120178, 0.4609544277191162, 0.17106927931308746)),
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(PINNED))
def test_default_options_keep_the_pairs_of_existing_seeds(case):
    options, geometry, sums, pixels = PINNED[case]
    options = dict(options)
    seed, index = options.pop("seed"), options.pop("index")
    pair = SyntheticStereo(num_samples=index + 1, seed=seed, **SIZE, **options).pair(index)
    assert _geometry_digest(pair) == geometry
    for image, total, values in zip((pair.left, pair.right), sums, pixels, strict=True):
        assert image.astype(np.float64).sum() == pytest.approx(total, abs=1e-3)
        at = [image[y, x, c] for y, x, c in ((0, 0, 0), (17, 50, 1), (47, 95, 2))]
        np.testing.assert_allclose(at, values, rtol=0, atol=1e-6)


def _assert_exact_matches(pair, *, integer: bool) -> None:
    """Every non-occluded left pixel's colour is the right view's colour at x - d."""
    height, width = pair.disparity.shape
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    colour, disparity, layer = pair.scene.render(x.ravel(), y.ravel(), view="left")
    visible = pair.nonoccluded_mask.ravel()
    assert visible.mean() > 0.3
    right_colour, right_disparity, right_layer = pair.scene.render(
        (x.ravel() - disparity)[visible], y.ravel()[visible], view="right"
    )
    np.testing.assert_allclose(right_colour, colour[visible], rtol=0, atol=1e-9)
    np.testing.assert_allclose(right_disparity, disparity[visible], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(right_layer, layer[visible])
    if integer:
        rows, columns = np.nonzero(pair.nonoccluded_mask)
        shifted = columns - pair.disparity[rows, columns].astype(np.int64)
        np.testing.assert_array_equal(pair.right[rows, shifted], pair.left[rows, columns])


@pytest.mark.parametrize("textures", ["photo", "mixed"])
def test_photo_textures_match_exactly_with_integer_disparity(textures, photo_folder):
    pair = make_synthetic_pair(
        **SIZE, seed=4, textures=textures, photo_roots=[photo_folder], integer_disparity=True
    )
    _assert_exact_matches(pair, integer=True)
    assert pair.left.std() > 0.02  # textured, not blank


def test_photo_textures_are_drawn_from_the_library(photo_folder):
    """Only file photos: every surface colour comes from one of them (within the gain range)."""
    pair = make_synthetic_pair(
        **SIZE, seed=1, textures="photo", photo_roots=[photo_folder], scikit_image_photos=False
    )
    photos = {id(layer.texture.photo) for layer in pair.scene.layers}
    library = PhotoLibrary.from_options(photo_roots=[photo_folder], scikit_image_photos=False)
    assert len(library) == 3  # the .txt file is not a photo
    assert photos <= {id(library.load(index)) for index in range(3)}  # cached: same arrays
    grey16 = library.load(2)
    assert grey16.dtype == np.uint8 and grey16.shape == (40, 64, 3)
    assert np.array_equal(grey16[..., 0], grey16[..., 2]) and grey16.max() > 200


def test_photos_are_loaded_once_per_process(photo_folder):
    options = {"textures": "photo", "photo_roots": [photo_folder], "scikit_image_photos": False}
    make_synthetic_pair(**SIZE, seed=2, **options)  # warm the cache
    before = _file_photo.cache_info()
    make_synthetic_pair(**SIZE, seed=3, **options)
    after = _file_photo.cache_info()
    assert after.misses == before.misses and after.hits > before.hits


def test_scikit_image_photos_load_offline():
    library = PhotoLibrary.from_options()
    assert len(library) == len(BUILTIN_PHOTOS)
    for index in range(len(library)):
        photo = library.load(index)
        assert photo.dtype == np.uint8 and photo.ndim == 3 and photo.shape[2] == 3


@pytest.fixture(scope="module")
def road():
    return make_synthetic_pair(**SIZE, **ROAD, seed=6)


def test_road_layout_geometry(road):
    max_disparity = SIZE["max_disparity"]
    sky, skyline, ground, *obstacles = road.scene.layers
    assert (sky.shape, skyline.shape, ground.shape) == ("background", "skyline", "ground")
    assert road.disparity.min() >= 0.0 and road.disparity.max() <= max_disparity - 1
    # The ground: zero at the horizon, growing linearly (and so monotonically) downwards.
    a, b, c = ground.plane
    horizon = -a / c
    assert b == 0.0 and c > 0.0 and 0.25 * SIZE["height"] <= horizon <= 0.5 * SIZE["height"]
    is_ground = road.layer_index == ground_index(road)
    assert is_ground.mean() > 0.05
    for column in range(SIZE["width"]):
        rows = np.flatnonzero(is_ground[:, column])
        assert (np.diff(road.disparity[rows, column]) > 0).all()
        np.testing.assert_allclose(road.disparity[rows, column], c * (rows - horizon), atol=1e-4)
    # Sky and skyline near zero disparity.
    assert road.disparity[road.layer_index == 0].max() <= 0.005 * (max_disparity - 1) + 1e-6
    assert skyline.plane[0] <= 0.05 * (max_disparity - 1)
    # Obstacles are upright (no change along a column) and stand on the ground.
    assert obstacles and all(layer.shape == "obstacle" for layer in obstacles)
    for layer in obstacles:
        assert layer.plane[2] == 0.0
        base = layer.vertices[2:]
        np.testing.assert_allclose(
            layer.disparity_at(base[:, 0], base[:, 1]),
            ground.disparity_at(base[:, 0], base[:, 1]),
            rtol=1e-9,
        )
        assert (layer.vertices[:2, 1] < base[::-1, 1]).all()  # the top is above the base


def ground_index(pair) -> int:
    return [layer.shape for layer in pair.scene.layers].index("ground")


def test_road_layout_spans_a_kitti_like_disparity_range():
    """At 256 x 512 with 228 labels some scenes reach near D - 1 (obstacles beside the rig)."""
    highest = [
        SyntheticStereo(
            num_samples=12, height=64, width=128, max_disparity=228, seed=0, **ROAD
        ).pair(index)
        for index in range(12)
    ]
    maxima = np.array([pair.disparity.max() for pair in highest])
    assert maxima.max() > 0.85 * 227 and np.all(maxima <= 227)
    assert np.median([pair.disparity.min() for pair in highest]) < 0.05 * 227


@pytest.mark.parametrize("textures", ["procedural", "photo"])
def test_road_layout_right_view_matches_at_nonoccluded_pixels(textures):
    pair = make_synthetic_pair(**SIZE, **ROAD, seed=8, textures=textures)
    _assert_exact_matches(pair, integer=False)


def test_view_differences_and_blur_change_the_images_not_the_ground_truth():
    clean = make_synthetic_pair(**SIZE, seed=9)
    for options in ({"view_differences": True}, {"max_blur_sigma": 0.8}):
        changed = make_synthetic_pair(**SIZE, seed=9, **options)
        for name in ("disparity", "nonoccluded_mask", "disparity_right", "layer_index"):
            np.testing.assert_array_equal(getattr(clean, name), getattr(changed, name))
        assert not np.array_equal(clean.right, changed.right)
        assert changed.right.min() >= 0.0 and changed.right.max() <= 1.0
    different = make_synthetic_pair(**SIZE, seed=9, view_differences=True)
    # The left view only gets noise (std <= 0.02); the right view's exposure changes as well.
    left_change = np.abs(different.left - clean.left).mean()
    right_change = np.abs(different.right - clean.right).mean()
    assert left_change < 0.02 and right_change > 3 * left_change


@pytest.mark.parametrize(
    "options, match",
    [
        ({"layout": "city"}, "unknown layout 'city'; expected one of: objects, road"),
        ({"textures": "photos"}, "unknown textures 'photos'; expected one of: procedural, photo"),
        ({"layout": "road", "integer_disparity": True}, "integer_disparity=True needs layout"),
        ({"photo_roots": ["x"]}, "photo_roots is only used by photo textures"),
        ({"textures": "photo", "scikit_image_photos": False}, "photo textures need photos"),
        ({"textures": "photo", "photo_roots": "dir"}, "list of folders, got the single path"),
        ({"max_blur_sigma": -1.0}, "max_blur_sigma >= 0"),
        ({"view_differences": 1}, "view_differences True or False"),
    ],
)
def test_bad_generator_options(options, match):
    with pytest.raises(InputError, match=match):
        make_synthetic_pair(**SIZE, seed=0, **options)


def test_photo_folder_errors_name_the_folder_and_the_extensions(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.md").write_text("no images here")
    options = {"num_samples": 1, **SIZE, "textures": "photo"}
    with pytest.raises(InputError, match=r"photo folder '.*empty' has no images: .*\.png, \.jpg"):
        SyntheticStereo(photo_roots=[empty], **options)  # checked at construction
    with pytest.raises(InputError, match=r"photo folder '.*missing' does not exist"):
        build_dataset("synthetic", None, photo_roots=[tmp_path / "missing"], **options)


@pytest.mark.parametrize(
    "options",
    [
        {"layout": "road", "textures": "mixed", "view_differences": True, "max_blur_sigma": 0.8},
        {"textures": "photo", "photometric": True, "noise_std": 0.01},
    ],
    ids=["road-mixed-differences-blur", "objects-photo-photometric"],
)
def test_deterministic_by_seed_and_independent_of_order_and_worker(options, photo_folder):
    options = {**options, "photo_roots": [str(photo_folder)]}
    first = make_synthetic_pair(**SIZE, seed=11, **options)
    second = make_synthetic_pair(**SIZE, seed=11, **options)
    for name in ("left", "right", "disparity", "nonoccluded_mask", "disparity_right"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    dataset = build_dataset("synthetic", None, num_samples=4, seed=3, **SIZE, **options)
    backwards = [dataset[index] for index in reversed(range(4))][::-1]
    loader = DataLoader(dataset, batch_size=2, num_workers=2, collate_fn=collate_samples)
    batches = list(loader)
    loaded = torch.cat([batch["left"] for batch in batches])
    torch.testing.assert_close(loaded, torch.stack([s.left for s in backwards]), rtol=0, atol=0)
    assert not torch.equal(backwards[0].left, backwards[1].left)
