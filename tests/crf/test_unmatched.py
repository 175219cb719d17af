"""The labels whose match leaves the other image: ``fill_unmatched`` and ``unmatched="mean"``."""

from dataclasses import replace

import pytest
import torch

from crfstereo.cost import match_mask
from crfstereo.crf import MeanFieldConfig, MeanFieldCRF, fill_unmatched
from crfstereo.errors import InputError


def _reference_fill(volume, mask):
    """One pixel at a time: unmatched entries get the mean of the pixel's matched ones."""
    B, D, H, W = volume.shape
    mask = mask.expand(B, D, H, W)
    out = volume.clone()
    for b in range(B):
        for y in range(H):
            for x in range(W):
                matched = mask[b, :, y, x]
                if matched.any():
                    out[b, ~matched, y, x] = volume[b, matched, y, x].mean()
    return out


def test_fill_unmatched_matches_the_per_pixel_reference():
    volume = torch.randn(
        2, 6, 3, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    mask = match_mask(6, 9)
    filled = fill_unmatched(volume, mask)
    torch.testing.assert_close(filled, _reference_fill(volume, mask))
    assert torch.equal(filled[mask.expand_as(volume)], volume[mask.expand_as(volume)])
    # column 0 has label 0 only: every other label takes its value
    torch.testing.assert_close(filled[:, :, :, 0], volume[:, :1, :, 0].expand(-1, 6, -1))
    # a right-referenced mask (x + d <= W - 1) and a full (B, D, H, W) mask work alike
    right = match_mask(6, 9, reference="right")
    torch.testing.assert_close(fill_unmatched(volume, right), _reference_fill(volume, right))
    full = torch.rand(2, 6, 3, 9, generator=torch.Generator().manual_seed(1)) > 0.5
    torch.testing.assert_close(fill_unmatched(volume, full), _reference_fill(volume, full))


def test_fill_unmatched_passes_gradients_to_the_matched_entries():
    volume = torch.randn(1, 4, 2, 5, dtype=torch.float64, requires_grad=True)
    mask = match_mask(4, 5)
    assert torch.autograd.gradcheck(lambda v: fill_unmatched(v, mask), (volume,))
    fill_unmatched(volume, mask).sum().backward()
    # column 0: its one matched label stands for all four
    assert torch.equal(volume.grad[0, 0, :, 0], torch.full((2,), 4.0, dtype=torch.float64))
    assert torch.equal(volume.grad[0, 1:, :, 0], torch.zeros(3, 2, dtype=torch.float64))


def test_fill_unmatched_rejects_bad_shapes():
    with pytest.raises(InputError, match=r"\(B, D, H, W\)"):
        fill_unmatched(torch.zeros(4, 2, 5), match_mask(4, 5)[0])
    with pytest.raises(InputError, match="broadcastable"):
        fill_unmatched(torch.zeros(1, 4, 2, 5), match_mask(4, 6))


def test_config_checks_unmatched():
    with pytest.raises(InputError, match="unmatched"):
        MeanFieldConfig(unmatched="zero")
    assert MeanFieldConfig().unmatched == "mask"  # the paper's, and old files' default


def test_mean_mode_is_the_unmasked_crf_on_the_filled_volume():
    D, H, W = 6, 5, 8
    generator = torch.Generator().manual_seed(2)
    similarity = torch.randn(1, D, H, W, generator=generator)
    image = torch.rand(1, 3, H, W, generator=generator)
    mask = match_mask(D, W)
    masked = MeanFieldCRF(MeanFieldConfig(num_iterations=3), num_labels=D)
    mean = MeanFieldCRF(replace(masked.config, unmatched="mean"), num_labels=D)
    mean.load_state_dict(masked.state_dict())
    with torch.no_grad():
        result = mean(similarity, image, mask)
        expected = masked(fill_unmatched(similarity, mask), image, None)
        paper = masked(similarity, image, mask)
    torch.testing.assert_close(result.logits, expected.logits)
    # every label keeps some probability; the masked CRF gives the unmatched ones none
    assert (result.q[~mask.expand_as(result.q)] > 0).all()
    assert (paper.q[~mask.expand_as(paper.q)] == 0).all()
    assert masked.label_mask(mask) is mask
    assert mean.label_mask(mask).all() and mean.label_mask(mask).shape == mask.shape
    assert mean.label_mask(None) is None
    # the training path (autograd) gives the same logits
    trained = mean(similarity.requires_grad_(), image, mask)
    torch.testing.assert_close(trained.logits.detach(), result.logits, rtol=1e-4, atol=1e-4)
    trained.logits.sum().backward()
    assert torch.isfinite(similarity.grad).all() and similarity.grad.abs().sum() > 0
