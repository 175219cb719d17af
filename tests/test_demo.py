"""crfstereo demo: the embedded pair, the files it writes, the printed table."""

import numpy as np

from crfstereo.cli import build_parser, main
from crfstereo.demo import (
    DEMO_CALIBRATION,
    DEMO_MAX_DISPARITY,
    DemoConfig,
    default_pipeline,
    embedded_pair,
)
from crfstereo.depth import disparity_to_depth
from crfstereo.io import read_pfm, read_ply


def test_embedded_pair_has_ground_truth():
    left, right, disparity, valid = embedded_pair()
    assert left.shape == right.shape and left.shape[:2] == disparity.shape == valid.shape
    assert 0.9 < valid.mean() and disparity[valid].max() < DEMO_MAX_DISPARITY


def test_the_default_is_the_trained_crf_and_the_cli_matches_the_config():
    assert default_pipeline() == "crf" and DemoConfig().weights == "crf-trained-kitti"
    defaults = build_parser().parse_args(["demo"])
    assert defaults.compare.split(",") == list(DemoConfig().compare)
    assert defaults.weights == DemoConfig().weights


def test_demo_writes_maps_and_prints_a_table(tmp_path, capsys):
    """A fast main pipeline (census) beside wta keeps this test short; the default run is
    ``make demo``."""
    output = tmp_path / "demo"
    argv = ["demo", "--output", str(output), "--pipeline", "census", "--compare", "wta"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "weights crf-trained-kitti" in printed
    rows = [line.split() for line in printed.splitlines() if line.split()[:1] == ["census"]]
    assert rows and 0 < float(rows[0][2]) < 100  # bad3 of census on Motorcycle
    disparity = read_pfm(output / "disparity.pfm")
    assert disparity.shape == embedded_pair()[2].shape and np.isfinite(disparity).all()
    for name in ("disparity.png", "error.png", "disparity-wta.png"):
        assert (output / name).is_file(), name
    assert "warm-up s" in printed and float(rows[0][5]) >= 0  # first call timed apart
    points, colors = read_ply(output / "cloud.ply")
    depth = disparity_to_depth(disparity, DEMO_CALIBRATION)
    assert len(points) == np.isfinite(depth).sum() and colors.dtype == np.uint8


def test_demo_calibration_is_for_the_embedded_images():
    left = embedded_pair()[0]
    assert (DEMO_CALIBRATION.height, DEMO_CALIBRATION.width) == left.shape[:2] == (500, 741)
    # The motorcycle stands a few metres from the rig: the ground truth's median depth.
    _, _, disparity, valid = embedded_pair()
    depth = disparity_to_depth(disparity, DEMO_CALIBRATION, valid_mask=valid)
    assert 1.5 < float(np.median(depth[valid])) < 4.0
