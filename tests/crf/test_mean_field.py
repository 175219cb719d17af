import pytest
import torch

from crfstereo.crf import (
    MeanFieldConfig,
    MeanFieldCRF,
    ToeplitzCompatibility,
    appearance_features,
    mean_field,
    paper_compatibility,
    smoothness_features,
)
from crfstereo.errors import InputError


def _match_mask(num_labels, width):
    # left-referenced: label d has a match where x - d >= 0
    return (torch.arange(width)[None, :] - torch.arange(num_labels)[:, None] >= 0)[None, :, None]


def _reference_mean_field(unary, image, *, iterations, weights, mu, mask, thetas):
    """Explicit N x N kernels, zeroed diagonal, symmetric normalisation, energy space."""
    B, D, H, W = unary.shape
    kernels = []
    for features in (
        appearance_features(image, theta_alpha=thetas[0], theta_beta=thetas[1]),
        smoothness_features(image, theta_gamma=thetas[2]),
    ):
        points = features[0].reshape(features.shape[1], -1).T
        kernel = torch.exp(-0.5 * torch.cdist(points, points).square())
        kernel.fill_diagonal_(0.0)
        scale = kernel.sum(1).clamp_min(1e-2).rsqrt()
        kernels.append(scale[:, None] * kernel * scale[None, :])
    energy = unary[0].reshape(D, -1).T  # (N, D)
    valid = mask.expand(B, D, H, W)[0].reshape(D, -1).T
    logits = (-energy).masked_fill(~valid, -1e9)
    q = torch.softmax(logits, 1)
    for _ in range(iterations):
        message = weights[0] * (kernels[0] @ q) + weights[1] * (kernels[1] @ q)
        logits = (-energy - message @ mu.T).masked_fill(~valid, -1e9)
        q = torch.softmax(logits, 1)
    return q.T.reshape(1, D, H, W)


def test_matches_explicit_reference(crop):
    torch.manual_seed(0)
    image = crop(150, 250, 10, 14)
    D = 6
    unary = torch.randn(1, D, 10, 14, dtype=torch.float64) * 2
    mask = _match_mask(D, 14)
    mu = paper_compatibility(D, dtype=torch.float64)
    q = mean_field(
        unary,
        image,
        num_iterations=3,
        kernel_weights=(2.0, 1.5),
        compatibility=mu,
        match_mask=mask,
        bilateral_filter="brute-force",
        spatial_filter="brute-force",
    ).q
    reference = _reference_mean_field(
        unary,
        image,
        iterations=3,
        weights=(2.0, 1.5),
        mu=mu,
        mask=mask,
        thetas=(18.65, 4.39, 2.13),
    )
    torch.testing.assert_close(q, reference)
    separable = mean_field(
        unary,
        image,
        num_iterations=3,
        kernel_weights=(2.0, 1.5),
        compatibility=mu,
        match_mask=mask,
        bilateral_filter="brute-force",
    ).q
    torch.testing.assert_close(separable, reference, atol=1e-3, rtol=0)


def test_permutohedral_close_to_brute_force(crop):
    torch.manual_seed(1)
    image = crop(200, 300, 24, 32)
    unary = torch.randn(1, 16, 24, 32, dtype=torch.float64) * 2
    kwargs = dict(num_iterations=5, kernel_weights=(3.0, 3.0), match_mask=_match_mask(16, 32))
    fast = mean_field(unary, image, **kwargs).q
    exact = mean_field(unary, image, bilateral_filter="brute-force", **kwargs).q
    # measured (docs/crf.md): mean |dQ| 0.0018, argmax agreement 98.3 %; single ambiguous pixels
    # can flip (max |dQ| 0.72), so the bound is on the mean and the agreement
    assert (fast - exact).abs().mean() < 0.005
    assert (fast.argmax(1) == exact.argmax(1)).double().mean() > 0.97


