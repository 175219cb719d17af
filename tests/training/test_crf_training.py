from dataclasses import replace

import pytest
import torch

from crfstereo.crf.mean_field import MeanFieldConfig
from crfstereo.data.synthetic import SyntheticStereo
from crfstereo.errors import InputError
from crfstereo.training.crf import (
    CRFTrainingConfig,
    evaluate_stereo_crf,
    load_stereo_crf,
    save_stereo_crf,
    train_stereo_crf,
)
from crfstereo.training.loop import TrainConfig


def _config(tmp_path, **changes):
    loop = TrainConfig(
        epochs=1, batch_size=1, crop=(24, 40), optimizer="adagrad", learning_rate=0.1,
        checkpoint_every=1, output_dir=str(tmp_path / "run"), tensorboard=False, seed=0,
    )  # fmt: skip
    config = CRFTrainingConfig(
        num_labels=8,
        crf=MeanFieldConfig(num_iterations=2, unary_scale=10.0),
        crf_epochs=1,
        joint_epochs=1,
        loop=loop,
    )
    return replace(config, **changes)


@pytest.fixture(scope="module")
def data():
    return SyntheticStereo(num_samples=2, height=28, width=44, max_disparity=8, seed=3)


def test_stage_one_freezes_mccnn_and_stage_two_trains_it(tmp_path, data):
    from crfstereo.cost import load_mccnn

    initial = {k: v.clone() for k, v in load_mccnn("mccnn-fast-kitti2012").state_dict().items()}
    model, results = train_stereo_crf(
        _config(tmp_path, joint_epochs=0), data, val_dataset=data, progress=False
    )
    assert len(results) == 1 and "bad3" in results[0].validation
    for key, value in model.network.state_dict().items():
        assert torch.equal(value, initial[key]), key  # frozen in the CRF-only stage
    assert not torch.allclose(model.crf.appearance_weight, torch.full((8,), 18.68))

    model, results = train_stereo_crf(_config(tmp_path / "joint"), data, progress=False)
    changed = [
        key
        for key, value in model.network.state_dict().items()
        if not torch.equal(value, initial[key])
    ]
    assert len(results) == 2 and changed


def test_save_and_load_round_trip(tmp_path, data):
    model, _ = train_stereo_crf(_config(tmp_path, joint_epochs=0), data, progress=False)
    path = save_stereo_crf(tmp_path / "model.safetensors", model, origin="test")
    loaded = load_stereo_crf(path)
    sample = data[0]
    with torch.no_grad():
        expected = model(sample.left[None], sample.right[None])[0]
        actual = loaded(sample.left[None], sample.right[None])[0]
    assert torch.allclose(expected, actual)
    assert evaluate_stereo_crf(loaded, data).keys() == {"bad1", "bad3"}
    from crfstereo.cost import load_mccnn

    image = sample.left[None]
    with torch.no_grad():  # an MC-CNN + CRF file also serves as MC-CNN weights (wta, sgm)
        assert torch.equal(load_mccnn(path)(image), model.network(image))


def test_load_rejects_other_files(tmp_path):
    from crfstereo.cost import weights

    with pytest.raises(InputError, match="not an MC-CNN \\+ CRF file"):
        load_stereo_crf(weights.weights_path("mccnn-fast-kitti2012"))
    (tmp_path / "junk.safetensors").write_bytes(b"junk")
    with pytest.raises(InputError, match="cannot read"):
        load_stereo_crf(tmp_path / "junk.safetensors")


def test_crf_pipeline_runs_a_trained_file_and_checks_its_label_count(tmp_path, data):
    from crfstereo.pipeline import build_pipeline

    model, _ = train_stereo_crf(_config(tmp_path, joint_epochs=0), data, progress=False)
    path = save_stereo_crf(tmp_path / "model.safetensors", model)
    pipeline = build_pipeline("crf", weights=str(path))
    sample = data[0]
    with torch.no_grad():
        disparity = pipeline(sample.left[None], sample.right[None], 8)
    assert disparity.shape == (1, 1, 28, 44) and torch.isfinite(disparity).all()
    with pytest.raises(InputError, match=r"full \(8, 8\) compatibility.*--max-disparity 8"):
        pipeline(sample.left[None], sample.right[None], 6)


def test_supervise_occluded_adds_the_occluded_pixels_to_the_loss_and_nothing_else():
    from crfstereo.data.sample import collate_samples
    from crfstereo.losses import disparity_distribution_loss_from_logits
    from crfstereo.training.crf import _supervised_loss

    sample = SyntheticStereo(num_samples=1, height=32, width=64, max_disparity=16, seed=5)[0]
    batch = collate_samples([sample])
    occluded = batch["valid_mask"] & ~batch["nonoccluded_mask"]
    assert occluded.any() and (batch["valid_mask"] & batch["nonoccluded_mask"]).any()
    logits = torch.randn(1, 16, 32, 64, generator=torch.Generator().manual_seed(0))
    match_mask = torch.arange(16)[:, None, None] <= torch.arange(64)[None, None, :]
    match_mask = match_mask.expand(1, 16, 32, 64)

    def expected(mask):
        return disparity_distribution_loss_from_logits(
            logits, batch["disparity"], mask, kind="pl", entropy_weight=0.1, match_mask=match_mask
        )

    base = CRFTrainingConfig(loss="pl", num_labels=16)
    paper = _supervised_loss(base, batch, logits, match_mask)
    everything = _supervised_loss(replace(base, supervise_occluded=True), batch, logits, match_mask)
    torch.testing.assert_close(paper, expected(batch["valid_mask"] & batch["nonoccluded_mask"]))
    torch.testing.assert_close(everything, expected(batch["valid_mask"]))
    assert not torch.isclose(paper, everything)
    # the left-border pixels (x < d: no label can be right) stay out of the supervised set
    from crfstereo.losses.distribution import training_mask

    border = batch["valid_mask"] & (torch.arange(64) < batch["disparity"].ceil())
    assert border.any()
    assert not (
        training_mask(batch["disparity"], batch["valid_mask"], 16, match_mask) & border
    ).any()


