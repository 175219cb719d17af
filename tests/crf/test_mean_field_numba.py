"""The fused mean field with autograd (``FusedMeanFieldFunction``, CPU training) against the
PyTorch engine's unrolled iteration (the reference): values and every parameter's gradient."""

from __future__ import annotations

import pytest
import torch

from crfstereo.crf import _mean_field_numba as fused
from crfstereo.crf.compatibility import ToeplitzCompatibility, paper_compatibility
from crfstereo.crf.mean_field import MeanFieldConfig, MeanFieldCRF, mean_field
from crfstereo.errors import InputError

pytest.importorskip("numba")


def _inputs(crop, labels: int = 9, batch: int = 2, dtype=torch.float64):
    torch.manual_seed(labels + batch)
    image = torch.cat([crop(40 + 25 * b, 50, 12, 15, dtype=dtype) for b in range(batch)])
    unary = torch.randn(batch, labels, 12, 15, dtype=dtype) * 2
    mask = torch.rand(batch, labels, 12, 15) > 0.25
    mask[:, 0] = True  # every pixel keeps a label
    matrix = paper_compatibility(labels, dtype=dtype) + 0.1 * torch.randn(
        labels, labels, dtype=dtype
    )
    return unary, image, mask, matrix


def _run(engine, unary, image, matrix, weights, loss_on, **options):
    leaves = [t.detach().clone().requires_grad_(True) for t in (unary, matrix, *weights)]
    result = mean_field(
        leaves[0],
        image,
        compatibility=leaves[1],
        kernel_weights=tuple(leaves[2:]),
        theta_alpha=3.0,
        theta_beta=20.0,
        theta_gamma=1.5,
        num_iterations=3,
        engine=engine,
        **options,
    )
    torch.manual_seed(7)
    loss = 0.0
    if "q" in loss_on:
        loss = loss + (result.q * torch.randn_like(result.q)).sum()
    if "logits" in loss_on:
        loss = loss + (torch.log_softmax(result.logits, 1) * torch.randn_like(result.q)).sum()
    loss.backward()
    return [result.q.detach(), result.logits.detach()] + [leaf.grad for leaf in leaves]


@pytest.mark.parametrize("bilateral_filter", ["permutohedral-onepass", "permutohedral"])
@pytest.mark.parametrize("checkpoint", [False, True])
@pytest.mark.parametrize("masked", [False, True])
def test_fused_gradients_equal_the_reference(crop, bilateral_filter, checkpoint, masked):
    unary, image, mask, matrix = _inputs(crop)
    D = unary.shape[1]
    weights = (torch.linspace(1, 4, D, dtype=torch.float64), torch.tensor(2.5, dtype=torch.float64))
    options = dict(
        bilateral_filter=bilateral_filter,
        checkpoint=checkpoint,
        match_mask=mask if masked else None,
    )
    got = _run("numba", unary, image, matrix, weights, ("q", "logits"), **options)
    expected = _run("torch", unary, image, matrix, weights, ("q", "logits"), **options)
    names = ["q", "logits", "d unary", "d mu", "d w1", "d w2"]
    for name, a, b in zip(names, got, expected, strict=True):
        if name == "logits" and masked:
            a, b = a[mask], b[mask]  # the masked logits are the same large constant
        scale = float(b.abs().max())
        assert a.shape == b.shape, name
        assert float((a - b).abs().max()) <= 1e-11 * max(scale, 1.0), name
    assert got[5].shape == ()  # a scalar weight gets a scalar gradient