def test_outputs_are_normalised_masked_and_finite(crop):
    torch.manual_seed(2)
    image = crop(0, 0, 12, 20).float()
    unary = torch.randn(2, 8, 12, 20) * 1e6  # huge energies must not overflow
    mask = _match_mask(8, 20)
    q, logits = mean_field(unary, image.expand(2, -1, -1, -1), match_mask=mask)
    assert q.shape == logits.shape == (2, 8, 12, 20)
    assert bool(torch.isfinite(q).all()) and bool(torch.isfinite(logits).all())
    torch.testing.assert_close(q.sum(1), torch.ones(2, 12, 20))
    assert q.masked_select(~mask.expand_as(q)).abs().max() == 0
    torch.testing.assert_close(q, torch.softmax(logits, 1))


def test_zero_iterations_is_softmax_of_negative_energy(crop):
    unary = torch.randn(1, 5, 6, 7, dtype=torch.float64)
    q, logits = mean_field(unary, crop(0, 0, 6, 7), num_iterations=0)
    torch.testing.assert_close(q, torch.softmax(-unary, 1))
    torch.testing.assert_close(logits, -unary)


def test_paper_compatibility_sign_smooths(crop):
    # a piecewise-constant disparity plus noisy unaries: the paper's (negative) mu must make the
    # argmax more accurate than the unaries alone, and the flipped sign less accurate.
    torch.manual_seed(3)
    D, H, W = 32, 24, 32
    truth = torch.full((H, W), 10, dtype=torch.long)
    truth[:, 16:] = 20
    unary = torch.randn(1, D, H, W)
    unary -= 2.5 * torch.nn.functional.one_hot(truth, D).permute(2, 0, 1)[None]
    image = crop(200, 300, H, W).float()
    wta = (unary.argmin(1)[0] == truth).float().mean()
    mu = paper_compatibility(D)
    kwargs = dict(num_iterations=5, kernel_weights=(5.0, 5.0))
    smoothed = mean_field(unary, image, compatibility=mu, **kwargs).q.argmax(1)[0]
    flipped = mean_field(unary, image, compatibility=-mu, **kwargs).q.argmax(1)[0]
    assert (smoothed == truth).float().mean() > wta + 0.2  # measured 0.67 -> 0.98
    assert (flipped == truth).float().mean() < wta - 0.2  # measured 0.05


