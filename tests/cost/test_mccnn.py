"""MC-CNN fast tower: shapes, L2 normalisation, input normalisation, module == function."""

from __future__ import annotations

import pytest
import torch

from crfstereo.cost.mccnn import (
    MCCNNConfig,
    MCCNNFast,
    mccnn_descriptors,
    normalize_grey,
    to_grey,
)
from crfstereo.errors import InputError


@pytest.mark.parametrize("num_layers", [4, 5])
def test_descriptor_shape_and_patch(num_layers):
    network = MCCNNFast(MCCNNConfig(num_layers=num_layers))
    output = network(torch.rand(2, 3, 17, 23))
    assert output.shape == (2, 64, 17, 23)
    assert network.config.patch_size == 2 * num_layers + 1
    assert network.config.border_columns == num_layers


def test_descriptors_have_unit_norm():
    torch.manual_seed(0)
    network = MCCNNFast(MCCNNConfig(num_layers=4, num_features=16))
    output = network(torch.rand(1, 1, 12, 15))
    norm = (output * output).sum(dim=1)
    # x / sqrt(|x|^2 + 1e-5): within 1e-5 / |x|^2 of one.
    raw = network.convolutions[-1].weight.abs().sum()
    assert raw > 0
    assert torch.allclose(norm, torch.ones_like(norm), atol=1e-3)


def test_normalize_grey_zero_mean_unit_unbiased_std():
    image = torch.rand(3, 3, 9, 11) * 255
    normalized = normalize_grey(image)
    assert normalized.shape == (3, 1, 9, 11)
    flat = normalized.flatten(1)
    assert torch.allclose(flat.mean(1), torch.zeros(3), atol=1e-5)
    assert torch.allclose(flat.std(1, unbiased=True), torch.ones(3), atol=1e-5)


def test_normalize_grey_is_scale_invariant_and_per_image():
    image = torch.rand(2, 3, 8, 8)
    assert torch.allclose(normalize_grey(image), normalize_grey(image * 255), atol=1e-5)
    # Each image of the batch is normalised on its own.
    assert torch.allclose(normalize_grey(image)[1:], normalize_grey(image[1:]), atol=1e-6)


def test_to_grey_luma_weights():
    image = torch.zeros(1, 3, 1, 3)
    image[0, 0, 0, 0], image[0, 1, 0, 1], image[0, 2, 0, 2] = 1, 1, 1
    grey = to_grey(image)
    assert torch.allclose(grey.flatten(), torch.tensor([0.299, 0.587, 0.114]))
    single = torch.rand(1, 1, 4, 4)
    assert torch.equal(to_grey(single), single)


def test_constant_image_gives_finite_descriptors():
    output = MCCNNFast()(torch.full((1, 3, 6, 6), 0.5))
    assert torch.isfinite(output).all()


def test_module_equals_function():
    torch.manual_seed(1)
    network = MCCNNFast(MCCNNConfig(num_layers=3, num_features=8))
    image = torch.rand(2, 3, 10, 12)
    functional = mccnn_descriptors(
        image,
        [conv.weight for conv in network.convolutions],
        [conv.bias for conv in network.convolutions],
    )
    assert torch.allclose(network(image), functional)


def test_relu_after_all_but_last_against_manual_reference():
    torch.manual_seed(2)
    network = MCCNNFast(MCCNNConfig(num_layers=2, num_features=4))
    image = torch.rand(1, 1, 7, 9)
    x = normalize_grey(image)
    conv0, conv1 = network.convolutions
    x = torch.relu(torch.nn.functional.conv2d(x, conv0.weight, conv0.bias, padding=1))
    x = torch.nn.functional.conv2d(x, conv1.weight, conv1.bias, padding=1)
    expected = x / torch.sqrt((x**2).sum(1, keepdim=True) + 1e-5)
    assert torch.allclose(network(image), expected, atol=1e-6)


@pytest.mark.parametrize("padding", [0, 1])
def test_single_channel_layer_matches_conv2d_and_is_channels_last(padding):
    from crfstereo.cost.mccnn import _single_channel_conv_nhwc

    torch.manual_seed(3)
    image, weight, bias = torch.randn(2, 1, 11, 13), torch.randn(8, 1, 3, 3), torch.randn(8)
    fast = _single_channel_conv_nhwc(image, weight, bias, padding)
    expected = torch.nn.functional.conv2d(image, weight, bias, padding=padding)
    assert fast.shape == expected.shape
    assert fast.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(fast, expected, atol=1e-5)


def test_batch_consistency():
    network = MCCNNFast(MCCNNConfig(num_features=8))
    image = torch.rand(3, 3, 9, 13)
    batched = network(image)
    single = torch.cat([network(image[i : i + 1]) for i in range(3)])
    assert torch.allclose(batched, single, atol=1e-6)


def test_gradcheck_float64():
    torch.manual_seed(3)
    network = MCCNNFast(MCCNNConfig(num_layers=2, num_features=3)).double()
    image = torch.rand(1, 1, 5, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(network, (image,))


def test_bad_input_shapes_and_config():
    network = MCCNNFast()
    with pytest.raises(InputError, match=r"expected image of shape \(B, C, H, W\)"):
        network(torch.rand(3, 8, 8))
    with pytest.raises(InputError, match="expected a grey"):
        network(torch.rand(1, 4, 8, 8))
    with pytest.raises(InputError, match="floating-point"):
        network(torch.zeros(1, 1, 8, 8, dtype=torch.uint8))
    with pytest.raises(InputError, match="odd MCCNNConfig.kernel_size"):
        MCCNNConfig(kernel_size=4)
    with pytest.raises(InputError, match="positive integer MCCNNConfig.num_layers"):
        MCCNNConfig(num_layers=0)
    with pytest.raises(InputError, match="unknown"):
        MCCNNConfig.from_dict({"num_layers": 4, "depth": 3})