@pytest.mark.parametrize("loss_on", [("q",), ("logits",)])
def test_fused_gradients_with_one_output_used(crop, loss_on):
    unary, image, _, matrix = _inputs(crop, batch=1)
    weights = (torch.tensor(3.0, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64))
    got = _run("numba", unary, image, matrix, weights, loss_on)
    expected = _run("torch", unary, image, matrix, weights, loss_on)
    for a, b in zip(got[2:], expected[2:], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_fused_function_passes_gradcheck(crop):
    unary, image, mask, matrix = _inputs(crop, labels=4, batch=1)
    image = image[:, :, :5, :6]
    unary, mask = unary[:, :, :5, :6], mask[:, :, :5, :6]
    w1 = torch.rand(4, dtype=torch.float64) + 0.5
    w2 = torch.tensor(1.5, dtype=torch.float64)

    def function(unary, matrix, w1, w2):
        result = mean_field(
            unary, image, compatibility=matrix, kernel_weights=(w1, w2), match_mask=mask,
            theta_alpha=3.0, theta_beta=20.0, theta_gamma=1.5, num_iterations=2, engine="numba",
        )  # fmt: skip
        return result.q, result.logits

    inputs = [t.clone().requires_grad_(True) for t in (unary, matrix, w1, w2)]
    assert torch.autograd.gradcheck(function, inputs, eps=1e-6, atol=1e-6)


def test_fused_float32_at_228_labels_close_to_the_reference(crop):
    unary, image, mask, matrix = _inputs(crop, labels=228, batch=1, dtype=torch.float32)
    weights = (torch.full((228,), 4.0), torch.full((228,), 3.0))
    got = _run("numba", unary, image, matrix, weights, ("logits",), match_mask=mask)
    expected = _run("torch", unary, image, matrix, weights, ("logits",), match_mask=mask)
    for name, a, b in zip(["d unary", "d mu", "d w1", "d w2"], got[2:], expected[2:], strict=True):
        relative = float((a - b).norm() / b.norm())
        assert relative < 1e-4, (name, relative)


def test_fused_backward_is_deterministic(crop):
    unary, image, mask, matrix = _inputs(crop)
    weights = (torch.tensor(3.0, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64))
    first = _run("numba", unary, image, matrix, weights, ("logits",), match_mask=mask)
    second = _run("numba", unary, image, matrix, weights, ("logits",), match_mask=mask)
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("compatibility", ["full", "toeplitz"])
def test_crf_module_trains_through_the_fused_function(crop, monkeypatch, compatibility):
    calls = []
    original = fused.FusedMeanFieldFunction.apply

    def counting(*args):
        calls.append(1)
        return original(*args)

    monkeypatch.setattr(fused.FusedMeanFieldFunction, "apply", counting)
    unary, image, mask, _ = _inputs(crop, batch=1, dtype=torch.float32)
    similarity = -unary
    grads = {}
    for engine in ("numba", "torch"):
        config = MeanFieldConfig(num_iterations=2, compatibility=compatibility, engine=engine)
        crf = MeanFieldCRF(config, num_labels=unary.shape[1])
        if compatibility == "toeplitz":
            with torch.no_grad():
                crf.compatibility.prior.copy_(ToeplitzCompatibility(4).prior * 1.3)
        logits = crf(similarity, image, mask).logits
        torch.log_softmax(logits, 1)[mask].sum().backward()
        grads[engine] = {name: p.grad for name, p in crf.named_parameters()}
    assert len(calls) == 1  # the numba module used it, the torch one did not
    for name, expected in grads["torch"].items():
        got = grads["numba"][name]
        assert float((got - expected).norm()) <= 1e-4 * float(expected.norm()) + 1e-6, name


def test_grad_mode_without_trainable_inputs_takes_the_inference_path(crop, monkeypatch):
    def refuse(*args):
        raise AssertionError("the autograd Function ran although nothing needs a gradient")

    monkeypatch.setattr(fused.FusedMeanFieldFunction, "apply", refuse)
    unary, image, mask, matrix = _inputs(crop, batch=1)
    options = dict(compatibility=matrix, match_mask=mask, engine="numba", num_iterations=2)
    recorded = mean_field(unary, image, **options)  # grad mode on, no input requires grad
    with torch.no_grad():
        expected = mean_field(unary, image, **options)
    assert torch.equal(recorded.q, expected.q) and not recorded.q.requires_grad


def test_buffer_pool_hands_out_each_buffer_once_and_keeps_its_bound():
    pool = fused.BufferPool(limit_bytes=3 * 8 * 4)  # three (2, 4) float32 tensors
    first = pool.take(2, 4, dtype=torch.float32)
    pool.give(first, None)
    assert pool.take(2, 4, dtype=torch.float32) is first  # reused
    assert pool.take(2, 4, dtype=torch.float32) is not first  # taken: a new one
    assert pool.take(2, 4, dtype=torch.float64).dtype == torch.float64  # no dtype mix-up
    tensors = [torch.empty(2, 4) for _ in range(4)]
    pool.give(*tensors)
    assert pool.nbytes == 3 * 8 * 4  # the oldest was dropped
    assert pool.take(2, 4, dtype=torch.float32) is tensors[1]
    pool.clear()
    assert pool.nbytes == 0


def test_pooled_buffers_keep_graphs_apart_and_retain_graph_works(crop):
    # two graphs built before either backward (their messages must not share buffers), and
    # a second backward through a retained graph (the marginals are never pooled)
    unary, image, _, matrix = _inputs(crop, batch=1)
    weights = (torch.tensor(3.0, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64))
    expected = _run("torch", unary, image, matrix, weights, ("q",))
    fused.POOL.clear()
    leaves = [[t.detach().clone().requires_grad_(True) for t in (unary, matrix)] for _ in "ab"]
    results = [
        mean_field(
            energy,
            image,
            compatibility=mu,
            kernel_weights=weights,
            theta_alpha=3.0,
            theta_beta=20.0,
            theta_gamma=1.5,
            num_iterations=3,
            engine="numba",
        )
        for energy, mu in leaves
    ]
    losses = []
    for result in results:
        torch.manual_seed(7)
        losses.append((result.q * torch.randn_like(result.q)).sum())
    losses[1].backward(retain_graph=True)
    losses[0].backward()
    assert fused.POOL.nbytes > 0  # the first backward gave its buffers back
    first_grad = leaves[1][0].grad.clone()
    losses[1].backward()  # again, through the retained graph: the gradient doubles
    for (energy, mu), grad in [(leaves[0], None), (leaves[1], first_grad)]:
        got = energy.grad if grad is None else energy.grad - grad
        scale = float(expected[2].abs().max())
        assert float((got - expected[2]).abs().max()) <= 1e-11 * scale
        assert mu.grad is not None


@pytest.mark.parametrize("checkpoint", [False, True])
@pytest.mark.parametrize("masked", [False, True])
def test_banded_compatibility_trains_by_its_diagonals(crop, checkpoint, masked):
    # compatibility_band: the Function applies mu by its diagonals (no GEMM) and differentiates
    # only its band; everything equals the dense reference there
    unary, image, mask, _ = _inputs(crop, labels=12)
    D, band = unary.shape[1], 2
    offsets = torch.arange(D)[:, None] - torch.arange(D)[None, :]
    matrix = torch.randn(D, D, dtype=torch.float64) * (offsets.abs() <= band)
    weights = (torch.linspace(1, 4, D, dtype=torch.float64), torch.tensor(2.5, dtype=torch.float64))
    options = dict(checkpoint=checkpoint, match_mask=mask if masked else None)
    got = _run("numba", unary, image, matrix, weights, ("q", "logits"), compatibility_band=band,
               **options)  # fmt: skip
    expected = _run("torch", unary, image, matrix, weights, ("q", "logits"), **options)
    inside = offsets.abs() <= band
    expected[3] = expected[3] * inside  # only the band is differentiated
    names = ["q", "logits", "d unary", "d mu", "d w1", "d w2"]
    for name, a, b in zip(names, got, expected, strict=True):
        if name == "logits" and masked:
            a, b = a[mask], b[mask]
        assert float((a - b).abs().max()) <= 1e-11 * max(float(b.abs().max()), 1.0), name
    assert float(got[3][~inside].abs().max()) == 0.0


def test_compatibility_band_is_checked(crop):
    unary, image, _, matrix = _inputs(crop, batch=1)
    with pytest.raises(InputError, match="zero outside"):
        mean_field(unary, image, compatibility=matrix, compatibility_band=1)
    with pytest.raises(InputError, match="compatibility_band"):
        mean_field(unary, image, compatibility_band=-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("output", ["negative_log_q", "negative_q"])
def test_cost_from_logits_fused_equals_the_composite(monkeypatch, dtype, output):
    from crfstereo import runtime
    from crfstereo.crf.mean_field import cost_from_logits

    torch.manual_seed(5)
    B, D, H, W = 2, 37, 5, 300  # pixel blocks of 256 and a remainder, two images
    logits = (torch.randn(B, H, W, D, dtype=dtype) * 30).permute(0, 3, 1, 2)  # pixel-major
    logits[0, :5, 0, 0] = -1e9  # masked labels
    logits[1, :, 1, 1] = 0.0  # a uniform row
    cost, q = cost_from_logits(logits, output=output, clamp=69.0)
    assert cost.is_contiguous() and q.is_contiguous()
    monkeypatch.setattr(runtime, "numba_available", lambda: False)
    expected_cost, expected_q = cost_from_logits(logits, output=output, clamp=69.0)
    tolerance = 1e-12 if dtype == torch.float64 else 2e-6
    assert float((q - expected_q).abs().max()) <= tolerance
    assert float((cost - expected_cost).abs().max()) <= tolerance * 69
    assert float(cost.max()) <= 69.0 if output == "negative_log_q" else float(cost.max()) <= 0
    # without the marginals: the same cost alone, on both paths
    alone, none = cost_from_logits(logits, output=output, clamp=69.0, marginals=False)
    assert none is None and torch.equal(alone, expected_cost)
    monkeypatch.undo()
    alone, none = cost_from_logits(logits, output=output, clamp=69.0, marginals=False)
    assert none is None and torch.equal(alone, cost)
    with pytest.raises(InputError, match="output"):
        cost_from_logits(logits, output="q")


def test_fused_inference_marks_its_stages(crop):
    # crfstereo bench pipeline's breakdown of the CRF stage
    from crfstereo.runtime.timing import record_stages, stage

    unary, image, _, _ = _inputs(crop, labels=9, batch=1, dtype=torch.float32)
    with torch.inference_mode(), record_stages() as times, stage("crf"):
        mean_field(
            unary,
            image,
            compatibility=paper_compatibility(9),
            theta_alpha=3.0,
            theta_beta=20.0,
            theta_gamma=1.5,
            num_iterations=2,
            engine="numba",
        )
    parts = ["crf/filter_build", "crf/lattice", "crf/separable", "crf/softmax"]
    assert sorted(times) == sorted(["crf", *parts])
    assert sum(times[path] for path in parts) <= times["crf"]
