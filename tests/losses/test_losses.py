import math

import pytest
import torch
import torch.nn.functional as F

from crfstereo.errors import InputError
from crfstereo.losses import (
    DisparityDistributionLoss,
    cross_entropy_loss,
    disparity_distribution_loss,
    disparity_distribution_loss_from_logits,
    entropy_penalty,
    piecewise_linear_loss,
    tolerance_loss,
)


def _inputs(seed: int = 0, labels: int = 6):
    generator = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, labels, 3, 4, generator=generator, dtype=torch.float64)
    disparity = torch.rand(2, 1, 3, 4, generator=generator, dtype=torch.float64) * (labels - 1)
    valid = torch.rand(2, 1, 3, 4, generator=generator) > 0.3
    return logits, disparity, valid


def test_cross_entropy_by_hand():
    logits, disparity, valid = _inputs()
    log_q = F.log_softmax(logits, 1)
    expected = []
    for b, _, y, x in valid.nonzero().tolist():
        expected.append(-log_q[b, round(disparity[b, 0, y, x].item()), y, x].item())
    assert cross_entropy_loss(log_q, disparity, valid).item() == pytest.approx(
        sum(expected) / len(expected)
    )


def test_piecewise_linear_by_hand():
    log_q = F.log_softmax(torch.zeros(1, 4, 1, 1, dtype=torch.float64), 1)
    log_q = log_q.clone()
    log_q[0, :, 0, 0] = torch.log(torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64))
    disparity = torch.full((1, 1, 1, 1), 1.25, dtype=torch.float64)
    valid = torch.ones(1, 1, 1, 1, dtype=torch.bool)
    expected = -(0.75 * math.log(0.2) + 0.25 * math.log(0.3))
    assert piecewise_linear_loss(log_q, disparity, valid).item() == pytest.approx(expected)


def test_entropy_of_uniform_is_log_labels():
    log_q = F.log_softmax(torch.zeros(1, 8, 2, 2), 1)
    valid = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    assert entropy_penalty(log_q, valid).item() == pytest.approx(math.log(8), rel=1e-6)


def test_tolerance_loss_by_hand_and_its_limits():
    q = torch.tensor([0.05, 0.1, 0.2, 0.3, 0.15, 0.1, 0.06, 0.04], dtype=torch.float64)
    log_q = torch.log(q).view(1, 8, 1, 1)
    disparity = torch.full((1, 1, 1, 1), 3.4, dtype=torch.float64)
    valid = torch.ones(1, 1, 1, 1, dtype=torch.bool)
    # |l - 3.4| <= 2: labels 2, 3, 4, 5
    expected = -math.log(0.2 + 0.3 + 0.15 + 0.1)
    assert tolerance_loss(log_q, disparity, valid, tolerance=2).item() == pytest.approx(expected)
    # tolerance 0 on integer ground truth is the CE loss; a tolerance covering every label is 0
    logits, truth, mask = _inputs(3)
    log_p = F.log_softmax(logits, 1)
    integer = truth.round()
    assert tolerance_loss(log_p, integer, mask, tolerance=0).item() == pytest.approx(
        cross_entropy_loss(log_p, integer, mask).item()
    )
    # tolerance 0 on fractional ground truth still keeps the nearest bin
    assert tolerance_loss(log_p, truth, mask, tolerance=0).item() == pytest.approx(
        cross_entropy_loss(log_p, truth, mask).item()
    )
    assert tolerance_loss(log_p, truth, mask, tolerance=10).item() == pytest.approx(0, abs=1e-12)
    with pytest.raises(InputError, match="tolerance"):
        tolerance_loss(log_p, truth, mask, tolerance=-1)


