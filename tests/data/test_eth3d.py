"""ETH3D two-view reader and metrics on tiny trees written in its format in tmp_path."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from crfstereo.data import ETH3D, build_dataset
from crfstereo.errors import InputError
from crfstereo.io import write_pfm
from crfstereo.metrics import eth3d_metrics

HEIGHT, WIDTH = 4, 6


def make_scene(folder, seed=0, *, ndisp="32", gt_folder=None, mask=True, right=True):
    """One scene as ETH3D ships it: grey 8-bit views, Middlebury-style calib.txt, PFM GT
    (inf = unknown) and mask0nocc.png (255 non-occluded, 128 occluded, 0 no GT)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in ("im0.png", "im1.png") if right else ("im0.png",):
        Image.fromarray(rng.integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)).save(folder / name)
    if ndisp is not None:
        (folder / "calib.txt").write_text(
            "cam0=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
            "cam1=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
            f"doffs=0\nbaseline=59.9342\nwidth={WIDTH}\nheight={HEIGHT}\nndisp={ndisp}\n"
            "isint=0\nvmin=11\nvmax=30\n"
        )
    disparity = (rng.random((HEIGHT, WIDTH)) * 20 + 1).astype(np.float32)
    disparity[0, :2] = np.inf
    occlusion = np.full((HEIGHT, WIDTH), 255, np.uint8)
    occlusion[2, 3:] = 128
    occlusion[0, :2] = 0
    target = folder if gt_folder is None else gt_folder
    if gt_folder is not False:
        target.mkdir(parents=True, exist_ok=True)
        write_pfm(target / "disp0GT.pfm", disparity)
        if mask:
            Image.fromarray(occlusion).save(target / "mask0nocc.png")
    return disparity, occlusion


def test_training_scenes_read_ground_truth_mask_and_ndisp(tmp_path):
    disparity, occlusion = make_scene(tmp_path / "two_view_training" / "playground_1l")
    make_scene(tmp_path / "two_view_training" / "delivery_area_1l", seed=3, ndisp="48", mask=False)
    dataset = build_dataset("eth3d", tmp_path)
    assert isinstance(dataset, ETH3D)
    assert dataset.names == ["delivery_area_1l", "playground_1l"] and len(dataset) == 2
    sample = dataset[1]
    assert sample.name == "eth3d/playground_1l" and sample.max_disparity == 32
    assert sample.left.shape == (3, HEIGHT, WIDTH)  # grey views become three channels
    valid = np.isfinite(disparity)
    np.testing.assert_array_equal(sample.valid_mask[0].numpy(), valid)
    np.testing.assert_array_equal(sample.disparity[0].numpy(), np.where(valid, disparity, 0))
    np.testing.assert_array_equal(sample.nonoccluded_mask[0].numpy(), (occlusion == 255) & valid)
    assert not sample.nonoccluded_mask[0, 2, 3:].any()  # 128 = occluded
    other = dataset[0]
    assert other.max_disparity == 48 and other.nonoccluded_mask is None
    assert ETH3D(tmp_path, max_disparity=64)[0].max_disparity == 64
    assert "2 training scenes" in repr(dataset)


def test_ground_truth_unpacked_beside_the_images_and_root_as_the_scene_folder(tmp_path):
    scenes = tmp_path / "two_view_training"
    disparity, _ = make_scene(scenes / "lakeside_1l", gt_folder=tmp_path / "two_view_training_gt"
                              / "lakeside_1l")  # fmt: skip
    for root in (tmp_path, scenes):
        sample = ETH3D(root)[0]
        assert sample.name == "eth3d/lakeside_1l"
        np.testing.assert_array_equal(sample.valid_mask[0].numpy(), np.isfinite(disparity))
        assert sample.nonoccluded_mask is not None


def test_test_subset_has_no_ground_truth(tmp_path):
    make_scene(tmp_path / "two_view_test" / "lakeside_2l", gt_folder=False)
    sample = ETH3D(tmp_path, subset="test")[0]
    assert sample.disparity is None and sample.valid_mask is None and sample.max_disparity == 32


