"""Cost-volume layer against a naive loop, masks, chunking, gradients, border fix, module."""

from __future__ import annotations

import pytest
import torch

from crfstereo.cost.cost_volume import (
    MCCNNCost,
    apply_border_fix,
    cost_volume,
    match_mask,
    stereo_cost_volumes,
)
from crfstereo.cost.mccnn import MCCNNConfig, MCCNNFast
from crfstereo.errors import InputError


def naive_volume(left, right, max_disparity, reference):
    """Slow, obviously correct reference: one dot product per (d, x)."""
    B, C, H, W = left.shape
    volume = torch.zeros(B, max_disparity, H, W, dtype=left.dtype)
    mask = torch.zeros(1, max_disparity, 1, W, dtype=torch.bool)
    for d in range(max_disparity):
        for x in range(W):
            if reference == "left" and x - d >= 0:
                volume[:, d, :, x] = (left[:, :, :, x] * right[:, :, :, x - d]).sum(1)
                mask[0, d, 0, x] = True
            if reference == "right" and x + d <= W - 1:
                volume[:, d, :, x] = (right[:, :, :, x] * left[:, :, :, x + d]).sum(1)
                mask[0, d, 0, x] = True
    return volume, mask


@pytest.fixture
def features():
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(2, 5, 4, 19, generator=generator, dtype=torch.float64)
    right = torch.randn(2, 5, 4, 19, generator=generator, dtype=torch.float64)
    return left, right


@pytest.mark.parametrize("reference", ["left", "right"])
@pytest.mark.parametrize("chunk_size", [None, 1, 3])
@pytest.mark.parametrize("block_width", [1, 4, 128])
def test_matches_naive_loop(features, reference, chunk_size, block_width):
    left, right = features
    similarity, mask = cost_volume(
        left, right, 7, reference=reference, chunk_size=chunk_size, block_width=block_width
    )
    expected, expected_mask = naive_volume(left, right, 7, reference)
    assert similarity.shape == (2, 7, 4, 19)
    assert torch.allclose(similarity, expected)
    assert torch.equal(mask, expected_mask)


def test_mask_and_finite_entries(features):
    left, right = features
    similarity, mask = cost_volume(left, right, 25)  # D > W: many labels without a match
    assert mask.dtype == torch.bool and mask.shape == (1, 25, 1, 19)
    assert torch.isfinite(similarity).all()
    assert torch.equal(match_mask(25, 19), mask)
    assert not mask[0, 3, 0, 2] and mask[0, 2, 0, 2]
    assert (similarity.masked_select(~mask.expand_as(similarity)) == 0).all()


def test_chunked_equals_unchunked_float32():
    torch.manual_seed(1)
    left, right = torch.randn(1, 16, 11, 40), torch.randn(1, 16, 11, 40)
    full, _ = cost_volume(left, right, 12, chunk_size=100)
    chunked, _ = cost_volume(left, right, 12, chunk_size=2)
    assert torch.allclose(full, chunked, atol=1e-5)


@pytest.mark.parametrize("reference", ["left", "right"])
def test_gradcheck_both_descriptor_maps(reference):
    torch.manual_seed(2)
    left = torch.randn(1, 3, 3, 7, dtype=torch.float64, requires_grad=True)
    right = torch.randn(1, 3, 3, 7, dtype=torch.float64, requires_grad=True)

    def function(a, b):
        return cost_volume(a, b, 4, reference=reference, chunk_size=2, block_width=3)[0]

    assert torch.autograd.gradcheck(function, (left, right))


def test_batch_consistency(features):
    left, right = features
    batched, _ = cost_volume(left, right, 5)
    single, _ = cost_volume(left[1:], right[1:], 5)
    assert torch.allclose(batched[1:], single)


def test_border_fix_left_and_right():
    volume = torch.arange(2 * 3 * 1 * 10, dtype=torch.float32).view(2, 3, 1, 10)
    fixed = apply_border_fix(volume, reference="left", num_columns=4)
    assert torch.equal(fixed[..., :6], volume[..., :6])
    assert torch.equal(fixed[..., 6:], volume[..., 5:6].expand(2, 3, 1, 4))
    fixed = apply_border_fix(volume, reference="right", num_columns=4)
    assert torch.equal(fixed[..., 4:], volume[..., 4:])
    assert torch.equal(fixed[..., :4], volume[..., 4:5].expand(2, 3, 1, 4))
    assert torch.equal(apply_border_fix(volume, num_columns=0), volume)
    with pytest.raises(InputError, match="num_columns"):
        apply_border_fix(volume, num_columns=10)