@pytest.mark.parametrize("kind", ["ce", "pl", "tolerance"])
def test_masked_pixels_get_exactly_zero_gradient(kind):
    logits, disparity, valid = _inputs(1)
    disparity[0, 0, 0, 0] = 100.0  # outside the label range: excluded as well
    logits.requires_grad_(True)
    loss = disparity_distribution_loss(
        F.log_softmax(logits, 1), disparity, valid, kind=kind, entropy_weight=0.1
    )
    loss.backward()
    excluded = ~valid | (disparity > 5)
    gradient_norm = logits.grad.abs().sum(dim=1, keepdim=True)
    assert (gradient_norm[excluded] == 0).all()
    assert (gradient_norm[~excluded] > 0).all()


def test_no_supervised_pixel_gives_zero_loss_and_finite_gradients():
    logits, disparity, _ = _inputs()
    logits.requires_grad_(True)
    valid = torch.zeros(2, 1, 3, 4, dtype=torch.bool)
    loss = DisparityDistributionLoss()(logits, disparity, valid)
    loss.backward()
    assert loss.item() == 0 and torch.equal(logits.grad, torch.zeros_like(logits))


def test_loss_gradcheck():
    logits, disparity, valid = _inputs(2)
    logits.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda value: DisparityDistributionLoss(kind="pl")(value, disparity, valid), (logits,)
    )


def test_module_equals_function():
    logits, disparity, valid = _inputs(3)
    expected = disparity_distribution_loss(F.log_softmax(logits, 1), disparity, valid, kind="ce")
    got = DisparityDistributionLoss(kind="ce")(logits, disparity, valid)  # the fused path
    assert float(got) == pytest.approx(float(expected), rel=1e-12)


def test_bad_input():
    logits, disparity, valid = _inputs()
    with pytest.raises(InputError, match="unknown loss kind"):
        disparity_distribution_loss(logits, disparity, valid, kind="mse")
    with pytest.raises(InputError, match="shape"):
        cross_entropy_loss(logits, disparity[..., :2], valid)
    with pytest.raises(InputError, match="bool valid_mask"):
        cross_entropy_loss(logits, disparity, valid.float())


def test_pixels_whose_ground_truth_has_no_match_are_left_out():
    """At the left edge of a crop the ground-truth match can lie outside the image; such a
    pixel has a -1e9 logit at its label and must not enter the loss."""
    labels, width = 6, 5
    logits = torch.zeros(1, labels, 1, width)
    columns = torch.arange(width).view(1, 1, 1, width)
    match_mask = columns >= torch.arange(labels).view(1, labels, 1, 1)
    logits = logits.masked_fill(~match_mask, -1e9)
    disparity = torch.full((1, 1, 1, width), 3.5)
    valid = torch.ones(1, 1, 1, width, dtype=torch.bool)
    log_q = F.log_softmax(logits, 1)
    loss = disparity_distribution_loss(log_q, disparity, valid, match_mask=match_mask)
    # Only x = 4 has both bins (3 and 4) matchable; there Q is uniform over 5 labels.
    assert loss.item() == pytest.approx(math.log(5) + 0.1 * math.log(5), rel=1e-5)
    assert disparity_distribution_loss(log_q, disparity, valid).item() > 1e8


@pytest.mark.parametrize("kind", ["ce", "pl", "tolerance"])
def test_losses_equal_a_row_by_row_reference(kind):
    logits, disparity, valid = _inputs(seed=3, labels=7)
    log_q = torch.log_softmax(logits, 1)
    log_q[0, 2, 1, 1] = -math.inf  # log 0 inside the mask: the entropy term is 0, gradient finite
    log_q.requires_grad_(True)
    loss = disparity_distribution_loss(log_q, disparity, valid, kind=kind, entropy_weight=0.3)
    loss.backward()
    assert torch.isfinite(log_q.grad).all()
    # the same loss pixel by pixel
    total, count = 0.0, 0
    rows = log_q.detach()
    for b, _, y, x in torch.nonzero(valid):
        row, d = rows[b, :, y, x], float(disparity[b, 0, y, x])
        if not 0 <= d <= 6:
            continue
        if kind == "ce":
            term = -row[round(d)]
        elif kind == "pl":
            k = min(math.floor(d), 6)
            f = d - k
            term = -((1 - f) * row[k] + f * row[min(k + 1, 6)])
        else:
            band = [label for label in range(7) if abs(label - d) <= 3.0 or label == round(d)]
            term = -torch.logsumexp(row[band], 0)
        q = row.exp()
        entropy = -(q[q > 0] * row[q > 0]).sum()
        total, count = total + term + 0.3 * entropy, count + 1
    torch.testing.assert_close(loss.detach(), total / count)


