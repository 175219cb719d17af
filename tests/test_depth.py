"""Depth and point clouds from disparity: the formula, masks, ranges, back-projection, files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crfstereo.depth import (
    POINT_CLOUD_FRAME,
    disparity_to_depth,
    disparity_to_points,
    write_depth_and_points,
)
from crfstereo.errors import InputError
from crfstereo.io import StereoCalibration, read_depth, read_ply, write_depth, write_ply

CALIBRATION = StereoCalibration(
    focal_length=500.0, baseline=0.2, cx=3.5, cy=2.25, doffs=4.0, focal_length_y=510.0
)


def _disparity(seed=0, height=5, width=7):
    return (np.random.default_rng(seed).random((height, width)) * 40 + 1).astype(np.float32)


def test_depth_is_f_b_over_d_plus_doffs():
    disparity = _disparity()
    depth = disparity_to_depth(disparity, CALIBRATION)
    expected = 500.0 * 0.2 / (disparity.astype(np.float64) + 4.0)
    np.testing.assert_allclose(depth, expected, rtol=1e-6)
    assert depth.dtype == np.float32 and depth.shape == disparity.shape


def test_no_depth_where_invalid_non_finite_or_behind_the_camera():
    disparity = np.array([[10.0, -4.0, -5.0, np.nan, np.inf, 6.0]], np.float32)
    valid = np.array([[True, True, True, True, True, False]])
    depth = disparity_to_depth(disparity, CALIBRATION, valid_mask=valid)
    assert depth[0, 0] == pytest.approx(100.0 / 14.0)
    assert np.isinf(depth[0, 1:]).all()  # d + doffs = 0, < 0, nan, inf, masked


def test_range_cut_and_batch_shapes_and_tensors():
    disparity = np.array([[6.0, 16.0, 96.0]], np.float32)  # depths 10, 5, 1 m
    depth = disparity_to_depth(disparity, CALIBRATION, min_depth=2.0, max_depth=8.0)
    np.testing.assert_array_equal(depth, np.array([[np.inf, 5.0, np.inf]], np.float32))
    as_tensor = disparity_to_depth(torch.from_numpy(disparity)[None, None], CALIBRATION)
    np.testing.assert_allclose(as_tensor, [[10.0, 5.0, 1.0]], rtol=1e-6)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: disparity_to_depth(np.zeros((2, 3, 4)), CALIBRATION), r"\(H, W\) disparity"),
        (
            lambda: disparity_to_depth(np.ones((2, 3)), CALIBRATION, valid_mask=np.ones((3, 2))),
            r"valid mask of the disparity's shape \(2, 3\), got \(3, 2\)",
        ),
        (
            lambda: disparity_to_depth(np.ones((2, 3)), CALIBRATION, min_depth=5, max_depth=1),
            "min_depth < max_depth",
        ),
        (
            lambda: disparity_to_depth(
                np.ones((2, 3)), StereoCalibration(focal_length=1.0, baseline=1.0, width=4)
            ),
            r"is for 4x\? \(W x H\) images but the pair is 3x2",
        ),
        (
            lambda: disparity_to_points(np.ones((2, 3)), CALIBRATION, np.zeros((3, 3, 3))),
            r"left image as an \(2, 3\[, 1\|3\|4\]\) array",
        ),
    ],
)
def test_bad_input(call, message):
    with pytest.raises(InputError, match=message):
        call()


def test_points_project_back_onto_their_pixels_with_the_depth_maps_z():
    disparity = _disparity(1)
    disparity[1, 2] = -4.0  # no depth: no point
    depth = disparity_to_depth(disparity, CALIBRATION)
    cloud = disparity_to_points(disparity, CALIBRATION)
    assert len(cloud.points) == disparity.size - 1 and cloud.colors is None
    x, y, z = cloud.points.T.astype(np.float64)
    np.testing.assert_allclose(z, depth[cloud.rows, cloud.columns], rtol=1e-6)
    np.testing.assert_allclose(500.0 * x / z + 3.5, cloud.columns, atol=1e-4)
    np.testing.assert_allclose(510.0 * y / z + 2.25, cloud.rows, atol=1e-4)
    # x right, y down: a pixel right of and below the principal point has x > 0 and y > 0
    last = np.flatnonzero((cloud.rows == 4) & (cloud.columns == 6))[0]
    assert cloud.points[last, 0] > 0 and cloud.points[last, 1] > 0


def test_colours_come_from_the_left_image_in_every_dtype():
    disparity = _disparity(2, 2, 3)
    image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3) * 10
    cloud = disparity_to_points(disparity, CALIBRATION, image)
    np.testing.assert_array_equal(cloud.colors, image.reshape(-1, 3))
    as_float = disparity_to_points(disparity, CALIBRATION, image / 255.0)
    np.testing.assert_array_equal(as_float.colors, cloud.colors)
    grey = disparity_to_points(disparity, CALIBRATION, image[..., 0]).colors
    np.testing.assert_array_equal(grey, np.repeat(image[..., :1], 3, axis=2).reshape(-1, 3))


def test_centre_is_the_default_principal_point():
    plain = StereoCalibration(focal_length=100.0, baseline=1.0)
    cloud = disparity_to_points(np.full((3, 5), 10.0, np.float32), plain)
    centre = np.flatnonzero((cloud.rows == 1) & (cloud.columns == 2))[0]
    np.testing.assert_allclose(cloud.points[centre], [0.0, 0.0, 10.0])


def test_ply_round_trip_and_layout(tmp_path):
    points = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
    colors = np.random.default_rng(1).integers(0, 256, (6, 3), dtype=np.uint8)
    write_ply(tmp_path / "cloud.ply", points, colors, comment=POINT_CLOUD_FRAME)
    data = (tmp_path / "cloud.ply").read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")]
    assert b"format binary_little_endian 1.0\n" in header and b"element vertex 6\n" in header
    assert len(data) - len(header) == 6 * 15  # 3 float32 + 3 uchar per vertex
    read_points, read_colors = read_ply(tmp_path / "cloud.ply")
    np.testing.assert_array_equal(read_points, points)
    np.testing.assert_array_equal(read_colors, colors)
    assert [path.name for path in tmp_path.iterdir()] == ["cloud.ply"]  # no temporary left
    write_ply(tmp_path / "white.ply", points)
    assert (read_ply(tmp_path / "white.ply")[1] == 255).all()


def test_ply_bad_input(tmp_path):
    with pytest.raises(InputError, match=r"ending in .ply, got '.*cloud.txt'"):
        write_ply(tmp_path / "cloud.txt", np.zeros((1, 3)))
    with pytest.raises(InputError, match=r"expected \(N, 3\) points .* got \(3,\)"):
        write_ply(tmp_path / "cloud.ply", np.zeros(3))
    with pytest.raises(InputError, match=r"uint8 colours for 2 points .* int64"):
        write_ply(tmp_path / "cloud.ply", np.zeros((2, 3)), np.zeros((2, 3), np.int64))
    (tmp_path / "ascii.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n"
    )
    with pytest.raises(InputError, match="expected a binary little-endian PLY"):
        read_ply(tmp_path / "ascii.ply")


def test_depth_files_pfm_metres_png_millimetres(tmp_path):
    depth = np.array([[1.2346, np.inf, 70.0], [0.5, 2.0, 65.535]], np.float32)
    write_depth(tmp_path / "depth.pfm", depth)
    np.testing.assert_array_equal(read_depth(tmp_path / "depth.pfm"), depth)
    write_depth(tmp_path / "depth.png", depth)
    from PIL import Image

    stored = np.asarray(Image.open(tmp_path / "depth.png"))
    np.testing.assert_array_equal(stored, [[1235, 0, 0], [500, 2000, 65535]])  # 70 m: no fit
    np.testing.assert_allclose(
        read_depth(tmp_path / "depth.png"), [[1.235, np.inf, np.inf], [0.5, 2.0, 65.535]]
    )
    with pytest.raises(InputError, match=r"ending in .pfm \(float metres\) or .png"):
        write_depth(tmp_path / "depth.tif", depth)


def test_write_depth_and_points_writes_both_atomically(tmp_path):
    disparity = _disparity(3)
    image = np.full((5, 7, 3), 128, np.uint8)
    cloud = write_depth_and_points(
        disparity,
        CALIBRATION,
        image=image,
        depth_path=tmp_path / "depth.pfm",
        point_cloud_path=tmp_path / "cloud.ply",
    )
    depth = read_depth(tmp_path / "depth.pfm")
    points, colors = read_ply(tmp_path / "cloud.ply")
    np.testing.assert_array_equal(points, cloud.points)
    np.testing.assert_allclose(points[:, 2], depth[cloud.rows, cloud.columns], rtol=1e-6)
    assert (colors == 128).all()
    assert sorted(path.name for path in tmp_path.iterdir()) == ["cloud.ply", "depth.pfm"]
