"""Tests of the disparity metrics against hand computations and a per-pixel loop reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from crfstereo.errors import InputError
from crfstereo.metrics import (
    DisparityMetrics,
    aggregate_metrics,
    disparity_metrics,
    disparity_metrics_by_region,
)

# Hand-made 2 x 3 example. Valid pixels (gt > 0) and their errors |d - d_gt|:
#   (0,0) gt 1    pred 1.5   -> 0.5
#   (0,1) gt 10   pred 12.5  -> 2.5
#   (0,2) gt 50   pred 53.5  -> 3.5   (> 3 and > 5 % of 50 = 2.5: bad3 and D1)
#   (1,0) gt 100  pred 104   -> 4     (> 3 but not > 5 % of 100 = 5: bad3, not D1)
#   (1,1) gt 0 (invalid)     -> not evaluated
#   (1,2) gt 4    pred nan   -> no estimate: bad for every threshold, not in EPE
GROUND_TRUTH = np.array([[1.0, 10.0, 50.0], [100.0, 0.0, 4.0]], dtype=np.float32)
PREDICTION = np.array([[1.5, 12.5, 53.5], [104.0, 9.0, np.nan]], dtype=np.float32)
VALID = GROUND_TRUTH > 0
NONOCCLUDED = np.array([[True, True, False], [True, True, True]])


def test_hand_computed_example():
    metrics = disparity_metrics(PREDICTION, GROUND_TRUTH, VALID)
    assert metrics == DisparityMetrics(
        bad1=80.0,  # 2.5, 3.5, 4, nan of 5
        bad2=80.0,
        bad3=60.0,  # 3.5, 4, nan
        d1=40.0,  # 3.5, nan
        epe=(0.5 + 2.5 + 3.5 + 4.0) / 4,
        density=80.0,
        num_pixels=5,
        num_finite=4,
    )


def test_nonoccluded_mask_restricts_the_evaluated_pixels():
    metrics = disparity_metrics(PREDICTION, GROUND_TRUTH, VALID, nonoccluded_mask=NONOCCLUDED)
    # Left: 0.5, 2.5, 4, nan.
    assert (metrics.bad1, metrics.bad2, metrics.bad3, metrics.d1) == (75.0, 75.0, 50.0, 25.0)
    assert metrics.epe == pytest.approx(7.0 / 3.0, abs=1e-12)
    assert (metrics.density, metrics.num_pixels, metrics.num_finite) == (75.0, 4, 3)
    regions = disparity_metrics_by_region(
        PREDICTION, GROUND_TRUTH, VALID, nonoccluded_mask=NONOCCLUDED
    )
    assert set(regions) == {"all", "noc"}
    assert regions["noc"] == metrics
    assert regions["all"] == disparity_metrics(PREDICTION, GROUND_TRUTH, VALID)
    assert set(disparity_metrics_by_region(PREDICTION, GROUND_TRUTH, VALID)) == {"all"}


def test_d1_differs_from_bad3():
    ground_truth = np.array([[100.0, 10.0, 40.0]])
    prediction = np.array([[104.0, 13.5, 42.5]])  # errors 4, 3.5, 2.5
    metrics = disparity_metrics(prediction, ground_truth, np.ones((1, 3), dtype=bool))
    assert metrics.bad3 == pytest.approx(200.0 / 3)  # 4 and 3.5 exceed 3 px
    assert metrics.d1 == pytest.approx(100.0 / 3)  # only 3.5 also exceeds 5 % (0.5 px)
    assert metrics.bad2 == 100.0


def test_thresholds_are_strict():
    ground_truth = np.array([[8.0, 8.0, 8.0, 100.0]])
    prediction = np.array([[9.0, 10.0, 11.0, 105.0]])  # errors exactly 1, 2, 3 and 5 % of 100
    metrics = disparity_metrics(prediction, ground_truth, np.ones((1, 4), dtype=bool))
    assert metrics.bad1 == 75.0  # 2, 3 and 5 exceed 1; exactly 1 does not
    assert metrics.bad2 == 50.0
    assert metrics.bad3 == 25.0
    assert metrics.d1 == 0.0  # 5 > 3 but 5 is not > 0.05 * 100


def test_non_finite_predictions_are_bad_and_left_out_of_epe():
    ground_truth = np.full((1, 4), 20.0)
    prediction = np.array([[20.0, np.inf, -np.inf, np.nan]])
    metrics = disparity_metrics(prediction, ground_truth, np.ones((1, 4), dtype=bool))
    assert (metrics.bad1, metrics.bad3, metrics.d1) == (75.0, 75.0, 75.0)
    assert metrics.epe == 0.0
    assert metrics.density == 25.0
    none = disparity_metrics(np.full((1, 4), np.nan), ground_truth, np.ones((1, 4), dtype=bool))
    assert none.bad1 == 100.0 and none.density == 0.0 and math.isnan(none.epe)


def test_max_disparity_clips_finite_predictions_only():
    ground_truth = np.array([[50.0, 2.0, 30.0]])
    prediction = np.array([[70.0, -3.0, np.inf]])
    valid = np.ones((1, 3), dtype=bool)
    clipped = disparity_metrics(prediction, ground_truth, valid, max_disparity=60)
    # 70 -> 60 (error 10), -3 -> 0 (error 2), inf stays "no estimate".
    assert clipped.epe == pytest.approx(6.0)
    assert clipped.density == pytest.approx(200.0 / 3)
    assert clipped.bad1 == 100.0 and clipped.bad3 == pytest.approx(200.0 / 3)
    unclipped = disparity_metrics(prediction, ground_truth, valid)
    assert unclipped.epe == pytest.approx((20.0 + 5.0) / 2)


def test_numpy_torch_and_channel_first_agree():
    reference = disparity_metrics(PREDICTION, GROUND_TRUTH, VALID, nonoccluded_mask=NONOCCLUDED)
    as_torch = disparity_metrics(
        torch.from_numpy(PREDICTION)[None],
        torch.from_numpy(GROUND_TRUTH)[None],
        torch.from_numpy(VALID)[None],
        nonoccluded_mask=torch.from_numpy(NONOCCLUDED),
    )
    assert as_torch == reference
    as_float64 = disparity_metrics(
        PREDICTION.astype(np.float64),
        GROUND_TRUTH.astype(np.float64),
        VALID,
        nonoccluded_mask=NONOCCLUDED,
    )
    assert as_float64 == reference


def _loop_reference(prediction, ground_truth, valid):
    """Slow per-pixel transcription of the definitions."""
    counts = {"bad1": 0, "bad2": 0, "bad3": 0, "d1": 0}
    total = finite = 0
    error_sum = 0.0
    for p, g, v in zip(prediction.ravel(), ground_truth.ravel(), valid.ravel(), strict=True):
        if not v:
            continue
        total += 1
        p, g = float(p), float(g)
        if not math.isfinite(p):
            for name in counts:
                counts[name] += 1
            continue
        finite += 1
        error = abs(p - g)
        error_sum += error
        for tau in (1, 2, 3):
            counts[f"bad{tau}"] += error > tau
        counts["d1"] += error > 3 and error > 0.05 * abs(g)
    return {
        **{name: 100.0 * count / total for name, count in counts.items()},
        "epe": error_sum / finite,
        "density": 100.0 * finite / total,
    }


def test_matches_a_per_pixel_loop_on_random_maps():
    rng = np.random.default_rng(0)
    ground_truth = rng.uniform(0.0, 120.0, size=(13, 17))
    prediction = ground_truth + rng.normal(0.0, 4.0, size=ground_truth.shape)
    prediction[rng.uniform(size=prediction.shape) < 0.1] = np.nan
    prediction[rng.uniform(size=prediction.shape) < 0.05] = np.inf
    valid = rng.uniform(size=ground_truth.shape) < 0.8
    metrics = disparity_metrics(prediction, ground_truth, valid).to_dict()
    expected = _loop_reference(prediction, ground_truth, valid)
    assert metrics.keys() == expected.keys()
    for name, value in expected.items():
        assert metrics[name] == pytest.approx(value, rel=1e-12), name


def test_to_dict_has_exactly_the_cli_keys():
    metrics = disparity_metrics(PREDICTION, GROUND_TRUTH, VALID)
    assert list(metrics.to_dict()) == ["bad1", "bad2", "bad3", "d1", "epe", "density"]
    assert metrics.to_dict(include_counts=True)["num_pixels"] == 5


def test_aggregate_mean_over_images_and_pixel_weighted():
    first = disparity_metrics(PREDICTION, GROUND_TRUTH, VALID)  # 5 px, bad3 60, epe 2.625
    second = disparity_metrics(  # 1 px, error 0.25
        np.array([[5.25]]), np.array([[5.0]]), np.array([[True]])
    )
    aggregate = aggregate_metrics([first, second])
    mean, weighted = aggregate["mean_over_images"], aggregate["pixel_weighted"]
    assert mean.bad3 == pytest.approx((60.0 + 0.0) / 2)
    assert weighted.bad3 == pytest.approx(100.0 * 3 / 6)
    assert mean.d1 == pytest.approx(20.0) and weighted.d1 == pytest.approx(100.0 * 2 / 6)
    assert mean.epe == pytest.approx((2.625 + 0.25) / 2)
    assert weighted.epe == pytest.approx((10.5 + 0.25) / 5)
    assert mean.density == pytest.approx(90.0) and weighted.density == pytest.approx(500.0 / 6)
    assert (weighted.num_pixels, weighted.num_finite) == (6, 5)
    # Pixel-weighted equals scoring all pixels at once.
    pooled = disparity_metrics(
        np.concatenate([PREDICTION.ravel(), [5.25]])[None],
        np.concatenate([GROUND_TRUTH.ravel(), [5.0]])[None],
        np.concatenate([VALID.ravel(), [True]])[None],
    )
    for name, value in pooled.to_dict(include_counts=True).items():
        assert getattr(weighted, name) == pytest.approx(value), name
    single = aggregate_metrics([first])
    assert single["mean_over_images"] == single["pixel_weighted"] == first


@pytest.mark.parametrize(
    "prediction, ground_truth, valid, match",
    [
        (np.zeros((2, 3)), np.ones((2, 4)), np.ones((2, 4), bool), "same size"),
        (np.zeros((2, 3)), np.ones((2, 3)), np.zeros((2, 3), bool), "ground truth has no valid"),
        (np.zeros((2, 3)), np.ones((2, 3)), np.ones((2, 3)), "boolean valid_mask"),
        (np.zeros((2, 3)), np.ones((2, 3)), np.ones((2, 4), bool), "valid_mask of the ground"),
        (
            np.zeros((1, 1, 2, 3)),
            np.ones((2, 3)),
            np.ones((2, 3), bool),
            r"\(H, W\) or \(1, H, W\)",
        ),
        (np.zeros((2, 3)).tolist(), np.ones((2, 3)), np.ones((2, 3), bool), "numpy array or torch"),
        (np.zeros((2, 3), complex), np.ones((2, 3)), np.ones((2, 3), bool), "real-valued"),
        (np.zeros((2, 3)), np.full((2, 3), np.inf), np.ones((2, 3), bool), "finite ground truth"),
    ],
)
def test_bad_input(prediction, ground_truth, valid, match):
    with pytest.raises(InputError, match=match):
        disparity_metrics(prediction, ground_truth, valid)


def test_bad_options():
    with pytest.raises(InputError, match="no valid pixels inside nonoccluded_mask"):
        disparity_metrics(PREDICTION, GROUND_TRUTH, VALID, nonoccluded_mask=np.zeros((2, 3), bool))
    with pytest.raises(InputError, match="max_disparity > 0"):
        disparity_metrics(PREDICTION, GROUND_TRUTH, VALID, max_disparity=0)
    with pytest.raises(InputError, match="at least one"):
        aggregate_metrics([])
    with pytest.raises(InputError, match="DisparityMetrics items"):
        aggregate_metrics([{"bad1": 1.0}])


def test_metrics_by_disparity_bins_by_ground_truth():
    from crfstereo.metrics import metrics_by_disparity

    truth = np.array([[2.0, 5.0, 12.0, 30.0]], dtype=np.float32)
    prediction = np.array([[2.0, 9.0, 12.5, 20.0]], dtype=np.float32)
    valid = np.array([[True, True, True, False]])
    bins = metrics_by_disparity(prediction, truth, valid, [0, 8, 16, 64])
    assert [(low, high) for low, high, _ in bins] == [(0, 8), (8, 16), (16, 64)]
    (_, _, near), (_, _, far), (_, _, empty) = bins
    assert near.num_pixels == 2 and near.bad3 == pytest.approx(50.0)
    assert far.num_pixels == 1 and far.bad3 == 0.0
    assert empty is None  # the only pixel there is invalid
    with pytest.raises(InputError, match="increasing bin edges"):
        metrics_by_disparity(prediction, truth, valid, [4, 4])


def _textureless_reference(grey: np.ndarray, window: int, threshold: float) -> np.ndarray:
    """Per-pixel loop: central-difference gradient magnitude, box mean with mirrored edges."""
    height, width = grey.shape
    magnitude = np.zeros_like(grey)
    for y in range(height):
        for x in range(width):
            # np.gradient's one-sided differences at the borders, central ones inside.
            x0, x1 = max(x - 1, 0), min(x + 1, width - 1)
            y0, y1 = max(y - 1, 0), min(y + 1, height - 1)
            gx = (grey[y, x1] - grey[y, x0]) / (x1 - x0)
            gy = (grey[y1, x] - grey[y0, x]) / (y1 - y0)
            magnitude[y, x] = math.hypot(gx, gy)
    half = window // 2
    padded = np.pad(magnitude, half, mode="symmetric")  # scipy's "reflect"
    mask = np.zeros(grey.shape, dtype=bool)
    for y in range(height):
        for x in range(width):
            mask[y, x] = padded[y : y + window, x : x + window].mean() < threshold
    return mask


def test_textureless_mask_matches_a_per_pixel_loop():
    from crfstereo.metrics import textureless_mask

    rng = np.random.default_rng(0)
    image = rng.random((3, 9, 14)) * np.linspace(0.0, 1.0, 14)  # texture fading to the left
    reference = _textureless_reference(image.mean(axis=0), window=5, threshold=0.05)
    mask = textureless_mask(image, window=5, threshold=0.05)
    assert mask.dtype == np.bool_ and mask.shape == (9, 14)
    assert 0 < reference.sum() < reference.size  # the case separates the two regions
    np.testing.assert_array_equal(mask, reference)
    np.testing.assert_array_equal(
        textureless_mask(torch.from_numpy(image), window=5, threshold=0.05), mask
    )


def test_textureless_mask_flat_half_against_textured_half():
    from crfstereo.metrics import textureless_mask

    rng = np.random.default_rng(1)
    image = np.full((40, 60), 0.5)
    image[:, 30:] = rng.random((40, 30))  # right half: random texture
    mask = textureless_mask(image, window=9)
    assert mask[:, :25].all()  # flat, and its window clear of the texture's gradient
    assert not mask[:, 30:].any()
    assert textureless_mask(np.zeros((1, 5, 5)), window=1).all()


@pytest.mark.parametrize(
    "image, options, match",
    [
        (np.zeros(5), {}, "shape"),
        (np.zeros((1, 5)), {}, "H, W >= 2"),
        ([[0.0, 1.0]], {}, "numpy array or torch tensor"),
        (np.zeros((5, 5)), {"window": 4}, "odd window"),
        (np.zeros((5, 5)), {"threshold": 0.0}, "threshold > 0"),
    ],
)
def test_textureless_mask_bad_input(image, options, match):
    from crfstereo.metrics import textureless_mask

    with pytest.raises(InputError, match=match):
        textureless_mask(image, **options)