def test_every_missing_file_is_named(tmp_path):
    with pytest.raises(InputError, match="expected an ETH3D folder at"):
        ETH3D(tmp_path / "nowhere")
    with pytest.raises(InputError, match="subset 'training' or 'test'"):
        ETH3D(tmp_path, subset="val")
    with pytest.raises(InputError, match="im0.png, im1.png and calib.txt in .*two_view_training"):
        ETH3D(tmp_path)
    scenes = tmp_path / "two_view_training"
    make_scene(scenes / "a_scene", right=False)
    with pytest.raises(InputError, match="right view .*im1.png for ETH3D scene a_scene"):
        ETH3D(tmp_path)
    (scenes / "a_scene" / "calib.txt").unlink()
    make_scene(scenes / "a_scene", ndisp=None)
    with pytest.raises(InputError, match="calibration file .*calib.txt.*'ndisp=<integer>'"):
        ETH3D(tmp_path)
    make_scene(scenes / "a_scene", ndisp="many")
    with pytest.raises(InputError, match="'ndisp=<integer>' in ETH3D calibration .*'many'"):
        ETH3D(tmp_path)
    (scenes / "a_scene" / "disp0GT.pfm").unlink()
    (scenes / "a_scene" / "calib.txt").write_text("ndisp=16\n")
    with pytest.raises(InputError, match="disp0GT.pfm in .*two_view_training_gt.*subset='test'"):
        ETH3D(tmp_path)
    with pytest.raises(InputError, match="unknown option.*resolution"):
        build_dataset("eth3d", tmp_path, resolution="Q")


def test_eth3d_metrics_by_hand():
    truth = np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 0.0]])
    valid = np.array([[True, True, True, True, True, False]])
    nonoccluded = np.array([[True, True, False, True, False, False]])
    prediction = truth + np.array([[0.2, 0.7, 1.5, 5.0, np.inf, 9.0]])
    scores = eth3d_metrics(prediction, truth, valid, nonoccluded_mask=nonoccluded)
    # all: errors 0.2, 0.7, 1.5, 5, (no estimate: bad everywhere, not in avgerr)
    assert scores["all"] == pytest.approx(
        {"bad0.5": 80.0, "bad1": 60.0, "bad2": 40.0, "bad4": 40.0, "avgerr": 7.4 / 4}
    )
    # noc: errors 0.2, 0.7, 5
    assert scores["noc"] == pytest.approx(
        {"bad0.5": 200 / 3, "bad1": 100 / 3, "bad2": 100 / 3, "bad4": 100 / 3, "avgerr": 5.9 / 3}
    )
    assert set(eth3d_metrics(prediction, truth, valid)) == {"all"}


def test_evaluate_adds_eth3d_metrics(tmp_path):
    from crfstereo.evaluation import evaluate_predictions

    disparity, _ = make_scene(tmp_path / "two_view_training" / "playground_1l")
    predictions = tmp_path / "predictions"
    predictions.mkdir()
    estimate = np.where(np.isfinite(disparity), disparity + 0.75, 0).astype(np.float32)
    write_pfm(predictions / "playground_1l.pfm", estimate)
    result = evaluate_predictions(ETH3D(tmp_path), predictions)
    pair = result["pairs"][0]
    assert pair["bad1"] == 0 and pair["eth3d"]["all"]["bad0.5"] == 100
    assert pair["eth3d"]["noc"]["avgerr"] == pytest.approx(0.75, abs=1e-5)
    assert result["eth3d_mean_over_images"]["all"]["bad0.5"] == 100


def test_cli_evaluate_prints_eth3d_metrics(tmp_path, capsys):
    from crfstereo.cli import main

    disparity, _ = make_scene(tmp_path / "two_view_training" / "playground_1l")
    predictions = tmp_path / "predictions"
    predictions.mkdir()
    write_pfm(predictions / "playground_1l.pfm", np.where(np.isfinite(disparity), disparity, 0))
    code = main(["evaluate", "--dataset", "eth3d", "--root", str(tmp_path), "--predictions",
                 str(predictions)])  # fmt: skip
    output = capsys.readouterr().out
    assert code == 0
    assert "ETH3D all: bad0.5 0.00  bad1 0.00  bad2 0.00  bad4 0.00  avgerr 0.000 px" in output
    assert "ETH3D noc:" in output


def test_samples_carry_the_calibration_and_a_scene_missing_files_fails_alone(tmp_path):
    scenes = tmp_path / "two_view_training"
    make_scene(scenes / "a_scene")
    make_scene(scenes / "b_scene", seed=1, right=False)
    dataset = ETH3D(tmp_path)
    calibration = dataset[0].calibration
    assert calibration.baseline == pytest.approx(0.0599342) and calibration.cx == 553.869
    assert list(dataset.problems) == ["eth3d/b_scene"]
    with pytest.raises(InputError, match="right view .*b_scene/im1.png for ETH3D scene b_scene"):
        dataset[1]
