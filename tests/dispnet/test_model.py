from __future__ import annotations

import pytest
import torch

from crfstereo.dispnet import DispNetConfig, DispNetCorr1D, DispNetOutput, multiscale_loss
from crfstereo.errors import InputError
from crfstereo.training import load_checkpoint, save_checkpoint

TINY = DispNetConfig(max_displacement=4, width_multiplier=0.0625)


def _tiny_model(seed=0):
    torch.manual_seed(seed)
    return DispNetCorr1D(TINY)


@pytest.mark.parametrize(("height", "width"), [(64, 64), (37, 93), (65, 130)])
def test_shapes_for_any_size(height, width):
    model = _tiny_model()
    left, right = torch.rand(2, 2, 3, height, width)
    model.train()
    output = model(left, right)
    assert isinstance(output, DispNetOutput)
    assert output.disparity.shape == (2, 1, height, width)
    padded = (-(-height // 64) * 64, -(-width // 64) * 64)
    for prediction, scale in zip(output.predictions, output.scales, strict=True):
        assert prediction.shape == (2, 1, padded[0] // scale, padded[1] // scale)
    model.eval()
    with torch.no_grad():
        disparity = model(left, right)
    assert disparity.shape == (2, 1, height, width)
    assert (disparity >= 0).all() and torch.isfinite(disparity).all()


def test_paper_sized_network_layers():
    model = DispNetCorr1D()
    assert model.conv1[0].kernel_size == (7, 7) and model.conv1[0].stride == (2, 2)
    assert model.conv1[0].out_channels == 64
    assert model.conv2[0].kernel_size == (5, 5) and model.conv2[0].out_channels == 128
    assert model.redirect[0].kernel_size == (1, 1) and model.redirect[0].out_channels == 64
    assert model.conv3[0].in_channels == 64 + 41  # redirect + 41 correlation channels
    assert model.conv6_1[0].out_channels == 1024
    assert model.predictions[-1].in_channels == 32  # pr1 after iconv1
    assert model.upconvs[0][0].kernel_size == (4, 4) and model.upconvs[0][0].stride == (2, 2)
    slopes = {m.negative_slope for m in model.modules() if isinstance(m, torch.nn.LeakyReLU)}
    assert slopes == {0.1}


def test_eval_output_is_upsampled_pr1():
    model = _tiny_model().train()
    left, right = torch.rand(2, 1, 3, 64, 128)
    output = model(left, right)
    pr1 = output.predictions[0]
    expected = 2 * torch.nn.functional.interpolate(pr1, size=(64, 128), mode="bilinear")
    torch.testing.assert_close(output.disparity, expected)
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(left, right), expected.detach().clamp(min=0))


def test_batch_consistency():
    model = _tiny_model().eval()
    left, right = torch.rand(2, 3, 3, 40, 70)
    with torch.no_grad():
        batched = model(left, right)
        single = model(left[1:2], right[1:2])
    torch.testing.assert_close(batched[1:2], single, rtol=1e-4, atol=1e-5)


def test_gradient_reaches_every_parameter():
    model = _tiny_model().train()
    left, right = torch.rand(2, 2, 3, 64, 64)
    disparity = 3 * torch.rand(2, 1, 64, 64)
    loss, _ = multiscale_loss(model(left, right), disparity, torch.ones_like(disparity, dtype=bool))
    loss.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


def test_loss_decreases_on_a_tiny_batch():
    from crfstereo.data.synthetic import SyntheticStereo

    dataset = SyntheticStereo(num_samples=2, height=64, width=96, max_disparity=24, seed=0)
    samples = [dataset[index] for index in range(2)]
    left = torch.stack([sample.left for sample in samples])
    right = torch.stack([sample.right for sample in samples])
    disparity = torch.stack([sample.disparity for sample in samples])
    valid = torch.stack([sample.valid_mask for sample in samples])
    model = DispNetCorr1D(DispNetConfig(max_displacement=8, width_multiplier=0.125)).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        optimizer.zero_grad()
        loss, _ = multiscale_loss(model(left, right), disparity, valid)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def test_config_saved_and_loaded_with_the_weights(tmp_path):
    model = _tiny_model(seed=4)
    save_checkpoint(
        tmp_path / "dispnet.pt", {"model_config": TINY.to_dict(), "model": model.state_dict()}
    )
    checkpoint = load_checkpoint(tmp_path / "dispnet.pt")
    config = DispNetConfig.from_dict(checkpoint["model_config"])
    assert config == TINY
    restored = DispNetCorr1D(config)
    restored.load_state_dict(checkpoint["model"])
    left, right = torch.rand(2, 1, 3, 30, 50)
    with torch.no_grad():
        torch.testing.assert_close(restored.eval()(left, right), model.eval()(left, right))


def test_bad_input():
    model = _tiny_model()
    with pytest.raises(InputError, match=r"\(B, 3, H, W\)"):
        model(torch.rand(1, 1, 64, 64), torch.rand(1, 1, 64, 64))
    with pytest.raises(InputError, match="float images"):
        model(
            torch.zeros(1, 3, 64, 64, dtype=torch.uint8),
            torch.zeros(1, 3, 64, 64, dtype=torch.uint8),
        )
    with pytest.raises(InputError, match="max_displacement"):
        DispNetConfig(max_displacement=0)
    with pytest.raises(InputError, match="unknown"):
        DispNetConfig.from_dict({"max_disparity": 4})
