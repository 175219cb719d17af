"""Tests of the procedural stereo generator: determinism, ranges, geometry and occlusions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import map_coordinates

from crfstereo.data.sample import StereoSample, collate_samples
from crfstereo.data.synthetic import SyntheticStereo, make_synthetic_pair, make_synthetic_scene
from crfstereo.errors import InputError

SIZE = {"height": 48, "width": 80, "max_disparity": 24}


@pytest.fixture(scope="module")
def pair():
    return make_synthetic_pair(**SIZE, num_objects=8, seed=3)


def _grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    return x, y


def test_shapes_dtypes_and_ranges(pair):
    height, width = SIZE["height"], SIZE["width"]
    assert pair.left.shape == pair.right.shape == (height, width, 3)
    assert pair.left.dtype == pair.right.dtype == np.float32
    for array in (pair.disparity, pair.disparity_right):
        assert array.shape == (height, width) and array.dtype == np.float32
        assert array.min() >= 0.0 and array.max() <= SIZE["max_disparity"] - 1
    assert pair.nonoccluded_mask.dtype == pair.nonoccluded_mask_right.dtype == np.bool_
    for image in (pair.left, pair.right):
        assert image.min() >= 0.0 and image.max() <= 1.0
    # Occlusions exist (objects in front of a background) but most pixels are matchable.
    assert 0.5 < pair.nonoccluded_mask.mean() < 1.0


@pytest.mark.parametrize(
    "options",
    [{}, {"photometric": True, "noise_std": 0.02}, {"integer_disparity": True}],
    ids=["clean", "photometric+noise", "integer"],
)
def test_deterministic_by_seed(options):
    first = make_synthetic_pair(**SIZE, seed=11, **options)
    second = make_synthetic_pair(**SIZE, seed=11, **options)
    for name in ("left", "right", "disparity", "nonoccluded_mask", "disparity_right"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))


def test_different_seeds_differ():
    first = make_synthetic_pair(**SIZE, seed=0)
    second = make_synthetic_pair(**SIZE, seed=1)
    assert not np.array_equal(first.left, second.left)
    assert not np.array_equal(first.disparity, second.disparity)


@pytest.mark.parametrize("height, width, max_disparity", [(8, 8, 2), (17, 203, 64), (90, 40, 40)])
def test_any_size_and_disparity_range(height, width, max_disparity):
    pair = make_synthetic_pair(height=height, width=width, max_disparity=max_disparity, seed=5)
    assert pair.left.shape == (height, width, 3)
    assert 0.0 <= pair.disparity.min() and pair.disparity.max() <= max_disparity - 1
    assert 0.0 <= pair.disparity_right.min() and pair.disparity_right.max() <= max_disparity - 1


def test_nonoccluded_left_pixels_see_their_colour_in_the_right_view(pair):
    """Exact: sampling the right view at x - d returns the left colour for visible pixels."""
    height, width = SIZE["height"], SIZE["width"]
    x, y = _grid(height, width)
    colour, disparity, layer = pair.scene.render(x.ravel(), y.ravel(), view="left")
    np.testing.assert_allclose(colour.reshape(height, width, 3), pair.left, atol=1e-6)
    visible = pair.nonoccluded_mask.ravel()
    right_colour, right_disparity, right_layer = pair.scene.render(
        (x.ravel() - disparity)[visible], y.ravel()[visible], view="right"
    )
    np.testing.assert_allclose(right_colour, colour[visible], atol=1e-9)
    np.testing.assert_allclose(right_disparity, disparity[visible], atol=1e-9)
    np.testing.assert_array_equal(right_layer, layer[visible])
    # Occluded left pixels (inside the image) see a nearer surface at x - d in the right view.
    hidden = ~visible & (x.ravel() - disparity >= 0)
    assert hidden.any()
    _, nearer_disparity, _ = pair.scene.render(
        (x.ravel() - disparity)[hidden], y.ravel()[hidden], view="right"
    )
    assert (nearer_disparity > disparity[hidden]).all()


def test_rendered_right_image_matches_by_interpolation(pair):
    """Near exact with the pixels alone: linear interpolation of the right image at x - d."""
    height, width = SIZE["height"], SIZE["width"]
    x, y = _grid(height, width)
    mask = pair.nonoccluded_mask & (x - pair.disparity <= width - 1)
    coordinates = [y[mask], (x - pair.disparity)[mask]]
    warped = np.stack(
        [map_coordinates(pair.right[..., c], coordinates, order=1) for c in range(3)], 1
    )
    difference = np.abs(warped - pair.left[mask]).max(1)
    # Textures are continuous, so the residual is the linear-interpolation error of a smooth
    # function (large only next to occlusion edges, where a neighbour belongs to another layer).
    assert np.median(difference) < 0.02
    assert np.mean(difference < 0.1) > 0.95


def test_integer_disparity_pairs_are_exact_pixel_shifts():
    pair = make_synthetic_pair(**SIZE, seed=7, integer_disparity=True)
    assert np.array_equal(pair.disparity, np.round(pair.disparity))
    height, width = SIZE["height"], SIZE["width"]
    rows, columns = np.nonzero(pair.nonoccluded_mask)
    shifted = columns - pair.disparity[rows, columns].astype(np.int64)
    np.testing.assert_allclose(pair.right[rows, shifted], pair.left[rows, columns], atol=1e-6)
    assert rows.size > 0.5 * height * width


def test_right_view_ground_truth_is_consistent(pair):
    """Right-referenced disparity: a visible right pixel maps to a left pixel of equal disparity."""
    height, width = SIZE["height"], SIZE["width"]
    x, y = _grid(height, width)
    visible = pair.nonoccluded_mask_right
    x_left = (x + pair.disparity_right)[visible]
    _, disparity, _ = pair.scene.render(x_left, y[visible], view="left")
    np.testing.assert_allclose(disparity, pair.disparity_right[visible], atol=1e-4)


def test_occlusion_mask_matches_a_z_buffer_forward_warp():
    """Independent reference: splat left pixels into the right view, nearest (largest d) wins.

    The splat only knows surfaces seen by the left camera, so it misses occluders that the left
    camera cannot see (a thin surface hidden behind a nearer one in the left view but in front in
    the right view). Where the two disagree, the generator must be the one that is right.
    """
    pair = make_synthetic_pair(
        height=40, width=96, max_disparity=20, seed=2, integer_disparity=True
    )
    height, width = pair.disparity.shape
    disparity = pair.disparity.astype(np.int64)
    reference = np.zeros((height, width), dtype=bool)
    for row in range(height):
        winner = np.full(width, -1)
        for column in range(width):  # obviously-correct slow loop
            target = column - disparity[row, column]
            if target >= 0 and (
                winner[target] < 0 or disparity[row, winner[target]] < disparity[row, column]
            ):
                winner[target] = column
        for column in winner[winner >= 0]:
            reference[row, column] = True
    assert not (pair.nonoccluded_mask & ~reference).any()
    rows, columns = np.nonzero(reference & ~pair.nonoccluded_mask)
    assert rows.size < 0.01 * height * width
    for row, column in zip(rows, columns, strict=True):
        x_right = column - pair.disparity[row, column]
        _, occluder, layer = pair.scene.render(np.array([x_right]), np.array([row]), view="right")
        assert occluder[0] > pair.disparity[row, column]
        x_left = int(round(x_right + occluder[0]))
        assert pair.layer_index[row, x_left] != layer[0]  # the occluder is hidden on the left


def test_background_alone_is_a_slanted_plane():
    pair = make_synthetic_pair(**SIZE, num_objects=0, seed=4)
    height, width = SIZE["height"], SIZE["width"]
    x, y = _grid(height, width)
    design = np.stack([np.ones(x.size), x.ravel(), y.ravel()], 1)
    coefficients, *_ = np.linalg.lstsq(
        design, pair.disparity.ravel().astype(np.float64), rcond=None
    )
    residual = pair.disparity.ravel() - design @ coefficients
    assert np.abs(residual).max() < 1e-4
    np.testing.assert_allclose(coefficients, pair.scene.layers[0].plane, atol=1e-4)
    assert np.abs(coefficients[1:]).max() > 1e-3  # slanted, not fronto-parallel
    assert pair.nonoccluded_mask[:, int(np.ceil(pair.disparity.max())) + 1 :].all()


def test_every_visible_object_has_its_planar_disparity(pair):
    height, width = SIZE["height"], SIZE["width"]
    x, y = _grid(height, width)
    seen = 0
    for index, layer in enumerate(pair.scene.layers):
        where = pair.layer_index == index
        if where.any():
            seen += 1
            np.testing.assert_allclose(
                pair.disparity[where], layer.disparity_at(x[where], y[where]), atol=1e-4
            )
    assert seen >= 3
    slanted = [layer for layer in pair.scene.layers[1:] if layer.plane[1:] != (0.0, 0.0)]
    assert slanted, "expected slanted objects with the default slant_probability"


def test_photometric_and_noise_change_only_the_images():
    clean = make_synthetic_pair(**SIZE, seed=9)
    changed = make_synthetic_pair(**SIZE, seed=9, photometric=True, noise_std=0.05)
    np.testing.assert_array_equal(clean.disparity, changed.disparity)
    np.testing.assert_array_equal(clean.nonoccluded_mask, changed.nonoccluded_mask)
    assert np.abs(clean.right - changed.right).mean() > 0.01
    assert changed.right.min() >= 0.0 and changed.right.max() <= 1.0


@pytest.mark.parametrize(
    "options, match",
    [
        ({"height": 4}, "height >= 8"),
        ({"max_disparity": 1}, "max_disparity >= 2"),
        ({"num_objects": -1}, "num_objects >= 0"),
        ({"seed": -3}, "non-negative integer seed"),
        ({"noise_std": -0.1}, "noise_std >= 0"),
        ({"slant_probability": 2.0}, "slant_probability in"),
    ],
)
def test_bad_options(options, match):
    arguments = {**SIZE, "seed": 0, **options}
    with pytest.raises(InputError, match=match):
        make_synthetic_pair(**arguments)


def test_scene_render_rejects_unknown_view():
    scene = make_synthetic_scene(**SIZE, seed=0)
    with pytest.raises(InputError, match="expected view 'left' or 'right'"):
        scene.render(np.zeros(1), np.zeros(1), view="middle")


def test_dataset_items_are_stereo_samples_independent_of_access_order():
    dataset = SyntheticStereo(num_samples=5, height=24, width=40, max_disparity=12, seed=2)
    assert len(dataset) == 5
    backwards = [dataset[index] for index in reversed(range(5))][::-1]
    again = SyntheticStereo(num_samples=9, height=24, width=40, max_disparity=12, seed=2)[3]
    sample = backwards[3]
    assert isinstance(sample, StereoSample)
    assert sample.name == "synthetic/2/000003"
    assert sample.max_disparity == 12
    assert sample.left.shape == sample.right.shape == (3, 24, 40)
    assert sample.left.dtype == torch.float32
    assert sample.disparity.shape == sample.valid_mask.shape == (1, 24, 40)
    assert sample.valid_mask.all()
    assert sample.nonoccluded_mask.dtype == torch.bool
    torch.testing.assert_close(sample.left, again.left, rtol=0, atol=0)
    torch.testing.assert_close(sample.disparity, again.disparity, rtol=0, atol=0)
    assert not torch.equal(backwards[0].left, backwards[1].left)
    pair = dataset.pair(3)
    np.testing.assert_array_equal(sample.left.permute(1, 2, 0).numpy(), pair.left)
    batch = collate_samples(backwards)
    assert batch["left"].shape == (5, 3, 24, 40)
    assert dataset[-1].name == "synthetic/2/000004"
    with pytest.raises(IndexError):
        dataset[5]


def test_dataset_forwards_generator_options_and_rejects_unknown_ones():
    dataset = SyntheticStereo(
        num_samples=1, height=16, width=32, max_disparity=8, num_objects=0, integer_disparity=True
    )
    disparity = dataset[0].disparity
    assert torch.equal(disparity, torch.full_like(disparity, disparity[0, 0, 0].item()))
    with pytest.raises(InputError, match="unknown SyntheticStereo option"):
        SyntheticStereo(num_samples=1, height=16, width=32, max_disparity=8, colour=True)
    with pytest.raises(InputError, match="num_samples"):
        SyntheticStereo(num_samples=-1, height=16, width=32, max_disparity=8)
