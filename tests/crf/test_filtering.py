import pytest
import torch

from crfstereo.crf import (
    FILTERS,
    BruteForceGaussian,
    PermutohedralLattice,
    SeparableGaussian,
    appearance_features,
    build_gaussian_filter,
    gaussian_filter,
    permutohedral_filter,
    separable_gaussian_filter,
    smoothness_features,
)
from crfstereo.errors import InputError


@pytest.fixture(scope="module")
def image(crop):
    return crop(200, 300, 24, 32)


def _normalised(filter_, values):
    return filter_.filter(values) / filter_.filter(torch.ones_like(values[:, :1]))


@pytest.mark.parametrize("symmetric", [True, False])
def test_permutohedral_matches_brute_force_within_documented_bound(image, symmetric):
    # docs/crf.md: the row-normalised lattice filter is within ~3 % (relative L2) of the exact
    # filter at the paper's widths; the unnormalised one loses 10-50 % of the mass.
    torch.manual_seed(0)
    values = torch.rand(1, 3, 24, 32, dtype=torch.float64)
    for features, bound, mass in (
        (appearance_features(image, theta_alpha=18.65, theta_beta=4.39), 0.04, (0.4, 0.8)),
        (smoothness_features(image, theta_gamma=2.13), 0.015, (0.8, 0.95)),
    ):
        lattice = PermutohedralLattice(features, symmetric=symmetric)
        exact = BruteForceGaussian(features)
        approx, reference = _normalised(lattice, values), _normalised(exact, values)
        error = (approx - reference).norm() / reference.norm()
        assert error < bound
        ratio = lattice.filter(values).sum() / exact.filter(values).sum()
        assert mass[0] < ratio < mass[1]


def test_separable_matches_brute_force(image):
    torch.manual_seed(1)
    values = torch.rand(2, 4, 24, 32, dtype=torch.float64)
    features = smoothness_features(image.expand(2, -1, -1, -1), theta_gamma=2.13)
    exact = BruteForceGaussian(features).filter(values)
    separable = SeparableGaussian(features).filter(values)
    # truncated at 4 widths: the dropped tail is below exp(-8) of the peak
    assert (separable - exact).abs().max() / exact.abs().max() < 1e-3
    direct = separable_gaussian_filter(values, theta=2.13)
    torch.testing.assert_close(direct, separable)


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_linearity_and_shapes(image, name):
    torch.manual_seed(2)
    features = (
        smoothness_features(image, theta_gamma=3.0)
        if name == "separable"
        else appearance_features(image, theta_alpha=6.0, theta_beta=20.0)
    )
    filter_ = build_gaussian_filter(name, features)
    x, y = torch.rand(2, 1, 5, 24, 32, dtype=torch.float64)
    out = filter_.filter(2.0 * x - 3.0 * y)
    assert out.shape == (1, 5, 24, 32) and out.dtype == torch.float64
    # float16 / bfloat16 lattice buffers: each filtering rounds to ~2^-11 / 2^-8 relative to
    # its values
    tolerance = {}
    if "fp16" in name or "bf16" in name:
        tolerance = {"atol": (5e-3 if "fp16" in name else 2e-2) * float(out.abs().max()), "rtol": 0}
    torch.testing.assert_close(out, 2.0 * filter_.filter(x) - 3.0 * filter_.filter(y), **tolerance)


@pytest.mark.parametrize("name", ["permutohedral", "separable", "brute-force"])
def test_adjoint_identity(image, name):
    torch.manual_seed(3)
    features = (
        smoothness_features(image, theta_gamma=2.13)
        if name == "separable"
        else appearance_features(image, theta_alpha=18.65, theta_beta=4.39)
    )
    filter_ = build_gaussian_filter(name, features)
    x, y = torch.rand(2, 1, 3, 24, 32, dtype=torch.float64)
    left = (filter_.filter(x) * y).sum()
    right = (x * filter_.filter(y)).sum()
    torch.testing.assert_close(left, right, rtol=1e-10, atol=0)