def test_unmatched_mean_supervises_the_left_border_and_survives_save_and_load(tmp_path, data):
    """With the CRF's ``unmatched="mean"`` the net ranges over every label, so the loss takes
    the pixels whose match leaves the right image; the setting travels with the file."""
    from crfstereo.data.sample import collate_samples
    from crfstereo.losses.distribution import training_mask
    from crfstereo.training.crf import StereoCRFNet

    config = _config(tmp_path, joint_epochs=0)
    config = replace(config, crf=replace(config.crf, unmatched="mean"))
    model, _ = train_stereo_crf(config, data, progress=False)
    assert model.crf.config.unmatched == "mean"
    batch = collate_samples([data[0]])
    with torch.no_grad():
        logits, label_mask = model(batch["left"], batch["right"])
    assert label_mask.all()
    border = batch["valid_mask"] & (torch.arange(44) < batch["disparity"].ceil())
    assert border.any()
    assert (training_mask(batch["disparity"], batch["valid_mask"], 8, label_mask) & border).any()
    path = save_stereo_crf(tmp_path / "model.safetensors", model)
    loaded = load_stereo_crf(path)
    assert loaded.crf.config.unmatched == "mean"
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch["left"], batch["right"])[0], logits)
    # the paper's setting masks those labels, and so keeps them out of the loss
    paper = StereoCRFNet(model.network, replace(config.crf, unmatched="mask"), 8)
    with torch.no_grad():
        _, match_mask = paper(batch["left"], batch["right"])
    assert not match_mask.all()
    assert not (
        training_mask(batch["disparity"], batch["valid_mask"], 8, match_mask) & border
    ).any()


def test_crf_sgm_pipeline_reads_every_label_of_an_unmatched_mean_crf(tmp_path, data):
    from crfstereo.pipeline import build_pipeline
    from crfstereo.stages import CRFRegularizer

    model, _ = train_stereo_crf(_config(tmp_path, joint_epochs=0), data, progress=False)
    model.crf.config = replace(model.crf.config, unmatched="mean")
    path = save_stereo_crf(tmp_path / "model.safetensors", model)
    sample = data[0]
    pipeline = build_pipeline("crf-sgm", weights=str(path))
    seen = {}
    regularizer = next(m for m in pipeline.modules() if isinstance(m, CRFRegularizer))
    regularizer.register_forward_hook(lambda module, args, out: seen.setdefault("volume", out))
    with torch.no_grad():
        disparity = pipeline(sample.left[None], sample.right[None], 8)
    assert disparity.shape == (1, 1, 28, 44) and torch.isfinite(disparity).all()
    volume = seen["volume"]
    assert volume.match_mask.all() and volume.right_match_mask.all()


def test_joint_stage_may_change_optimizer_and_scale_the_crf_rates(tmp_path, data):
    rates = {"appearance_weight": 0.5, "smoothness_weight": 0.5, "unary_scale": 0.1}
    config = _config(
        tmp_path,
        crf_learning_rates=rates,
        joint_optimizer="adam",
        joint_crf_rate_scale=0.1,
        cnn_learning_rate=2e-5,
    )
    train_stereo_crf(config, data, progress=False)
    run = tmp_path / "run"
    crf_stage = torch.load(run / "crf" / "checkpoint.pt", weights_only=False)["optimizer"]
    joint = torch.load(run / "joint" / "checkpoint.pt", weights_only=False)["optimizer"]
    assert all("sum" in state for state in crf_stage["state"].values())  # Adagrad
    assert all("exp_avg" in state for state in joint["state"].values())  # Adam
    # one group per rate: the compatibility and unary scale at 0.1, the kernel weights at 0.5
    assert sorted(group["lr"] for group in crf_stage["param_groups"]) == [0.1, 0.5]
    joint_rates = sorted(group["lr"] for group in joint["param_groups"])
    assert joint_rates == pytest.approx([2e-5, 0.01, 0.05])  # MC-CNN's rate as given
    train_stereo_crf(config, data, resume=True, progress=False)  # both stages resume


@pytest.mark.parametrize("changes", [{"joint_optimizer": "rmsprop"}, {"joint_crf_rate_scale": 0.0}])
def test_joint_stage_options_are_checked(changes):
    with pytest.raises(InputError, match="joint_"):
        CRFTrainingConfig(**changes)
