import pytest
import torch

from crfstereo.errors import InputError
from crfstereo.postprocess.subpixel import subpixel_enhancement
from crfstereo.readout import (
    argmax_disparity,
    local_expectation,
    refine_subpixel,
    window_argmin,
    winner_take_all,
)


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


def test_local_expectation_is_the_mean_of_the_window_labels():
    q = torch.tensor([0.05, 0.1, 0.5, 0.3, 0.05]).view(1, 5, 1, 1)
    d = torch.full((1, 1, 1, 1), 2.0)
    expected = (1 * 0.1 + 2 * 0.5 + 3 * 0.3) / 0.9
    assert local_expectation(d, q, radius=1).item() == pytest.approx(expected)
    assert local_expectation(d, q, radius=0).item() == 2.0
    full = sum(label * value for label, value in enumerate(q.flatten().tolist()))
    assert local_expectation(d, q, radius=4).item() == pytest.approx(full)


def test_local_expectation_skips_labels_without_match_and_outside_the_range():
    q = torch.tensor([0.4, 0.6, 0.0]).view(1, 3, 1, 1)
    d = torch.zeros(1, 1, 1, 1)
    assert local_expectation(d, q, radius=1).item() == pytest.approx(0.6)  # label -1 ignored
    mask = torch.tensor([True, False, True]).view(1, 3, 1, 1)
    assert local_expectation(d, q, mask, radius=1).item() == 0.0
    empty = torch.zeros(1, 3, 1, 1)
    assert local_expectation(torch.ones(1, 1, 1, 1), empty).item() == 1.0  # no mass: keeps d


def test_local_expectation_recovers_the_centre_of_a_sampled_gaussian():
    labels = torch.arange(40, dtype=torch.float64).view(1, 40, 1, 1)
    centre = torch.tensor([7.3, 12.5, 20.9], dtype=torch.float64).view(1, 1, 1, 3)
    q = torch.softmax(-((labels - centre) ** 2) / (2 * 1.2**2), dim=1)
    refined = local_expectation(argmax_disparity(q), q, radius=4)
    assert torch.allclose(refined, centre, atol=0.02)
    # The parabola on -log Q of a Gaussian is exact (log Q is a parabola in the label).
    parabola = refine_subpixel(argmax_disparity(q), "parabola", cost=-q.log())
    assert torch.allclose(parabola, centre, atol=1e-9)


def test_refine_subpixel_names_what_a_method_needs():
    cost = torch.rand(1, 6, 2, 3)
    d = winner_take_all(cost)
    with pytest.raises(InputError, match="valid methods: parabola, cost-parabola"):
        refine_subpixel(d, "spline", cost=cost)
    with pytest.raises(InputError, match="needs data_cost"):
        refine_subpixel(d, "cost-parabola", cost=cost)
    with pytest.raises(InputError, match="needs marginals"):
        refine_subpixel(d, "expectation", cost=cost)
    with pytest.raises(InputError, match="radius >= 0"):
        local_expectation(d, cost, radius=-1)
    assert torch.equal(refine_subpixel(d, "none", cost=cost), d)
    data = torch.rand(1, 6, 2, 3)
    assert torch.equal(
        refine_subpixel(d, "cost-parabola", cost=cost, data_cost=data),
        subpixel_enhancement(d, data),
    )


# Mean |error| (px) of each read-out alone on a synthetic pair of slanted planes (trained CRF,
# 64 x 128, 32 labels, seed 7), over the non-occluded pixels whose integer label is within 1 px
# of the truth. Measured: integer 0.307, parabola on -log Q 0.274, parabola on -Q 0.292,
# expectation (k = 1) 0.281, cost parabola 0.126, SGM window 0.103 (docs/crf.md "Sub-pixel
# read-outs").
SYNTHETIC_BOUNDS = {
    "none": 0.34,
    "parabola": 0.31,
    "q-parabola": 0.33,
    "expectation": 0.31,
    "cost-parabola": 0.16,
    "sgm-window": 0.15,
}


def test_subpixel_readouts_of_the_crf_on_slanted_planes():
    from crfstereo.data.synthetic import make_synthetic_pair
    from crfstereo.pipeline import build_pipeline
    from crfstereo.stages import sgm_data_cost

    pair = make_synthetic_pair(
        height=64, width=128, max_disparity=32, num_objects=2, seed=7, slant_probability=1.0
    )
    left = torch.from_numpy(pair.left).permute(2, 0, 1)[None]
    right = torch.from_numpy(pair.right).permute(2, 0, 1)[None]
    pipeline = build_pipeline("crf", post=False, subpixel="expectation")
    with torch.inference_mode():
        volume = pipeline.cost_volume(left, right, 32)
    truth = torch.from_numpy(pair.disparity)
    aggregated = sgm_data_cost(volume, left, right, "kitti2015-fast")
    integer = winner_take_all(volume.cost, volume.match_mask)
    selected = torch.from_numpy(pair.nonoccluded_mask) & ((integer[0, 0] - truth).abs() < 1)
    assert selected.float().mean() > 0.8
    errors = {}
    for method, bound in SYNTHETIC_BOUNDS.items():
        refined = refine_subpixel(
            integer,
            method,
            cost=volume.cost,
            match_mask=volume.match_mask,
            data_cost=volume.data_cost,
            marginals=volume.marginals,
            aggregated_cost=aggregated,
        )
        errors[method] = (refined[0, 0] - truth)[selected].abs().mean().item()
        assert errors[method] < bound, (method, errors)
    # The matching cost carries the sub-pixel information the CRF's peaked Q has lost.
    assert errors["cost-parabola"] < 0.5 * errors["none"]
    with torch.inference_mode():
        expectation = pipeline(left, right, 32)
    assert torch.equal(
        expectation,
        refine_subpixel(
            integer,
            "expectation",
            cost=volume.cost,
            match_mask=volume.match_mask,
            marginals=volume.marginals,
        ),
    )


def test_window_argmin_picks_the_lowest_cost_near_the_label():
    cost = torch.tensor([0.0, 5.0, 3.0, 4.0, 2.0, 1.0]).view(1, 6, 1, 1)
    d = torch.full((1, 1, 1, 1), 3.0)
    assert window_argmin(d, cost, radius=0).item() == 3
    assert window_argmin(d, cost, radius=1).item() == 4  # 0 and 5 lie outside the window
    assert window_argmin(d, cost, radius=2).item() == 5
    mask = torch.tensor([True, True, True, True, False, True]).view(1, 6, 1, 1)
    assert window_argmin(d, cost, mask, radius=1).item() == 2
    lonely = torch.zeros(1, 6, 1, 1, dtype=torch.bool)
    assert window_argmin(d, cost, lonely, radius=1).item() == 3  # no match in the window


def test_sgm_window_refines_on_the_aggregated_cost():
    labels = torch.arange(12, dtype=torch.float64).view(1, 12, 1, 1)
    aggregated = (labels - 6.3) ** 2
    d = torch.full((1, 1, 1, 1), 5.0)  # the CRF's label, one off
    cost = torch.rand(1, 12, 1, 1, dtype=torch.float64)
    refined = refine_subpixel(d, "sgm-window", cost=cost, aggregated_cost=aggregated)
    assert refined.item() == pytest.approx(6.3)
    with pytest.raises(InputError, match="needs aggregated_cost"):
        refine_subpixel(d, "sgm-window", cost=cost)
