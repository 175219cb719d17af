"""``crfstereo predict --depth/--point-cloud`` for one pair and for a dataset."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from crfstereo.cli import main
from crfstereo.io import read_depth, read_pfm, read_ply, write_kitti_disparity

HEIGHT, WIDTH, SHIFT = 30, 48, 3
FOCAL, CX, CY, DOFFS, BASELINE_MM = 400.0, 20.5, 14.25, 2.5, 150.0
CALIB = (
    f"cam0=[{FOCAL} 0 {CX}; 0 {FOCAL} {CY}; 0 0 1]\n"
    f"cam1=[{FOCAL} 0 {CX + DOFFS}; 0 {FOCAL} {CY}; 0 0 1]\n"
    f"doffs={DOFFS}\nbaseline={BASELINE_MM}\nwidth={WIDTH}\nheight={HEIGHT}\nndisp=8\n"
)
CENSUS = ["--pipeline", "census", "--max-disparity", "8", "--device", "cpu"]


def _pair(folder, seed=0, left_name="left.png", right_name="right.png"):
    folder.mkdir(parents=True, exist_ok=True)
    scene = np.random.default_rng(seed).random((HEIGHT, WIDTH + SHIFT, 3)) * 255
    scene = scene.astype(np.uint8)
    Image.fromarray(scene[:, :WIDTH]).save(folder / left_name)
    Image.fromarray(np.ascontiguousarray(scene[:, SHIFT:])).save(folder / right_name)
    return folder / left_name, folder / right_name


def _predict(tmp_path, *extra):
    left, right = _pair(tmp_path)
    output = tmp_path / "disparity.pfm"
    return main(
        ["--threads", "1", "predict", str(left), str(right), "--output", str(output)]
        + CENSUS
        + [str(part) for part in extra]
    )


def _check_depth_and_cloud(disparity, depth, points, colors, left_image):
    """Depth = f B / (d + doffs) within 0.5 %; points project onto their pixels with z = Z."""
    expected = FOCAL * (BASELINE_MM / 1000) / (disparity.astype(np.float64) + DOFFS)
    np.testing.assert_allclose(depth, expected, rtol=0.005)
    x, y, z = points.T.astype(np.float64)
    columns = FOCAL * x / z + CX
    rows = FOCAL * y / z + CY
    pixel_rows, pixel_columns = np.round(rows).astype(int), np.round(columns).astype(int)
    assert np.abs(columns - pixel_columns).max() < 1e-3
    assert np.abs(rows - pixel_rows).max() < 1e-3
    np.testing.assert_allclose(z, depth[pixel_rows, pixel_columns], rtol=1e-6)
    assert len(points) == np.isfinite(depth).sum()
    np.testing.assert_array_equal(colors, left_image[pixel_rows, pixel_columns])


def test_one_pair_with_calib_txt_writes_depth_and_cloud(tmp_path, capsys):
    (tmp_path / "calib.txt").write_text(CALIB)
    status = _predict(
        tmp_path,
        "--calib",
        tmp_path / "calib.txt",
        "--depth",
        tmp_path / "depth.pfm",
        "--point-cloud",
        tmp_path / "cloud.ply",
    )
    assert status == 0, capsys.readouterr().err
    assert "wrote " + str(tmp_path / "cloud.ply") in capsys.readouterr().out
    disparity = read_pfm(tmp_path / "disparity.pfm")
    points, colors = read_ply(tmp_path / "cloud.ply")
    left_image = np.asarray(Image.open(tmp_path / "left.png"))
    _check_depth_and_cloud(
        disparity, read_depth(tmp_path / "depth.pfm"), points, colors, left_image
    )


def test_plain_values_and_a_png_depth_in_millimetres(tmp_path, capsys):
    status = _predict(
        tmp_path,
        "--focal",
        FOCAL,
        "--baseline",
        BASELINE_MM / 1000,
        "--doffs",
        DOFFS,
        "--depth",
        tmp_path / "depth.png",
    )
    assert status == 0, capsys.readouterr().err
    disparity = read_pfm(tmp_path / "disparity.pfm")
    millimetres = np.asarray(Image.open(tmp_path / "depth.png")).astype(np.float64)
    expected = 1000 * FOCAL * (BASELINE_MM / 1000) / (disparity.astype(np.float64) + DOFFS)
    assert np.abs(millimetres - expected).max() <= 0.5 + 1e-6 * expected.max()  # float32 Z


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--depth", "DIR/depth.pfm"], r"depth and point clouds need the pair's calibration"),
        (["--point-cloud", "DIR/cloud.ply"], r"need the pair's calibration.*--focal PX"),
        (["--calib", "DIR/none.txt", "--depth", "DIR/d.pfm"], r"calibration file .*none.txt"),
        (["--calib", "DIR/bad.txt", "--depth", "DIR/d.pfm"], r"cannot read .*bad.txt' as a ster"),
        (["--calib", "DIR/small.txt", "--depth", "DIR/d.pfm"], r"is for 40x30 .* pair is 48x30"),
        (["--focal", "400", "--depth", "DIR/d.pfm"], r"need --focal PX and --baseline M"),
        (["--calib", "DIR/small.txt", "--focal", "4"], r"either --calib FILE or --focal"),
        (["--focal", "4", "--baseline", "1", "--depth", "DIR/d.tif"], r"depth path ending in"),
        (["--focal", "4", "--baseline", "1", "--point-cloud", "DIR/c.txt"], r"ending in .ply"),
        (["--focal", "4", "--baseline", "1", "--depth"], r"--depth for one pair needs a file"),
    ],
)
def test_bad_calibration_options_give_one_line_errors(tmp_path, capsys, extra, message):
    (tmp_path / "bad.txt").write_text("focal=400\n")
    (tmp_path / "small.txt").write_text(CALIB.replace(f"width={WIDTH}", "width=40"))
    status = _predict(tmp_path, *(part.replace("DIR", str(tmp_path)) for part in extra))
    error = capsys.readouterr().err
    assert status == 2 and error.count("\n") == 1, error
    assert error.startswith("crfstereo: error: ")
    assert __import__("re").search(message, error), error
    assert not (tmp_path / "disparity.pfm").exists()  # refused before anything was written


def _middlebury_tree(root):
    for index, scene in enumerate(("Alpha", "Beta")):
        _pair(root / scene, index, "im0.png", "im1.png")
        (root / scene / "calib.txt").write_text(CALIB)
    (root / "Beta" / "calib.txt").write_text("ndisp=8\n")  # no geometry
    return root


def test_dataset_writes_depth_and_clouds_beside_the_maps_and_resumes(tmp_path, capsys):
    root = _middlebury_tree(tmp_path / "mb")
    arguments = ["--threads", "1", "predict", "--dataset", "middlebury2014", "--root", str(root)]
    arguments += ["--output-dir", str(tmp_path / "out"), *CENSUS]
    assert main(arguments) == 0  # maps only
    assert main(arguments + ["--depth", "--point-cloud"]) == 1  # Beta has no calibration
    error = capsys.readouterr().err
    assert "failed pair middlebury2014/mb/Beta: no calibration for middlebury2014/mb/Beta" in error
    name = "middlebury2014_mb_Alpha"
    disparity = read_pfm(tmp_path / "out" / f"{name}.pfm")  # the map already there, reused
    depth = read_depth(tmp_path / "out" / "depth" / f"{name}.pfm")
    points, colors = read_ply(tmp_path / "out" / "cloud" / f"{name}.ply")
    left_image = np.asarray(Image.open(root / "Alpha" / "im0.png"))
    _check_depth_and_cloud(disparity, depth, points, colors, left_image)
    (tmp_path / "out" / "cloud" / f"{name}.ply").unlink()
    (root / "Beta" / "calib.txt").write_text(CALIB)
    assert main(arguments + ["--depth", "--point-cloud"]) == 0
    summary = capsys.readouterr().out
    assert "2 written, 0 already there, 0 failed" in summary
    assert (tmp_path / "out" / "cloud" / f"{name}.ply").is_file()
    assert main(arguments + ["--depth", "png"]) == 0
    assert (tmp_path / "out" / "depth" / f"{name}.png").is_file()
    assert main(arguments + ["--depth", "png"]) == 0
    assert "0 written, 2 already there" in capsys.readouterr().out


def test_kitti_dataset_reads_its_calibration_folder(tmp_path, capsys):
    folder = tmp_path / "kitti" / "training"
    _pair(tmp_path / "tmp", 0)
    for name in ("image_2", "image_3", "disp_occ_0", "calib_cam_to_cam"):
        (folder / name).mkdir(parents=True)
    (tmp_path / "tmp" / "left.png").rename(folder / "image_2" / "000000_10.png")
    (tmp_path / "tmp" / "right.png").rename(folder / "image_3" / "000000_10.png")
    write_kitti_disparity(folder / "disp_occ_0" / "000000_10.png", np.full((HEIGHT, WIDTH), 3.0))

    def row(x):
        return f"{FOCAL} 0 {CX} {-FOCAL * x} 0 {FOCAL} {CY} 0 0 0 1 0"

    (folder / "calib_cam_to_cam" / "000000.txt").write_text(
        f"S_rect_02: {WIDTH} {HEIGHT}\nP_rect_02: {row(0.0)}\nP_rect_03: {row(0.05)}\n"
    )
    status = main(
        ["--threads", "1", "predict", "--dataset", "kitti2015", "--root", str(tmp_path / "kitti")]
        + ["--output-dir", str(tmp_path / "out"), *CENSUS, "--depth", "png", "--point-cloud"]
    )
    assert status == 0, capsys.readouterr().err
    millimetres = np.asarray(Image.open(tmp_path / "out" / "depth_0" / "000000_10.png"))
    disparity = np.asarray(Image.open(tmp_path / "out" / "disp_0" / "000000_10.png")) / 256.0
    expected = 1000 * FOCAL * 0.05 / disparity  # from the map's 1/256 px steps
    fits = expected <= 65535
    assert fits.mean() > 0.5 and (millimetres[~fits] == 0).all()  # beyond 65.535 m: none
    # rounding to millimetres, plus the map's quantisation (half of 1/256 px)
    tolerance = 0.5 + expected * (0.5 / 256) / disparity + 1e-6 * expected
    assert (np.abs(millimetres - expected) <= tolerance)[fits].all()
    assert (tmp_path / "out" / "cloud_0" / "000000_10.ply").is_file()


def test_dataset_refuses_one_pair_calibration_options(tmp_path, capsys):
    root = _middlebury_tree(tmp_path / "mb")
    status = main(
        ["predict", "--dataset", "middlebury2014", "--root", str(root), "--output-dir"]
        + [str(tmp_path / "out"), "--calib", "calib.txt", "--depth"]
    )
    assert status == 2
    assert "--calib belong(s) to one-pair prediction" in capsys.readouterr().err


@pytest.mark.shared_data
def test_real_middlebury_motorcycle_depth_and_cloud(shared_data, tmp_path, capsys):
    """The real trainingQ pair with its calib.txt, the cheap sgm pipeline at full size."""
    scene = shared_data / "middlebury2014" / "trainingQ" / "Motorcycle"
    from crfstereo.io import read_middlebury_calibration

    calibration = read_middlebury_calibration(scene / "calib.txt")
    status = main(
        ["--threads", "1", "predict", str(scene / "im0.png"), str(scene / "im1.png")]
        + ["--output", str(tmp_path / "disparity.pfm"), "--pipeline", "sgm"]
        + ["--max-disparity", "70", "--device", "cpu", "--calib", str(scene / "calib.txt")]
        + ["--depth", str(tmp_path / "depth.pfm"), "--point-cloud", str(tmp_path / "cloud.ply")]
    )
    assert status == 0, capsys.readouterr().err
    disparity = read_pfm(tmp_path / "disparity.pfm")
    depth = read_depth(tmp_path / "depth.pfm")
    expected = (
        calibration.focal_length
        * calibration.baseline
        / (disparity.astype(np.float64) + calibration.doffs)
    )
    assert depth.shape == (497, 741) and np.isfinite(depth).all()
    assert np.max(np.abs(depth - expected) / expected) < 0.005
    points, _ = read_ply(tmp_path / "cloud.ply")
    x, y, z = points.T.astype(np.float64)
    columns = calibration.focal_length * x / z + calibration.cx
    rows = calibration.focal_length * y / z + calibration.cy
    pixel_rows, pixel_columns = np.round(rows).astype(int), np.round(columns).astype(int)
    assert np.abs(columns - pixel_columns).max() < 1e-2 and np.abs(rows - pixel_rows).max() < 1e-2
    np.testing.assert_allclose(z, depth[pixel_rows, pixel_columns], rtol=1e-6)
