"""Pseudo-labels: the confidence measures, the kept labels' accuracy on synthetic ground truth,
the batch command's files, resume and bad-pair report."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.cli import main
from crfstereo.data import build_dataset
from crfstereo.errors import InputError
from crfstereo.training.pseudo_labels import (
    ConfidenceFeatures,
    PseudoLabelConfig,
    PseudoLabeler,
    _cost_margin,
    _lr_difference,
    confident_mask,
    left_right_mask,
    pseudo_label_dataset,
)

LABELS = 24


def test_lr_difference_is_zero_for_consistent_views_and_inf_outside():
    left = np.full((2, 8), 2.0, dtype=np.float32)
    right = np.full((2, 8), 2.0, dtype=np.float32)
    right[0, 3] = 3.25  # seen from left column 5 (5 - 2 = 3)
    difference = _lr_difference(left, right)
    assert np.isinf(difference[:, :2]).all()  # x - d < 0
    assert difference[0, 5] == pytest.approx(1.25)
    assert difference[1, 2:].max() == 0 and difference[0, 2:5].max() == 0


def test_cost_margin_skips_the_best_labels_neighbours_and_unmatched_labels():
    cost = torch.tensor([0.0, -1.0, -0.9, 0.5, -0.2, -3.0]).view(1, 6, 1, 1)
    mask = torch.tensor([True, True, True, True, True, False]).view(1, 6, 1, 1)
    best = torch.tensor([[[[1]]]])
    # label 5 (-3.0) has no match; labels 0 and 2 are neighbours of 1; next: label 4 (-0.2)
    assert _cost_margin(cost, mask, best)[0, 0] == pytest.approx(0.8)


def test_confident_mask_applies_each_threshold():
    features = ConfidenceFeatures(
        disparity=np.array([[5.0, 5.0, 5.0, 5.0, 0.0]], dtype=np.float32),
        lr_difference=np.array([[0.1, 0.6, 0.1, 0.1, 0.0]], dtype=np.float32),
        margin=np.array([[1.0, 1.0, 0.1, 1.0, 1.0]], dtype=np.float32),
        median_deviation=np.array([[0.0, 0.0, 0.0, 0.5, 0.0]], dtype=np.float32),
    )
    config = PseudoLabelConfig(lr_tolerance=0.5, min_margin=0.5, max_median_deviation=0.25)
    assert confident_mask(features, config).tolist() == [[True, False, False, False, False]]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"pipeline": "wta"}, "pseudo-label pipeline"),
        ({"lr_tolerance": 0.0}, "lr_tolerance > 0"),
        ({"min_margin": -1.0}, "min_margin >= 0"),
        ({"left_right_mask_tolerance": 0.0}, "left_right_mask_tolerance > 0"),
    ],
)
def test_config_rejects_bad_values(options, message):
    with pytest.raises(InputError, match=message):
        PseudoLabelConfig(**options)


def _synthetic_pair():
    return build_dataset(
        "synthetic", None, num_samples=1, height=64, width=128, max_disparity=LABELS, seed=3
    )[0]


def test_kept_labels_are_accurate_on_synthetic_ground_truth():
    sample = _synthetic_pair()
    labeler = PseudoLabeler(PseudoLabelConfig(weights="mccnn-fast-kitti2012"))
    features = labeler(sample.left[None], sample.right[None], LABELS)
    truth = sample.disparity[0].numpy()
    lr_only = confident_mask(
        features, PseudoLabelConfig(min_margin=0.0, max_median_deviation=float("inf"))
    )
    kept = confident_mask(features, PseudoLabelConfig())
    error_all = np.abs(features.disparity - truth)
    assert 0.1 < kept.mean() < lr_only.mean() <= 1.0
    # the confident labels are more accurate than the map as a whole
    assert (error_all[kept] <= 1).mean() > max(0.9, (error_all <= 1).mean())


def _folder(tmp_path, count=2, width=128):
    root = tmp_path / "pairs"
    for view in ("left", "right"):
        (root / view).mkdir(parents=True)
    for index in range(count):
        sample = build_dataset(
            "synthetic", None, num_samples=1, height=64, width=width, max_disparity=16, seed=index
        )[0]
        for view in ("left", "right"):
            array = (getattr(sample, view).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
            Image.fromarray(array).save(root / view / f"pair{index}.png")
    return root


def test_dataset_writes_maps_the_folder_reader_reads_back_and_resumes(tmp_path):
    root = _folder(tmp_path)
    output = tmp_path / "out"
    config = PseudoLabelConfig(weights="mccnn-fast-kitti2012", max_disparity=LABELS)
    dataset = build_dataset("folder", root)
    report = pseudo_label_dataset(dataset, output, config=config, progress=False)
    assert report.ok and report.written == ["pairs/pair0", "pairs/pair1"]
    assert sorted(path.name for path in (output / "disparity").iterdir()) == [
        "pairs_pair0.png",
        "pairs_pair1.png",
    ]
    assert (output / "left" / "pairs_pair0.png").resolve() == (root / "left/pair0.png").resolve()
    labelled = build_dataset("folder", output)
    sample = labelled[0]
    assert sample.disparity is not None and 0 < sample.valid_mask.float().mean() < 1
    assert (sample.disparity[~sample.valid_mask] == 0).all()
    assert torch.equal(sample.left, dataset[0].left)
    again = pseudo_label_dataset(dataset, output, config=config, progress=False)
    assert again.written == [] and again.skipped == ["pairs/pair0", "pairs/pair1"]


def test_dataset_reports_a_pair_too_narrow_for_the_labels(tmp_path):
    root = _folder(tmp_path, count=1, width=20)
    report = pseudo_label_dataset(
        build_dataset("folder", root),
        tmp_path / "out",
        config=PseudoLabelConfig(max_disparity=LABELS),
        progress=False,
    )
    assert not report.ok and report.failed[0].name == "pairs/pair0"
    assert "wider" in report.failed[0].reason or "width" in report.failed[0].reason
    assert not (tmp_path / "out" / "disparity" / "pairs_pair0.png").exists()


def test_cli_pseudo_label(tmp_path, capsys):
    root = _folder(tmp_path, count=1)
    code = main(
        [
            "--threads",
            "1",
            "pseudo-label",
            "--dataset",
            "folder",
            "--root",
            str(root),
            "--output-dir",
            str(tmp_path / "out"),
            "--max-disparity",
            str(LABELS),
            "--lr-mask-tolerance",
            "0.5",
        ]
    )
    assert code == 0 and "1 written" in capsys.readouterr().out
    assert (tmp_path / "out" / "disparity" / "pairs_pair0.png").is_file()
    assert (tmp_path / "out" / "lr_mask" / "pairs_pair0.png").is_file()
    with pytest.raises(SystemExit) as stop:
        main(["pseudo-label", "--dataset", "folder", "--root", str(root)])
    assert stop.value.code == 2  # --output-dir is required


def test_left_right_mask_is_the_left_right_check_alone():
    features = ConfidenceFeatures(
        disparity=np.array([[1.0, 2.0, 3.0, 0.0]], np.float32),
        lr_difference=np.array([[0.1, 0.4, 0.6, np.inf]], np.float32),
        margin=np.zeros((1, 4), np.float32),  # fails the margin test everywhere
        median_deviation=np.full((1, 4), 9.0, np.float32),
    )
    assert left_right_mask(features, 0.5).tolist() == [[True, True, False, False]]
    assert not confident_mask(features, PseudoLabelConfig()).any()


def test_masks_are_added_to_a_labelled_folder_and_read_back_with_the_pairs(tmp_path):
    root = _folder(tmp_path)
    output = tmp_path / "out"
    config = PseudoLabelConfig(weights="mccnn-fast-kitti2012", max_disparity=LABELS)
    dataset = build_dataset("folder", root)
    pseudo_label_dataset(dataset, output, config=config, progress=False)
    maps = {path.name: path.read_bytes() for path in (output / "disparity").iterdir()}
    masked = replace(config, left_right_mask_tolerance=0.5)
    report = pseudo_label_dataset(dataset, output, config=masked, progress=False)
    assert report.ok and report.written == ["pairs/pair0", "pairs/pair1"]
    assert "nan" not in report.summary() and "2 left-right masks" in report.summary()
    assert {path.name: path.read_bytes() for path in (output / "disparity").iterdir()} == maps
    assert sorted(path.name for path in (output / "lr_mask").iterdir()) == sorted(maps)
    for name in report.written:  # the left-right check alone keeps more than all three tests
        assert report.mask_density[name] > report.label_density[name] > 0
    sample = build_dataset("folder", output, left_right_mask_dir="lr_mask")[0]
    assert sample.left_right_mask is not None
    # a labelled pixel passed a stricter left-right check (0.2 px) of the same maps
    assert bool(sample.left_right_mask[sample.valid_mask].all())
    assert sample.left_right_mask.float().mean() > sample.valid_mask.float().mean()
    again = pseudo_label_dataset(dataset, output, config=masked, progress=False)
    assert again.written == [] and len(again.skipped) == 2
    fresh = pseudo_label_dataset(dataset, tmp_path / "fresh", config=masked, progress=False)
    assert fresh.ok and set(fresh.density) == set(fresh.mask_density) == set(fresh.written)
    assert "left-right masks" in fresh.summary()