def _from_logits(logits, disparity, valid, engine, **options):
    leaf = logits.detach().clone().requires_grad_(True)
    loss = disparity_distribution_loss_from_logits(leaf, disparity, valid, engine=engine, **options)
    loss.backward()
    return loss.detach(), leaf.grad


@pytest.mark.parametrize("kind", ["ce", "pl"])
@pytest.mark.parametrize("entropy_weight", [0.0, 0.1])
@pytest.mark.parametrize("layout", ["pixel-major", "label-major"])
def test_fused_loss_equals_the_composite(kind, entropy_weight, layout):
    pytest.importorskip("numba")
    generator = torch.Generator().manual_seed(3)
    B, D, H, W = 2, 40, 6, 9
    logits = torch.randn(B, H, W, D, generator=generator, dtype=torch.float64) * 4
    logits = logits.permute(0, 3, 1, 2)  # as the CRF returns them
    if layout == "label-major":
        logits = logits.contiguous()
    match = torch.rand(B, D, H, W, generator=generator) > 0.2
    logits = logits.masked_fill(~match, -1e9)  # as the CRF's unmatched labels
    disparity = torch.rand(B, 1, H, W, generator=generator, dtype=torch.float64) * (D + 4) - 2
    disparity[0, 0, 0, :3] = torch.tensor([0.0, D - 1.0, 7.0])  # the ends, an integer
    valid = torch.rand(B, 1, H, W, generator=generator) > 0.2
    options = dict(kind=kind, entropy_weight=entropy_weight, match_mask=match)
    fused_loss, fused_grad = _from_logits(logits, disparity, valid, "numba", **options)
    loss, grad = _from_logits(logits, disparity, valid, "torch", **options)
    assert float(abs(fused_loss - loss)) <= 1e-12 * float(abs(loss))
    assert float((fused_grad - grad).abs().max()) <= 1e-12 * float(grad.abs().max())
    # float32: to float tolerance
    fused32, grad32 = _from_logits(logits.float(), disparity.float(), valid, "numba", **options)
    assert float(abs(fused32 - loss)) <= 1e-5 * float(abs(loss))
    assert float((grad32 - grad).abs().max()) <= 1e-5 * float(grad.abs().max())


def test_fused_loss_gradcheck_and_empty_mask():
    pytest.importorskip("numba")
    logits, disparity, valid = _inputs()

    def loss(z):
        return disparity_distribution_loss_from_logits(z, disparity, valid, engine="numba")

    assert torch.autograd.gradcheck(loss, (logits.clone().requires_grad_(True),))
    none = torch.zeros_like(valid)
    value, grad = _from_logits(logits, disparity, none, "numba")
    assert float(value) == 0.0 and float(grad.abs().max()) == 0.0


def test_fused_loss_engine_choice():
    logits, disparity, valid = _inputs()
    with pytest.raises(InputError, match="engine 'numba'"):
        disparity_distribution_loss_from_logits(
            logits, disparity, valid, kind="tolerance", engine="numba"
        )
    with pytest.raises(InputError, match="engine"):
        disparity_distribution_loss_from_logits(logits, disparity, valid, engine="fast")
    # 'auto' with the tolerance loss takes the composite
    value = disparity_distribution_loss_from_logits(logits, disparity, valid, kind="tolerance")
    expected = disparity_distribution_loss(
        F.log_softmax(logits, 1), disparity, valid, kind="tolerance"
    )
    assert float(value) == pytest.approx(float(expected), rel=1e-12)
