"""Fidelity to the original MC-CNN program on ../shared/data/mccnn-reference (KITTI 2012 000000).

The original scores 2.85 % > 3 px after SGM and 0.72 % after the whole post-processing.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

MAX_DISPARITY = 70


def _png(path):
    from PIL import Image

    return np.asarray(Image.open(path)).astype(np.float64)


def _network(shared_data):
    from crfstereo.cost import weights

    if "mccnn-fast-kitti2012" in weights.list_weights():
        return weights.load_mccnn("mccnn-fast-kitti2012")
    network, _ = weights.read_torch7_mccnn(
        shared_data / "weights/mccnn-original/net_kitti_fast_-a_train_all.t7"
    )
    return network


def _reference_run(shared_data, engine):
    from crfstereo.cost.cost_volume import MCCNNCost
    from crfstereo.cost.mccnn import normalize_grey
    from crfstereo.postprocess import mccnn_stereo_method

    root = shared_data / "mccnn-reference"
    left, right = (
        torch.from_numpy(_png(root / f"input/kitti{side}.png")).float()[None, None]
        for side in ("L", "R")
    )
    network = _network(shared_data).eval()
    with torch.inference_mode():
        volumes = MCCNNCost(network, border_fix=True).both(left, right, MAX_DISPARITY)
        return mccnn_stereo_method(
            volumes.left.cost,
            volumes.right.cost,
            volumes.left.match_mask,
            volumes.right.match_mask,
            normalize_grey(left),
            normalize_grey(right),
            preset="kitti2012-fast",
            engine=engine,
        )


@pytest.mark.shared_data
@pytest.mark.slow
def test_reproduces_reference_outputs(shared_data):
    # the default engine (numba); the torch stages equal it on this pair (the test below)
    root = shared_data / "mccnn-reference"
    result = _reference_run(shared_data, "auto")
    after_sgm = _png(root / "output/left.png") * MAX_DISPARITY / 255 - 1
    final = _png(root / "output/disp.png") * MAX_DISPARITY / 255
    ours_sgm = result.wta_left[0, 0].numpy()
    ours_final = result.disparity[0, 0].numpy()
    assert (np.abs(ours_sgm - after_sgm) <= 1).mean() >= 0.9999
    assert (np.abs(ours_final - final) <= 1).mean() >= 0.999
    truth = _png(shared_data / "kitti2012/training/disp_occ/000000_10.png") / 256
    valid = truth > 0
    bad3_sgm = 100 * (np.abs(ours_sgm - truth)[valid] > 3).mean()
    bad3_final = 100 * (np.abs(ours_final - truth)[valid] > 3).mean()
    assert abs(bad3_sgm - 2.85) < 0.1
    assert bad3_final < 0.85


@pytest.mark.shared_data
@pytest.mark.slow
def test_numba_kernels_equal_torch_stages_on_the_reference_pair(shared_data):
    compiled, reference = _reference_run(shared_data, "numba"), _reference_run(shared_data, "torch")
    for name in ("wta_left", "wta_right", "labels", "filled", "subpixel", "median"):
        assert torch.equal(getattr(compiled, name), getattr(reference, name)), name
    torch.testing.assert_close(compiled.cost_left, reference.cost_left, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(compiled.disparity, reference.disparity, rtol=1e-6, atol=1e-5)
