import pytest
import torch

from crfstereo.errors import InputError
from crfstereo.postprocess.subpixel import subpixel_enhancement
from crfstereo.readout import argmax_disparity, winner_take_all


def test_winner_take_all_matches_python_loop():
    generator = torch.Generator().manual_seed(0)
    cost = torch.rand(2, 6, 3, 4, generator=generator)
    result = winner_take_all(cost)
    for b in range(2):
        for y in range(3):
            for x in range(4):
                values = cost[b, :, y, x].tolist()
                assert result[b, 0, y, x] == values.index(min(values))


def test_winner_take_all_never_picks_an_entry_without_match():
    cost = torch.ones(1, 5, 2, 6)
    cost[:, 4] = -10.0  # the best cost, but only valid where x >= 4
    columns = torch.arange(6).view(1, 1, 1, 6)
    mask = columns >= torch.arange(5).view(1, 5, 1, 1)
    result = winner_take_all(cost, mask)
    assert (result[..., 4:] == 4).all()
    assert (result[..., :4] != 4).all()


def test_argmax_is_winner_take_all_of_negated_score():
    score = torch.randn(1, 7, 5, 5)
    assert torch.equal(argmax_disparity(score), winner_take_all(-score))


def test_subpixel_after_winner_take_all_recovers_the_minimum_of_a_parabola():
    labels = torch.arange(10, dtype=torch.float64).view(1, 10, 1, 1)
    cost = (labels - 3.3) ** 2
    refined = subpixel_enhancement(winner_take_all(cost), cost)
    assert refined.item() == pytest.approx(3.3, abs=1e-12)


def test_subpixel_after_winner_take_all_keeps_border_labels_and_flat_costs():
    cost = torch.zeros(1, 5, 1, 3)
    cost[0, :, 0, 0] = torch.tensor([0.0, 1, 2, 3, 4])  # minimum at label 0: no neighbour below
    cost[0, :, 0, 1] = torch.tensor([4.0, 3, 2, 1, 0])  # minimum at the last label
    refined = subpixel_enhancement(winner_take_all(cost), cost)
    assert refined[0, 0, 0, 0] == 0 and refined[0, 0, 0, 1] == 4 and refined[0, 0, 0, 2] == 0


def test_readout_rejects_bad_shapes():
    with pytest.raises(InputError, match=r"\(B, D, H, W\)"):
        winner_take_all(torch.rand(5, 4, 4))
    with pytest.raises(InputError, match="bool match_mask"):
        winner_take_all(torch.rand(1, 5, 4, 4), torch.ones(1, 5, 1, 4))
