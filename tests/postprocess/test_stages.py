"""Post-processing stages against small loop references, plus shapes and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from crfstereo.errors import InputError
from crfstereo.postprocess import (
    MATCH,
    MISMATCH,
    MISMATCH_DIRECTIONS,
    OCCLUSION,
    PRESETS,
    cross_arms,
    cross_based_cost_aggregation,
    fill_mismatches,
    fill_occlusions,
    get_preset,
    left_right_check,
    mccnn_stereo_method,
    median_filter,
    subpixel_enhancement,
    thresholded_gaussian_filter,
)


def _rng(seed=0):
    return np.random.default_rng(seed)


def _cross_reference(image, L1, tau1):
    H, W = image.shape
    out = np.zeros((4, H, W), np.int64)
    for k, (dx, dy) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        for y in range(H):
            for x in range(W):
                xx, yy = x + dx, y + dy
                while True:
                    if not (0 <= xx < W and 0 <= yy < H):
                        break
                    dist = max(abs(xx - x), abs(yy - y))
                    if dist != 1:
                        if abs(image[yy, xx] - image[y, x]) >= tau1 or dist >= L1:
                            break
                    xx, yy = xx + dx, yy + dy
                out[k, y, x] = xx if k <= 1 else yy
    return out


def _cbca_reference(vol, c0, c1, sign):
    D, H, W = vol.shape
    out = vol.copy()
    for d in range(D):
        for y in range(H):
            for x in range(W):
                xm = x + sign * d
                if not 0 <= xm < W:
                    continue
                total, count = 0.0, 0
                for yy in range(max(c0[2, y, x], c1[2, y, xm]) + 1, min(c0[3, y, x], c1[3, y, xm])):
                    lo = max(c0[0, yy, x], c1[0, yy, xm] - sign * d)
                    hi = min(c0[1, yy, x], c1[1, yy, xm] - sign * d)
                    for xx in range(lo + 1, hi):
                        total += vol[d, yy, xx]
                        count += 1
                out[d, y, x] = total / count
    return out


@pytest.mark.parametrize("L1,tau1", [(0, 0.0), (4, 0.5), (9, 0.8)])
def test_cross_arms_match_reference(L1, tau1):
    image = _rng().standard_normal((7, 9))
    arms = cross_arms(
        torch.from_numpy(image)[None, None], max_arm_length=L1, intensity_threshold=tau1
    )
    np.testing.assert_array_equal(arms[0].numpy(), _cross_reference(image, L1, tau1))


@pytest.mark.parametrize("reference,sign", [("left", -1), ("right", 1)])
def test_cbca_matches_reference(reference, sign):
    rng = _rng(1)
    left, right = rng.standard_normal((2, 6, 8))
    vol = rng.random((4, 6, 8))
    arms = [
        cross_arms(torch.from_numpy(i)[None, None], max_arm_length=4, intensity_threshold=0.7)
        for i in (left, right)
    ]
    out = cross_based_cost_aggregation(torch.from_numpy(vol)[None], *arms, reference=reference)
    expected = _cbca_reference(vol, arms[0][0].numpy(), arms[1][0].numpy(), sign)
    np.testing.assert_allclose(out[0].numpy(), expected, atol=1e-12)


def _labels_reference(dl, dr, D):
    H, W = dl.shape
    out = np.zeros((H, W), np.int64)
    for y in range(H):
        for x in range(W):
            d = int(dl[y, x])
            if x - d < 0:
                out[y, x] = OCCLUSION
            elif abs(dl[y, x] - dr[y, x - d]) < 1.1:
                out[y, x] = MATCH
            else:
                out[y, x] = OCCLUSION
                for e in range(D):
                    if x - e >= 0 and abs(e - dr[y, x - e]) < 1.1:
                        out[y, x] = MISMATCH
                        break
    return out


def test_left_right_check_matches_reference():
    rng = _rng(2)
    D = 6
    dl = rng.integers(0, D, (5, 12)).astype(np.float32)
    dr = rng.integers(0, D, (5, 12)).astype(np.float32)
    labels = left_right_check(
        torch.from_numpy(dl)[None, None], torch.from_numpy(dr)[None, None], max_disparity=D
    )
    expected = _labels_reference(dl, dr, D)
    np.testing.assert_array_equal(labels[0, 0].numpy(), expected)
    assert set(np.unique(expected)) == {MATCH, OCCLUSION, MISMATCH}


def test_left_right_check_consistent_views_match():
    W, d = 10, 2
    left = torch.full((1, 1, 3, W), float(d))
    labels = left_right_check(left, left.clone(), max_disparity=4)
    assert (labels[..., d:] == MATCH).all() and (labels[..., :d] == OCCLUSION).all()


def _c_round(v):
    return int(math.copysign(math.floor(abs(v) + 0.5), v))


def _fills_reference(d0, labels):
    H, W = d0.shape
    occ = d0.copy()
    for y in range(H):
        for x in range(W):
            if labels[y, x] != OCCLUSION:
                continue
            dx = 0
            while x + dx >= 0 and labels[y, x + dx] != MATCH:
                dx -= 1
            if x + dx < 0:
                dx = 0
                while x + dx < W and labels[y, x + dx] != MATCH:
                    dx += 1
            if x + dx < W:
                occ[y, x] = d0[y, x + dx]
    out = occ.copy()
    for y in range(H):
        for x in range(W):
            if labels[y, x] != MISMATCH:
                continue
            values = []
            for dx, dy in MISMATCH_DIRECTIONS:
                xx, yy = float(x), float(y)
                xi, yi = _c_round(xx), _c_round(yy)
                while 0 <= yi < H and 0 <= xi < W and labels[yi, xi] == MISMATCH:
                    xx += dx
                    yy += dy
                    xi, yi = _c_round(xx), _c_round(yy)
                if 0 <= yi < H and 0 <= xi < W:
                    values.append(occ[yi, xi])
            if values:
                out[y, x] = sorted(values)[len(values) // 2]
    return occ, out


def test_fills_match_reference():
    rng = _rng(3)
    d0 = rng.integers(0, 20, (9, 13)).astype(np.float32)
    labels = rng.choice([MATCH, OCCLUSION, MISMATCH], size=(9, 13), p=[0.5, 0.25, 0.25])
    labels[4] = OCCLUSION  # a row without any match keeps its values
    occ_expected, expected = _fills_reference(d0, labels)
    d = torch.from_numpy(d0)[None, None]
    lab = torch.from_numpy(labels)[None, None]
    occ = fill_occlusions(d, lab)
    np.testing.assert_array_equal(occ[0, 0].numpy(), occ_expected)
    np.testing.assert_array_equal(fill_mismatches(occ, lab)[0, 0].numpy(), expected)


def test_subpixel_matches_rule():
    rng = _rng(4)
    D, H, W = 6, 3, 5
    cost = torch.from_numpy(rng.random((1, D, H, W)))
    d = torch.from_numpy(rng.integers(0, D, (1, 1, H, W))).double()
    out = subpixel_enhancement(d, cost)
    for y in range(H):
        for x in range(W):
            k = int(d[0, 0, y, x])
            expected = float(k)
            if 1 <= k < D - 1:
                cn, cz, cp = (float(cost[0, k + o, y, x]) for o in (-1, 0, 1))
                denom = 2 * (cp + cn - 2 * cz)
                if denom > 1e-5:
                    expected = k - min(1.0, max(-1.0, (cp - cn) / denom))
            assert out[0, 0, y, x].item() == pytest.approx(expected, abs=1e-12)


def test_subpixel_skips_unmatched_neighbours():
    cost = torch.tensor([3.0, 1.0, 2.0, 5.0]).view(1, 4, 1, 1)
    d = torch.ones(1, 1, 1, 1)
    mask = torch.tensor([False, True, True, True]).view(1, 4, 1, 1)
    assert subpixel_enhancement(d, cost, mask).item() == 1.0
    assert subpixel_enhancement(d, cost).item() != 1.0


def test_median_matches_reference():
    image = _rng(5).random((6, 7))
    out = median_filter(torch.from_numpy(image)[None, None], kernel_size=5)[0, 0].numpy()
    for y in range(6):
        for x in range(7):
            values = sorted(image[max(0, y - 2) : y + 3, max(0, x - 2) : x + 3].ravel())
            assert out[y, x] == values[len(values) // 2]


def test_thresholded_gaussian_matches_reference():
    image = _rng(6).random((6, 8)) * 4
    sigma, t = 0.9, 1.5
    out = thresholded_gaussian_filter(torch.from_numpy(image)[None, None], sigma=sigma, threshold=t)
    r = math.ceil(3 * sigma)
    for y in range(6):
        for x in range(8):
            total = weight = 0.0
            for yy in range(y - r, y + r + 1):
                for xx in range(x - r, x + r + 1):
                    if 0 <= yy < 6 and 0 <= xx < 8 and abs(image[yy, xx] - image[y, x]) < t:
                        w = math.exp(-((yy - y) ** 2 + (xx - x) ** 2) / (2 * sigma**2))
                        total += w * image[yy, xx]
                        weight += w
            assert out[0, 0, y, x].item() == pytest.approx(total / weight, rel=1e-6)


def test_presets_and_errors():
    assert set(PRESETS) == {"kitti2015-fast", "kitti2012-fast", "middlebury-fast"}
    kitti = get_preset("kitti2012-fast")
    assert (kitti.p1, kitti.p2, kitti.q1, kitti.q2, kitti.v, kitti.d_threshold) == (
        4, 55.72, 3, 2.5, 1.5, 0.02,
    )  # fmt: skip
    assert kitti.left_right_check and not get_preset("middlebury-fast").left_right_check
    with pytest.raises(InputError, match="kitti2012-fast"):
        get_preset("kitti")
    with pytest.raises(InputError, match="shape"):
        median_filter(torch.zeros(2, 3))
    with pytest.raises(InputError, match="labels"):
        fill_occlusions(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2, 3))


def _synthetic_pair(D=8, H=12, W=24, truth=3, seed=7):
    g = torch.Generator().manual_seed(seed)
    left = torch.randn(1, 1, H, W, generator=g)
    right = left.roll(-truth, dims=-1)
    x = torch.arange(W).view(1, 1, 1, W)
    d = torch.arange(D).view(1, D, 1, 1)
    cost_left = torch.stack([(left - right.roll(k, dims=-1)).abs()[:, 0] for k in range(D)], 1)
    cost_right = torch.stack([(right - left.roll(-k, dims=-1)).abs()[:, 0] for k in range(D)], 1)
    return cost_left, cost_right, x - d >= 0, x + d <= W - 1, left, right


@pytest.mark.parametrize("name", sorted(PRESETS))
@pytest.mark.parametrize("post", [True, False])
def test_chain_recovers_shift(name, post):
    cost_left, cost_right, mask_left, mask_right, left, right = _synthetic_pair()
    result = mccnn_stereo_method(
        cost_left, cost_right, mask_left, mask_right, left, right, preset=name, post=post
    )
    assert result.disparity.shape == (1, 1, 12, 24)
    interior = result.disparity[..., 8:-4]
    assert ((interior - 3).abs() < 0.5).float().mean() > 0.9
    assert (result.labels is not None) == (post and PRESETS[name].left_right_check)


def test_chain_with_cbca_runs():
    from dataclasses import replace

    cost_left, cost_right, mask_left, mask_right, left, right = _synthetic_pair()
    preset = replace(
        get_preset("kitti2012-fast"),
        cbca_iterations_before=1,
        cbca_max_arm_length=5,
        cbca_intensity_threshold=0.5,
    )
    result = mccnn_stereo_method(
        cost_left, cost_right, mask_left, mask_right, left, right, preset=preset
    )
    assert torch.isfinite(result.disparity).all()