def test_onepass_lattice_backward_is_exact_adjoint(image):
    features = appearance_features(image[..., :10, :12], theta_alpha=18.65, theta_beta=4.39)
    lattice = PermutohedralLattice(features, symmetric=False)
    torch.manual_seed(4)
    x = torch.rand(1, 120, 2, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 120, 2, dtype=torch.float64)
    (lattice.filter_pixels(x) * y).sum().backward()
    transposed = lattice._apply(y.reshape(120, 2), transpose=True).reshape(1, 120, 2)
    torch.testing.assert_close(x.grad, transposed)
    forward = lattice._apply(y.reshape(120, 2)).reshape(1, 120, 2)
    assert (forward - transposed).abs().max() > 0  # one blur order is not symmetric


@pytest.mark.parametrize("name", ["permutohedral", "permutohedral-onepass", "separable"])
def test_gradcheck(image, name):
    tiny = image[..., :5, :6]
    features = (
        smoothness_features(tiny, theta_gamma=1.5)
        if name == "separable"
        else appearance_features(tiny, theta_alpha=3.0, theta_beta=30.0)
    )
    filter_ = build_gaussian_filter(name, features)
    values = torch.rand(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(filter_.filter, (values,))


@pytest.mark.parametrize("name", ["permutohedral", "separable", "brute-force"])
def test_batch_consistency(name, crop):
    first = crop(100, 100, 12, 16)
    second = crop(300, 400, 12, 16)
    make = (
        (lambda im: smoothness_features(im, theta_gamma=2.0))
        if name == "separable"
        else (lambda im: appearance_features(im, theta_alpha=10.0, theta_beta=8.0))
    )
    torch.manual_seed(5)
    values = torch.rand(2, 3, 12, 16, dtype=torch.float64)
    batch = build_gaussian_filter(name, make(torch.cat([first, second]))).filter(values)
    one = build_gaussian_filter(name, make(first)).filter(values[:1])
    two = build_gaussian_filter(name, make(second)).filter(values[1:])
    torch.testing.assert_close(batch, torch.cat([one, two]))


def test_functional_forms_agree(image):
    features = appearance_features(image, theta_alpha=10.0, theta_beta=10.0)
    values = torch.rand(1, 2, 24, 32, dtype=torch.float64)
    torch.testing.assert_close(
        permutohedral_filter(values, features), gaussian_filter(values, features)
    )


def test_lattice_follows_dtype_and_self_weight(image):
    features = appearance_features(image.float(), theta_alpha=18.65, theta_beta=4.39)
    lattice = PermutohedralLattice(features)
    out = lattice.filter(torch.rand(1, 300, 24, 32))  # many labels, chunked below
    assert out.dtype == torch.float32 and out.shape == (1, 300, 24, 32)
    small = PermutohedralLattice(
        features, max_chunk_elements=lattice.num_vertices * 7, engine="torch"
    )
    values = torch.rand(1, 30, 24, 32)
    torch.testing.assert_close(small.filter(values), lattice.filter(values))
    degree = lattice.filter(torch.ones(1, 1, 24, 32)).reshape(1, -1, 1)
    assert bool((lattice.self_weight > 0).all()) and bool((lattice.self_weight <= degree).all())


def test_bad_input():
    with pytest.raises(InputError, match="expected a Gaussian filter name"):
        build_gaussian_filter("fft", torch.zeros(1, 2, 4, 4))
    with pytest.raises(InputError, match=r"expected features of shape \(B, F, H, W\)"):
        PermutohedralLattice(torch.zeros(2, 4, 4))
    with pytest.raises(InputError, match="finite"):
        PermutohedralLattice(torch.full((1, 2, 4, 4), float("nan")))
    lattice = PermutohedralLattice(torch.rand(1, 2, 4, 4))
    with pytest.raises(InputError, match="same image"):
        lattice.filter(torch.rand(1, 1, 5, 4))
    with pytest.raises(InputError, match="pixel grid"):
        SeparableGaussian(torch.rand(1, 2, 4, 4))
    with pytest.raises(InputError, match=r"spatial features \(B, 2, H, W\)"):
        SeparableGaussian(torch.rand(1, 5, 4, 4))


@pytest.mark.parametrize("engine", ["torch", "auto"])  # auto: Numba's float16 on this CPU
@pytest.mark.parametrize("symmetric", [True, False])
def test_float16_lattice_buffers_match_float32_within_bound(image, symmetric, engine):
    features = appearance_features(image.float(), theta_alpha=18.65, theta_beta=4.39)
    exact = PermutohedralLattice(features, symmetric=symmetric, engine=engine)
    half = PermutohedralLattice(
        features, symmetric=symmetric, value_dtype=torch.float16, engine=engine
    )
    torch.manual_seed(3)
    values = torch.rand(1, 40, 24, 32)
    expected, result = exact.filter(values), half.filter(values)
    assert result.dtype == torch.float32
    # float16 storage: ~2^-11 relative rounding per stored buffer (splat, 2 blur passes, slice)
    error = (result - expected).abs().max() / expected.abs().max()
    assert 0 < error < 2e-3
    with pytest.raises(InputError, match="floating-point value_dtype"):
        PermutohedralLattice(features, value_dtype=torch.int32)


@pytest.mark.parametrize("symmetric", [True, False])
def test_composed_blur_passes_equal_step_by_step_blur(image, symmetric):
    features = appearance_features(image, theta_alpha=6.0, theta_beta=20.0)  # float64
    lattice = PermutohedralLattice(features, symmetric=symmetric, engine="torch")
    torch.manual_seed(4)
    buffer = torch.rand(lattice.num_vertices, 3, dtype=torch.float64)
    if symmetric:
        expected = 0.5 * (
            lattice._blur(buffer.clone(), False) + lattice._blur(buffer.clone(), True)
        )
        passes = lattice._passes_symmetric
    else:
        expected = lattice._blur(buffer.clone(), False)
        passes = lattice._passes_forward
    result = buffer
    for blur_pass in passes:
        result = blur_pass @ result
    torch.testing.assert_close(result, expected, rtol=1e-12, atol=1e-12)


def test_scaled_lattice_is_diagonally_scaled_filter(image):
    features = appearance_features(image, theta_alpha=6.0, theta_beta=20.0)
    lattice = PermutohedralLattice(features)
    torch.manual_seed(5)
    scale = torch.rand(1, 24 * 32, 1, dtype=torch.float64) + 0.5
    values = torch.rand(1, 24 * 32, 4, dtype=torch.float64)
    expected = scale * lattice.filter_pixels(scale * values)
    torch.testing.assert_close(lattice.scaled(scale).filter_pixels(values), expected)
    with pytest.raises(InputError, match="one value per pixel"):
        lattice.scaled(scale[:, :10])


@pytest.mark.parametrize("name", ["brute-force", "separable", "permutohedral"])
def test_every_filter_rejects_values_of_another_image(name):
    from crfstereo.crf import smoothness_features

    features = smoothness_features(torch.rand(1, 3, 6, 7), theta_gamma=2.0)
    gaussian = build_gaussian_filter(name, features)
    with pytest.raises(InputError, match="expected values with batch and size"):
        gaussian.filter(torch.rand(1, 3, 6, 8))
    with pytest.raises(InputError, match=r"expected values of shape \(B, C, H, W\)"):
        gaussian.filter(torch.rand(3, 6, 7))


def test_filter_with_buffers_sets_the_precision_of_lattice_filters_only():
    from crfstereo.crf.filtering import filter_with_buffers

    assert filter_with_buffers("permutohedral", "float16") == "permutohedral-fp16"
    assert filter_with_buffers("permutohedral-onepass-bf16", "float16") == (
        "permutohedral-onepass-fp16"
    )
    assert filter_with_buffers("permutohedral-fp16", "float32") == "permutohedral"
    assert filter_with_buffers("permutohedral-onepass", "bfloat16") == "permutohedral-onepass-bf16"
    assert filter_with_buffers("separable", "float16") == "separable"
    with pytest.raises(InputError, match="lattice buffers in"):
        filter_with_buffers("permutohedral", "float64")
