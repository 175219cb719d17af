"""SGM: agreement with the loop reference, autograd, input checks, invariants, libsgm."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crfstereo.errors import InputError
from crfstereo.sgm import (
    EIGHT_DIRECTIONS,
    ConstantPenalties,
    MCCNNPenalties,
    SemiGlobalMatching,
    semi_global_matching,
)
from crfstereo.sgm.reference import semi_global_matching_reference

CONSTANT = ConstantPenalties(p1=0.3, p2=1.1)
ADAPTIVE = MCCNNPenalties(p1=0.5, p2=2.0, q1=3, q2=2, v=1.5, d_threshold=0.08)


def _inputs(B=2, D=5, H=4, W=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    cost = torch.rand(B, D, H, W, generator=g, dtype=torch.float64)
    left = torch.randn(B, 1, H, W, generator=g, dtype=torch.float64) * 0.1
    right = torch.randn(B, 1, H, W, generator=g, dtype=torch.float64) * 0.1
    x = torch.arange(W).view(1, 1, 1, W)
    d = torch.arange(D).view(1, D, 1, 1)
    masks = {"left": x - d >= 0, "right": x + d <= W - 1}
    return cost, left, right, masks


@pytest.mark.parametrize("penalties", [CONSTANT, ADAPTIVE], ids=["constant", "mccnn"])
@pytest.mark.parametrize("directions", [4, 8])
@pytest.mark.parametrize("reference", ["left", "right"])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("engine", ["torch", "numba"])
def test_matches_loop_reference(penalties, directions, reference, masked, engine):
    cost, left, right, masks = _inputs()
    mask = masks[reference] if masked else None
    out = semi_global_matching(
        cost,
        penalties=penalties,
        match_mask=mask,
        left_grey=left,
        right_grey=right,
        directions=directions,
        reference=reference,
        engine=engine,
    )
    expected = semi_global_matching_reference(
        cost.numpy(),
        penalties=penalties,
        match_mask=None if mask is None else mask.numpy(),
        left_grey=left.numpy(),
        right_grey=right.numpy(),
        directions=directions,
        reference=reference,
    )
    valid = np.isfinite(expected)
    assert valid.sum() > 0
    np.testing.assert_allclose(out.numpy()[valid], expected[valid], rtol=0, atol=1e-9)
    assert torch.isfinite(out).all()
    if mask is not None:  # masked entries hold the input cost
        assert torch.equal(out[~mask.expand_as(out)], cost[~mask.expand_as(cost)])


def test_adaptive_penalties_use_images():
    cost, left, right, masks = _inputs()
    a = semi_global_matching(cost, penalties=ADAPTIVE, left_grey=left, right_grey=right)
    b = semi_global_matching(cost, penalties=ADAPTIVE, left_grey=left * 0, right_grey=right * 0)
    assert not torch.allclose(a, b)


def test_right_view_image_choice_matters():
    cost, left, right, masks = _inputs()
    kwargs = dict(left_grey=left, right_grey=right, reference="right", match_mask=masks["right"])
    original = semi_global_matching(cost, penalties=ADAPTIVE, **kwargs)
    consistent = MCCNNPenalties(**{**ADAPTIVE.__dict__, "right_view_images": "consistent"})
    other = semi_global_matching(cost, penalties=consistent, **kwargs)
    assert not torch.allclose(original, other)


@pytest.mark.parametrize("penalties", [CONSTANT, ADAPTIVE], ids=["constant", "mccnn"])
def test_gradcheck(penalties):
    cost, left, right, masks = _inputs(B=1, D=3, H=3, W=4, seed=1)
    cost.requires_grad_(True)

    def function(volume):
        return semi_global_matching(
            volume,
            penalties=penalties,
            match_mask=masks["left"],
            left_grey=left,
            right_grey=right,
            directions=8,
        )

    assert torch.autograd.gradcheck(function, (cost,), eps=1e-6, atol=1e-5)


def test_grad_and_no_grad_paths_agree():
    cost, left, right, masks = _inputs()
    with torch.no_grad():
        fast = semi_global_matching(cost, penalties=ADAPTIVE, left_grey=left, right_grey=right)
    tracked = semi_global_matching(
        cost.clone().requires_grad_(), penalties=ADAPTIVE, left_grey=left, right_grey=right
    )
    torch.testing.assert_close(fast, tracked.detach(), rtol=0, atol=1e-12)


def test_module_equals_function_and_batch_consistency():
    cost, left, right, masks = _inputs(B=3)
    module = SemiGlobalMatching(CONSTANT, directions=8)
    batched = module(cost, masks["left"])
    torch.testing.assert_close(
        batched,
        semi_global_matching(cost, penalties=CONSTANT, match_mask=masks["left"], directions=8),
    )
    for b in range(3):
        single = module(cost[b : b + 1], masks["left"])
        torch.testing.assert_close(single, batched[b : b + 1])


def test_constant_shift_keeps_argmin():
    cost, left, right, masks = _inputs(D=8, H=6, W=9)
    base = semi_global_matching(cost, penalties=CONSTANT, directions=8)
    shifted = semi_global_matching(cost + 3.0, penalties=CONSTANT, directions=8)
    assert torch.equal(base.argmin(1), shifted.argmin(1))


def test_recovers_smooth_disparity_from_noisy_cost():
    g = torch.Generator().manual_seed(3)
    D, H, W = 8, 12, 16
    truth = torch.full((H, W), 3)
    cost = (torch.arange(D).view(D, 1, 1) - truth).abs().double().unsqueeze(0) * 0.2
    noisy = cost + torch.rand(1, D, H, W, generator=g, dtype=torch.float64)
    wta_errors = (noisy.argmin(1) != truth).float().mean()
    out = semi_global_matching(noisy, penalties=ConstantPenalties(0.2, 1.0), directions=8)
    assert (out.argmin(1) != truth).float().mean() < wta_errors


def test_bad_inputs():
    cost, left, right, masks = _inputs()
    with pytest.raises(InputError, match="shape \\(B, D, H, W\\)"):
        semi_global_matching(cost[0], penalties=CONSTANT)
    with pytest.raises(InputError, match="bool match mask"):
        semi_global_matching(cost, penalties=CONSTANT, match_mask=masks["left"].float())
    with pytest.raises(InputError, match="directions 4 or 8"):
        semi_global_matching(cost, penalties=CONSTANT, directions=6)
    with pytest.raises(InputError, match="left_grey"):
        semi_global_matching(cost, penalties=ADAPTIVE)
    with pytest.raises(InputError, match="reference"):
        semi_global_matching(cost, penalties=CONSTANT, reference="up")
    with pytest.raises(InputError, match="ConstantPenalties or MCCNNPenalties"):
        semi_global_matching(cost, penalties=(1, 2))


def _float32_inputs(B, D, H, W, seed):
    g = torch.Generator().manual_seed(seed)
    cost = torch.randn(B, D, H, W, generator=g) * 3
    left = torch.randn(B, 1, H, W, generator=g) * 0.1
    right = torch.randn(1, 1, H, W, generator=g).expand(B, 1, H, W) * 0.1  # a broadcast image
    x = torch.arange(W).view(1, 1, 1, W)
    d = torch.arange(D).view(1, D, 1, 1)
    random_mask = torch.rand(B, D, H, W, generator=g) > 0.3
    masks = {"none": None, "left": x - d >= 0, "right": x + d <= W - 1, "random": random_mask}
    return cost, left, right, masks


@pytest.mark.parametrize("penalties", [CONSTANT, ADAPTIVE], ids=["constant", "mccnn"])
@pytest.mark.parametrize("directions", [4, 8])
@pytest.mark.parametrize("reference", ["left", "right"])
@pytest.mark.parametrize("mask_kind", ["none", "view", "random"])
@pytest.mark.parametrize("num_disparities", [1, 2, 9])
def test_numba_engine_equals_torch_scan(
    penalties, directions, reference, mask_kind, num_disparities
):
    cost, left, right, masks = _float32_inputs(2, num_disparities, 7, 11, seed=num_disparities)
    mask = masks[reference if mask_kind == "view" else mask_kind]
    kwargs = dict(
        penalties=penalties,
        match_mask=mask,
        left_grey=left,
        right_grey=right,
        directions=directions,
        reference=reference,
    )
    expected = semi_global_matching(cost, engine="torch", **kwargs)
    out = semi_global_matching(cost, engine="numba", **kwargs)
    assert out.shape == expected.shape and out.dtype == expected.dtype
    scale = expected.abs().max().clamp(min=1)
    assert (out - expected).abs().max() <= 1e-5 * scale
    if mask is not None:  # entries without a match hold the input cost in both engines
        unmatched = ~mask.expand_as(out)
        assert torch.equal(out[unmatched], cost[unmatched])


@pytest.mark.parametrize("penalties", [CONSTANT, ADAPTIVE], ids=["constant", "mccnn"])
@pytest.mark.parametrize("mask_kind", ["none", "view", "random"])
def test_numba_engine_reads_a_pixel_major_volume_in_place_with_the_same_result(
    penalties, mask_kind
):
    # MC-CNN's volumes are (B, D, H, W) views of (B, H, W, D) memory: the scan copies them
    # row by row (and restores unmatched entries from them) instead of transposing
    cost, left, right, masks = _float32_inputs(2, 9, 7, 11, seed=5)
    mask = masks["left" if mask_kind == "view" else mask_kind]
    pixel_major = cost.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    kwargs = dict(penalties=penalties, match_mask=mask, left_grey=left, right_grey=right)
    expected = semi_global_matching(cost, engine="numba", **kwargs)
    out = semi_global_matching(pixel_major, engine="numba", **kwargs)
    assert torch.equal(out, expected)
    reference = semi_global_matching(pixel_major, engine="torch", **kwargs)
    assert (out - reference).abs().max() <= 1e-5 * reference.abs().max().clamp(min=1)


def test_numba_engine_follows_the_consistent_right_view_rule():
    cost, left, right, masks = _float32_inputs(1, 6, 6, 10, seed=4)
    consistent = MCCNNPenalties(**{**ADAPTIVE.__dict__, "right_view_images": "consistent"})
    kwargs = dict(penalties=consistent, match_mask=masks["right"], left_grey=left, right_grey=right)
    expected = semi_global_matching(cost, reference="right", engine="torch", **kwargs)
    out = semi_global_matching(cost, reference="right", engine="numba", **kwargs)
    assert (out - expected).abs().max() <= 1e-5 * expected.abs().max()


def test_engine_choice_and_bad_engine():
    cost, left, right, masks = _float32_inputs(1, 4, 5, 6, seed=0)
    tracked = cost.clone().requires_grad_()
    # auto: the torch scan where gradients are needed (the numba scan has no backward)
    out = semi_global_matching(tracked, penalties=CONSTANT)
    out.sum().backward()
    assert tracked.grad is not None
    with pytest.raises(
        InputError,
        match="engine .numba. of semi_global_matching runs CPU tensors without gradients",
    ):
        semi_global_matching(tracked, penalties=CONSTANT, engine="numba")
    with pytest.raises(InputError, match="expected engine in"):
        semi_global_matching(cost, penalties=CONSTANT, engine="cuda")
    with pytest.raises(InputError, match="num_threads"):
        semi_global_matching(cost, penalties=CONSTANT, num_threads=0)


@pytest.mark.peer
@pytest.mark.parametrize("engine", ["torch", "numba"])
def test_agrees_with_libsgm(engine):
    c_libsgm = pytest.importorskip("c_libsgm")
    g = torch.Generator().manual_seed(0)
    D, H, W = 12, 20, 30
    cost = torch.rand(1, D, H, W, generator=g) * 4
    mask = (torch.arange(W).view(1, 1, 1, W) - torch.arange(D).view(1, D, 1, 1)) >= 0
    ours = semi_global_matching(
        cost, penalties=CONSTANT, match_mask=mask, directions=8, engine=engine
    )
    # libsgm propagates NaN into valid entries, so masked entries get a large finite cost there.
    volume = torch.where(mask, cost, torch.full_like(cost, 1e6))[0].permute(1, 2, 0).numpy()
    p1 = np.full((H, W, 8), CONSTANT.p1, np.float32)
    p2 = np.full((H, W, 8), CONSTANT.p2, np.float32)
    theirs = c_libsgm.sgm_api(
        np.ascontiguousarray(volume), p1, p2, np.array(EIGHT_DIRECTIONS, np.int32), np.nan,
        np.ones((H, W), np.float32), False, False, False,
    )["cv"]  # fmt: skip
    theirs = torch.from_numpy(theirs).permute(2, 0, 1).unsqueeze(0)
    valid = mask.expand_as(ours)
    assert (ours - theirs)[valid].abs().max() < 1e-4
    ours_wta = torch.where(valid, ours, torch.inf).argmin(1)
    theirs_wta = torch.where(valid, theirs, torch.inf).argmin(1)
    assert (ours_wta == theirs_wta).float().mean() > 0.999