def test_module_equals_function_and_cost_is_negative_similarity():
    torch.manual_seed(3)
    network = MCCNNFast(MCCNNConfig(num_layers=2, num_features=8))
    left, right = torch.rand(1, 3, 9, 30), torch.rand(1, 3, 9, 30)
    module = MCCNNCost(network)
    for reference in ("left", "right"):
        result = module(left, right, 6, reference=reference)
        similarity, mask = cost_volume(network(left), network(right), 6, reference=reference)
        similarity = apply_border_fix(similarity, reference=reference, num_columns=2)
        assert torch.allclose(result.similarity, similarity)
        assert torch.equal(result.cost, -result.similarity)
        assert torch.equal(result.match_mask, mask)
        assert result.reference == reference
    both = stereo_cost_volumes(network, left, right, 6)
    assert torch.allclose(both.left.cost, module(left, right, 6).cost)
    assert torch.allclose(both.right.cost, module(left, right, 6, reference="right").cost)
    assert torch.allclose(module.both(left, right, 6).right.cost, both.right.cost)
    raw = MCCNNCost(network, border_fix=False)(left, right, 6)
    assert torch.allclose(raw.similarity, cost_volume(network(left), network(right), 6)[0])


def test_recovers_known_shift_of_random_texture():
    torch.manual_seed(4)
    texture = torch.randn(1, 8, 6, 60)
    shift = 5
    left = texture[..., :-shift]  # left (x) == texture (x) == right (x - shift)
    right = texture[..., shift:]
    left = left / left.norm(dim=1, keepdim=True)
    right = right / right.norm(dim=1, keepdim=True)
    similarity, mask = cost_volume(left, right, 10)
    disparity = similarity.masked_fill(~mask, float("-inf")).argmax(1)
    assert (disparity[..., shift:] == shift).all()


def test_bad_inputs(features):
    left, right = features
    with pytest.raises(InputError, match="same shape"):
        cost_volume(left, right[..., :-1], 4)
    with pytest.raises(InputError, match="positive integer"):
        cost_volume(left, right, 0)
    with pytest.raises(InputError, match="reference 'left' or 'right'"):
        cost_volume(left, right, 4, reference="center")
    with pytest.raises(InputError, match=r"\(B, C, H, W\)"):
        cost_volume(left[0], right[0], 4)
    with pytest.raises(InputError, match="chunk_size"):
        cost_volume(left, right, 4, chunk_size=0)
    with pytest.raises(InputError, match="border_fix=False"):
        MCCNNCost(torch.nn.Identity())(left.float(), right.float(), 4)


@pytest.mark.parametrize("max_disparity", [1, 6, 30])
@pytest.mark.parametrize("border_fix", [True, False])
def test_both_costs_numba_equals_torch(max_disparity, border_fix):
    from crfstereo.cost import MCCNNCost
    from crfstereo.cost.mccnn import MCCNNFast

    torch.manual_seed(0)
    cost = MCCNNCost(MCCNNFast().eval(), border_fix=border_fix)
    left, right = torch.rand(2, 3, 13, 31), torch.rand(2, 3, 13, 31)
    with torch.inference_mode():
        expected = cost.both_costs(left, right, max_disparity, engine="torch")
        out = cost.both_costs(left, right, max_disparity, engine="numba")
        both = cost.both(left, right, max_disparity)
    torch.testing.assert_close(expected[0], both.left.cost)  # the torch engine is both()
    for ours, theirs in zip(out[:2], expected[:2], strict=True):
        # one dot product over 64 channels, summed in another order: float32 rounding
        torch.testing.assert_close(ours, theirs, rtol=0, atol=2e-6)
        # (B, D, H, W) views of pixel-major memory, as the CRF and SGM read them
        assert ours.shape == theirs.shape and ours.permute(0, 2, 3, 1).is_contiguous()
    for ours, theirs in zip(out[2:], expected[2:], strict=True):
        assert torch.equal(ours, theirs)


def test_both_costs_engine_follows_gradients():
    from crfstereo.cost import MCCNNCost
    from crfstereo.cost.mccnn import MCCNNFast

    cost = MCCNNCost(MCCNNFast())
    left, right = torch.rand(1, 3, 12, 20), torch.rand(1, 3, 12, 20)
    with pytest.raises(InputError, match="engine 'numba' of MCCNNCost runs CPU tensors"):
        cost.both_costs(left, right, 4, engine="numba")  # the network's weights need gradients
    cost_left, *_ = cost.both_costs(left, right, 4)  # auto: the differentiable torch path
    assert cost_left.requires_grad