@pytest.mark.parametrize("bilateral_filter", ["permutohedral-onepass", "permutohedral"])
def test_gradcheck(crop, bilateral_filter):
    torch.manual_seed(4)
    image = crop(100, 100, 4, 5)
    unary = torch.randn(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    w1 = torch.rand(3, dtype=torch.float64, requires_grad=True)
    mu = paper_compatibility(3, dtype=torch.float64).requires_grad_()
    mask = _match_mask(3, 5)

    def run(unary, w1, mu):
        return mean_field(
            unary,
            image,
            num_iterations=2,
            theta_alpha=3.0,
            theta_beta=40.0,
            theta_gamma=1.5,
            kernel_weights=(w1, 0.7),
            compatibility=mu,
            match_mask=mask,
            bilateral_filter=bilateral_filter,
        ).q

    assert torch.autograd.gradcheck(run, (unary, w1, mu))


def test_batch_consistency(crop):
    torch.manual_seed(5)
    images = torch.cat([crop(100, 100, 12, 16), crop(300, 400, 12, 16)])
    unary = torch.randn(2, 7, 12, 16, dtype=torch.float64)
    batch = mean_field(unary, images, kernel_weights=(4.0, 3.0)).q
    one = mean_field(unary[:1], images[:1], kernel_weights=(4.0, 3.0)).q
    two = mean_field(unary[1:], images[1:], kernel_weights=(4.0, 3.0)).q
    torch.testing.assert_close(batch, torch.cat([one, two]))


def test_module_equals_function_and_toeplitz_equals_full(crop):
    torch.manual_seed(6)
    D = 20
    image = crop(50, 60, 10, 12).float()
    similarity = torch.rand(1, D, 10, 12)
    full = MeanFieldCRF(MeanFieldConfig(num_iterations=3, unary_scale=4.0), D)
    toeplitz = MeanFieldCRF(
        MeanFieldConfig(num_iterations=3, unary_scale=4.0, compatibility="toeplitz"), D
    )
    q_full = full(similarity, image).q
    torch.testing.assert_close(toeplitz(similarity, image).q, q_full, rtol=1e-4, atol=1e-5)
    q_function = mean_field(
        -4.0 * similarity,
        image,
        num_iterations=3,
        kernel_weights=(18.68, 68.68),
        compatibility=paper_compatibility(D),
    ).q
    torch.testing.assert_close(q_full, q_function)
    q_callable = mean_field(
        -4.0 * similarity, image, num_iterations=3, compatibility=ToeplitzCompatibility(4)
    ).q
    torch.testing.assert_close(q_callable, q_function, rtol=1e-4, atol=1e-5)


def test_many_labels_and_learnable_parameters_get_gradients(crop):
    D = 260
    crf = MeanFieldCRF(MeanFieldConfig(num_iterations=2, unary_scale=10.0), D)
    similarity = torch.rand(1, D, 8, 9)
    result = crf(similarity, crop(0, 0, 8, 9).float(), match_mask=_match_mask(D, 9))
    (result.q[:, :5].sum()).backward()
    for parameter in crf.parameters():
        assert parameter.grad is not None and bool(torch.isfinite(parameter.grad).all())


def test_bad_input(crop):
    image = crop(0, 0, 4, 5).float()
    with pytest.raises(InputError, match=r"expected a floating-point unary energy"):
        mean_field(torch.zeros(3, 4, 5), image)
    with pytest.raises(InputError, match="RGB image with 3 channels"):
        mean_field(torch.zeros(1, 3, 4, 5), image[:, :1])
    with pytest.raises(InputError, match="boolean match_mask"):
        mean_field(torch.zeros(1, 3, 4, 5), image, match_mask=torch.ones(1, 3, 4, 5))
    with pytest.raises(InputError, match=r"\(3,\) tensor"):
        mean_field(torch.zeros(1, 3, 4, 5), image, kernel_weights=(torch.ones(4), 1.0))
    with pytest.raises(InputError, match="filter name"):
        mean_field(torch.zeros(1, 3, 4, 5), image, bilateral_filter="fft")
    with pytest.raises(InputError, match="compatibility 'full' or 'toeplitz'"):
        MeanFieldConfig(compatibility="potts")
    with pytest.raises(InputError, match="MeanFieldCRF\\(num_labels=3\\)"):
        MeanFieldCRF(num_labels=4)(torch.zeros(1, 3, 4, 5), image)


@pytest.mark.parametrize("compatibility", ["matrix", "toeplitz"])
@pytest.mark.parametrize("normalization", ["symmetric", "row", "none"])
def test_inference_mode_matches_autograd_mode(crop, normalization, compatibility):
    # without autograd the iteration reuses buffers in place (the GEMM writes into the previous
    # logits, the softmax into q's storage); the result must not change
    torch.manual_seed(7)
    image = crop(100, 100, 10, 12).expand(2, -1, -1, -1)
    unary = torch.randn(2, 9, 10, 12, dtype=torch.float64)
    kwargs = dict(
        match_mask=_match_mask(9, 12),
        normalization=normalization,
        num_iterations=3,
        kernel_weights=(torch.rand(9, dtype=torch.float64) * 3, 0.5),
        compatibility=None if compatibility == "matrix" else ToeplitzCompatibility(3).double(),
    )
    with_grad = mean_field(unary.requires_grad_(), image, **kwargs)
    with torch.no_grad():
        without = mean_field(unary, image, **kwargs)
    torch.testing.assert_close(without.q, with_grad.q.detach())
    torch.testing.assert_close(without.logits, with_grad.logits.detach())


def test_checkpointed_backward_matches(crop):
    torch.manual_seed(8)
    image = crop(120, 140, 8, 10)
    unary = torch.randn(1, 6, 8, 10, dtype=torch.float64, requires_grad=True)
    w1 = torch.rand(6, dtype=torch.float64, requires_grad=True)
    weights = torch.rand(1, 6, 8, 10, dtype=torch.float64)
    gradients = []
    for checkpoint in (False, True):
        q = mean_field(unary, image, kernel_weights=(w1, 1.0), checkpoint=checkpoint).q
        gradients.append(torch.autograd.grad((q * weights).sum(), (unary, w1)))
    for plain, recomputed in zip(*gradients, strict=True):
        torch.testing.assert_close(plain, recomputed)


@pytest.mark.parametrize(
    "name",
    [
        "permutohedral-fp16",
        "permutohedral-onepass-fp16",
        "permutohedral-bf16",
        "permutohedral-onepass-bf16",
    ],
)
def test_half_precision_lattice_marginals_close_to_float32(crop, name):
    torch.manual_seed(9)
    image = crop(60, 80, 20, 24).float()
    unary = torch.randn(1, 16, 20, 24) * 2
    reference_name = name.removesuffix("-fp16").removesuffix("-bf16")
    with torch.no_grad():
        expected = mean_field(unary, image, bilateral_filter=reference_name).q
        result = mean_field(unary, image, bilateral_filter=name).q
    assert result.dtype == torch.float32
    difference = (result - expected).abs().max()
    # bfloat16 keeps 8 significant bits against float16's 11
    assert 0 < difference < (1e-2 if "fp16" in name else 5e-2)
    assert (result.argmax(1) == expected.argmax(1)).float().mean() > 0.99


def test_with_num_labels_transfers_a_toeplitz_crf():
    torch.manual_seed(4)
    crf = MeanFieldCRF(MeanFieldConfig(compatibility="toeplitz", num_iterations=2), num_labels=6)
    with torch.no_grad():
        crf.appearance_weight.copy_(torch.arange(6.0) + 1)
        crf.compatibility.prior.add_(0.1)
    smaller, larger = crf.with_num_labels(4), crf.with_num_labels(9)
    assert smaller.appearance_weight.tolist() == [1, 2, 3, 4]
    assert larger.appearance_weight.tolist() == [1, 2, 3, 4, 5, 6, 6, 6, 6]
    assert torch.equal(larger.compatibility.prior, crf.compatibility.prior)
    assert crf.with_num_labels(6) is crf
    # Cutting the labels equals the original CRF on a volume whose extra labels have no match.
    similarity, image = torch.randn(1, 6, 5, 7), torch.rand(1, 3, 5, 7)
    mask = torch.ones(1, 6, 1, 7, dtype=torch.bool)
    mask[:, 4:] = False
    with torch.no_grad():
        full = crf(similarity, image, mask).logits[:, :4]
        cut = smaller(similarity[:, :4], image, mask[:, :4]).logits
    assert torch.allclose(torch.log_softmax(full, 1), torch.log_softmax(cut, 1), atol=1e-5)
    with pytest.raises(InputError, match="does not transfer"):
        MeanFieldCRF(MeanFieldConfig(), num_labels=6).with_num_labels(4)


@pytest.mark.parametrize("engine", ["numba", "torch"])
def test_unary_scale_equals_the_scaled_unary(crop, engine):
    # inference: applied as the fused kernels read the unary (numba) or by one product
    # (torch); either way the same values as scaling the volume first
    if engine == "numba":
        pytest.importorskip("numba")
    torch.manual_seed(3)
    image = crop(30, 40, 14, 18)
    cost = torch.randn(1, 7, 14, 18)
    mask = _match_mask(7, 18)
    options = dict(
        theta_alpha=4.0,
        theta_beta=20.0,
        theta_gamma=1.5,
        num_iterations=3,
        match_mask=mask,
        engine=engine,
        compatibility=paper_compatibility(7),
        bilateral_filter="permutohedral",
    )
    scale = torch.tensor(-2.5)
    with torch.inference_mode():
        folded = mean_field(cost, image, unary_scale=scale, **options)
        scaled = mean_field(scale * cost, image, **options)
    assert torch.equal(folded.q, scaled.q) and torch.equal(folded.logits, scaled.logits)
    # training: the scale is differentiated like the product it stands for
    gradients = []
    for fold in (True, False):
        leaf = scale.clone().requires_grad_(True)
        unary = cost if fold else leaf * cost
        result = mean_field(unary, image, unary_scale=leaf if fold else None, **options)
        result.q[:, 2].sum().backward()
        gradients.append(leaf.grad)
    torch.testing.assert_close(gradients[0], gradients[1])
    with pytest.raises(InputError, match="scalar unary_scale"):
        mean_field(cost, image, unary_scale=torch.ones(2), **options)


def test_crf_module_from_cost_equals_the_negated_similarity(crop):
    torch.manual_seed(4)
    image = crop(30, 40, 14, 18)
    cost = torch.randn(1, 9, 14, 18)
    crf = MeanFieldCRF(MeanFieldConfig(compatibility="toeplitz", max_offset=2), num_labels=9)
    with torch.inference_mode():
        folded = crf(cost, image, _match_mask(9, 18), from_cost=True)
        negated = crf(-cost, image, _match_mask(9, 18))
    assert torch.equal(folded.q, negated.q) and torch.equal(folded.logits, negated.logits)


def test_run_bilateral_filter_gives_float16_buffers_in_cpu_inference_only(monkeypatch):
    from crfstereo.crf import _permutohedral_numba
    from crfstereo.crf.mean_field import run_bilateral_filter

    cpu = torch.device("cpu")
    with torch.no_grad():  # inference on the CPU: float16 where the Numba engine runs it
        supported = _permutohedral_numba.float16_supported()
        half = "permutohedral-fp16" if supported else "permutohedral"
        assert run_bilateral_filter("permutohedral", "auto", cpu) == half
        assert run_bilateral_filter("permutohedral-bf16", "auto", cpu) == "permutohedral-bf16"
        assert run_bilateral_filter("permutohedral", "auto", cpu, "torch") == "permutohedral"
        assert run_bilateral_filter("permutohedral", "auto", torch.device("cuda")) == (
            "permutohedral"
        )
        assert run_bilateral_filter("brute-force", "auto", cpu) == "brute-force"
        assert run_bilateral_filter("permutohedral-fp16", "float32", cpu) == "permutohedral"
        monkeypatch.setattr(_permutohedral_numba, "float16_supported", lambda: False)
        assert run_bilateral_filter("permutohedral", "auto", cpu) == "permutohedral"
    monkeypatch.undo()
    # with autograd (training) the config's filter is kept unless a precision is asked for
    assert run_bilateral_filter("permutohedral-onepass", "auto", cpu) == "permutohedral-onepass"
    assert run_bilateral_filter("permutohedral", "float16", cpu) == "permutohedral-fp16"
    with pytest.raises(InputError, match="lattice buffers in"):
        run_bilateral_filter("permutohedral", "half", cpu)


def test_crf_module_lattice_buffers_equal_the_named_filter(crop):
    torch.manual_seed(5)
    image = crop(30, 40, 14, 18)
    cost = torch.randn(1, 9, 14, 18)
    # the same parameters: both start from their config's values
    crf = MeanFieldCRF(MeanFieldConfig(bilateral_filter="permutohedral"), num_labels=9)
    half = MeanFieldCRF(MeanFieldConfig(bilateral_filter="permutohedral-fp16"), num_labels=9)
    with torch.no_grad():
        chosen = crf(cost, image, lattice_buffers="float16")
        expected = half(cost, image)
        exact = crf(cost, image, lattice_buffers="float32")
        plain = crf(cost, image)
    assert torch.equal(chosen.q, expected.q)
    assert torch.equal(exact.q, plain.q) and not torch.equal(exact.q, chosen.q)
    assert float((exact.q - chosen.q).abs().max()) < 5e-2  # five iterations on a random cost
