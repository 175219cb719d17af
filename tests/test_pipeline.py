import pytest
import torch
from torch import nn

from crfstereo.errors import InputError
from crfstereo.pipeline import (
    StereoPipeline,
    available_pipelines,
    build_pipeline,
    check_pair,
)
from crfstereo.stages import CostVolume, WinnerTakeAll


def _pair(disparity: int = 3, height: int = 24, width: int = 40):
    scene = torch.rand(1, 3, height, width + disparity, generator=torch.Generator().manual_seed(2))
    return scene[..., :width].contiguous(), scene[..., disparity:].contiguous()


class ConstantCost(nn.Module):
    """A tiny injected part: lowest cost at one fixed label everywhere."""

    def __init__(self, label: int) -> None:
        super().__init__()
        self.label = label

    def forward(self, left, right, max_disparity):
        B, _, H, W = left.shape
        cost = torch.ones(B, max_disparity, H, W)
        cost[:, self.label] = 0
        return CostVolume(cost=cost, match_mask=torch.ones(1, max_disparity, 1, W, dtype=bool))


class AddToLabel(nn.Module):
    """A tiny regularizer that makes another label the cheapest."""

    def forward(self, volume, left, right):
        cost = volume.cost.clone()
        cost[:, 1] = -1
        return volume.with_cost(cost)


def test_pipeline_is_composed_from_injected_parts():
    left, right = _pair()
    pipeline = StereoPipeline(cost=ConstantCost(2), readout=WinnerTakeAll(subpixel=False))
    assert (pipeline(left, right, 5) == 2).all()
    pipeline.regularizer = AddToLabel()
    assert (pipeline(left, right, 5) == 1).all()


def test_census_pipeline_recovers_shift():
    left, right = _pair(disparity=4)
    disparity = build_pipeline("census")(left, right, max_disparity=10)
    assert disparity.shape == (1, 1, 24, 40)
    assert ((disparity[..., 5:-5, 12:-5] - 4).abs() < 0.5).float().mean() > 0.95


def test_unknown_pipeline_lists_valid_names():
    with pytest.raises(InputError, match="valid pipelines: .*census"):
        build_pipeline("no-such-pipeline")


@pytest.mark.parametrize("max_disparity", [0, -3, 40, 41])
def test_max_disparity_must_be_inside_the_image(max_disparity):
    left, right = _pair()
    with pytest.raises(InputError, match="max-disparity"):
        check_pair(left, right, max_disparity)


def test_mismatched_sizes_are_rejected():
    left, right = _pair()
    with pytest.raises(InputError, match="same size"):
        check_pair(left, right[..., :-2], 8)


def test_every_available_pipeline_builds():
    for name in available_pipelines():
        assert isinstance(build_pipeline(name), nn.Module)


@pytest.fixture(scope="module")
def synthetic_sample():
    from crfstereo.data.synthetic import SyntheticStereo

    return SyntheticStereo(num_samples=1, height=64, width=96, max_disparity=16, seed=1)[0]


@pytest.mark.parametrize("post", [True, False])
@pytest.mark.parametrize("name", [name for name in available_pipelines() if name != "dispnet"])
def test_every_pipeline_recovers_a_synthetic_scene(name, post, synthetic_sample):
    """Each pipeline, with and without post-processing, on a textured synthetic pair (the
    pipelines score 7-12 % bad3 here when measured; 25 % leaves room without hiding a break).
    The shipped DispNetCorr1D is far weaker: it has its own test below."""
    from crfstereo.metrics import disparity_metrics

    sample = synthetic_sample
    with torch.no_grad():
        disparity = build_pipeline(name, post=post)(sample.left[None], sample.right[None], 16)
    assert disparity.shape == (1, 1, 64, 96) and torch.isfinite(disparity).all()
    assert disparity.min() >= 0 and disparity.max() <= 15
    metrics = disparity_metrics(disparity[0], sample.disparity, sample.valid_mask)
    assert metrics.bad3 < 25


def test_dispnet_pipeline_runs_given_weights_and_says_when_none_ship(tmp_path):
    from crfstereo import pipeline as pipeline_module
    from crfstereo.dispnet import DispNetConfig, DispNetCorr1D
    from crfstereo.dispnet.train import save_dispnet_weights

    torch.manual_seed(0)
    path = tmp_path / "dispnet.safetensors"
    save_dispnet_weights(DispNetCorr1D(DispNetConfig(width_multiplier=0.125)), path)
    left, right = _pair(height=64, width=128)
    disparity = build_pipeline("dispnet", weights=str(path))(left, right, 16)
    assert disparity.shape == (1, 1, 64, 128) and disparity.min() >= 0 and disparity.max() <= 15
    if not pipeline_module.PIPELINES["dispnet"].available():
        with pytest.raises(InputError, match="train-dispnet"):
            build_pipeline("dispnet")


@pytest.mark.parametrize("post", [True, False])
@pytest.mark.parametrize("name", ["crf", "crf-sgm"])
def test_shipped_trained_crf_runs_by_name(name, post, synthetic_sample):
    """``crf-trained-kitti`` (MC-CNN + CRF trained by tools/train_crf_dev.py) through the CRF
    pipelines, with its learned CRF (not the calibrated settings)."""
    from dataclasses import replace

    from crfstereo.crf import MeanFieldCRF
    from crfstereo.metrics import disparity_metrics
    from crfstereo.pipeline import load_crf_config

    sample = synthetic_sample
    pipeline = build_pipeline(name, weights="crf-trained-kitti", post=post)
    prior = pipeline.regularizer.crf.crf.compatibility.prior.detach()
    calibrated = replace(load_crf_config(), compatibility="toeplitz", max_offset=8)
    initial = MeanFieldCRF(calibrated, num_labels=228).compatibility.prior.detach()
    assert prior.shape == initial.shape and not torch.allclose(prior, initial)
    with torch.no_grad():
        disparity = pipeline(sample.left[None], sample.right[None], 16)
    assert torch.isfinite(disparity).all() and disparity.min() >= 0 and disparity.max() <= 15
    assert disparity_metrics(disparity[0], sample.disparity, sample.valid_mask).bad3 < 25


@pytest.mark.parametrize("name", ["crf", "crf-sgm"])
def test_shipped_scale_trained_crf_keeps_the_labels_beyond_the_border(name, synthetic_sample):
    """``crf-scale-kitti`` (tools/train_crf_scale.py, ``--unmatched mean``): a named weight, not
    the default; its CRF keeps every label, so the stages after it read all of them."""
    from crfstereo.cost.weights import list_weights
    from crfstereo.pipeline import DEFAULT_CRF_WEIGHTS
    from crfstereo.stages import CRFRegularizer

    assert (
        "crf-scale-kitti" in list_weights("mccnn+crf") and DEFAULT_CRF_WEIGHTS != "crf-scale-kitti"
    )
    sample = synthetic_sample
    pipeline = build_pipeline(name, weights="crf-scale-kitti")
    assert pipeline.regularizer.crf.crf.config.unmatched == "mean"
    assert pipeline.readout.preset.name == "kitti2012-fast"
    seen = {}
    regularizer = next(m for m in pipeline.modules() if isinstance(m, CRFRegularizer))
    regularizer.register_forward_hook(lambda module, args, out: seen.setdefault("volume", out))
    with torch.no_grad():
        disparity = pipeline(sample.left[None], sample.right[None], 16)
    assert torch.isfinite(disparity).all() and disparity.min() >= 0 and disparity.max() <= 15
    volume = seen["volume"]
    assert volume.match_mask.all()
    # the sgm-window read-out's data cost is the cost as the CRF read it: filled where unmatched
    from crfstereo.crf import fill_unmatched

    with torch.no_grad():
        cost = pipeline.cost(sample.left[None], sample.right[None], 16)
    torch.testing.assert_close(volume.data_cost, fill_unmatched(cost.cost, cost.match_mask))


@pytest.mark.parametrize("name", ["crf", "crf-sgm"])
def test_crf_pipelines_default_to_the_trained_crf_and_its_preset(name):
    """Without --weights: ``crf-trained-kitti`` and the preset its registry entry records
    (``kitti2012-fast``, that of its MC-CNN); an MC-CNN name gives the calibrated CRF."""
    from crfstereo.pipeline import DEFAULT_CRF_WEIGHTS, _TrainedCRF, default_preset

    assert default_preset(DEFAULT_CRF_WEIGHTS) == "kitti2012-fast"
    default = build_pipeline(name)
    assert isinstance(default.regularizer.crf, _TrainedCRF)
    assert default.readout.preset.name == "kitti2012-fast"
    calibrated = build_pipeline(name, weights="mccnn-fast-kitti2012")
    assert not isinstance(calibrated.regularizer.crf, _TrainedCRF)


@pytest.mark.parametrize("weights", ["crf-trained-kitti", "mccnn-fast-kitti2012"])
def test_crf_pipelines_run_the_lattice_buffers_of_the_runtime_setting(
    weights, synthetic_sample, monkeypatch
):
    """Both CRFs (trained and calibrated) name ``permutohedral``; the pipelines run float16
    buffers by default on the CPU and the configs' float32 ones with ``float32``."""
    import importlib

    from crfstereo import runtime
    from crfstereo.crf._permutohedral_numba import float16_supported

    # the module itself: the attribute crfstereo.crf.mean_field is the function of that name
    mean_field_module = importlib.import_module("crfstereo.crf.mean_field")
    original, filters = mean_field_module.mean_field, []

    def recording(*args, **kwargs):
        filters.append(kwargs["bilateral_filter"])
        return original(*args, **kwargs)

    monkeypatch.setattr(mean_field_module, "mean_field", recording)
    sample = synthetic_sample
    pipeline = build_pipeline("crf", weights=weights, post=False)
    outputs = {}
    try:
        for buffers in ("auto", "float32"):
            runtime.set_lattice_buffers(buffers)
            with torch.no_grad():
                outputs[buffers] = pipeline(sample.left[None], sample.right[None], 16)
    finally:
        runtime.set_lattice_buffers("auto")
    half = "permutohedral-fp16" if float16_supported() else "permutohedral"
    assert filters == [half, "permutohedral"]
    moved = (outputs["auto"] - outputs["float32"]).abs() > 0.5
    assert float(moved.float().mean()) < 1e-3


def test_trained_crf_bundle_keeps_the_original_mccnn():
    """The CRF was trained with MC-CNN frozen: its MC-CNN is the original KITTI network."""
    from crfstereo.cost import load_mccnn

    trained, original = load_mccnn("crf-trained-kitti"), load_mccnn("mccnn-fast-kitti2012")
    for (name, a), (_, b) in zip(
        trained.state_dict().items(), original.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name


def test_shipped_dispnet_beats_a_constant_guess_on_synthetic_pairs():
    """``dispnet-corr1d`` (trained here, under-trained: docs/results.md) at the size it was
    trained for: measured mean bad3 34.7 % on these two 256x512 pairs against 60.9 % for the
    constant median-disparity guess; random weights do not come close."""
    from crfstereo.data.synthetic import SyntheticStereo
    from crfstereo.metrics import disparity_metrics

    pipeline = build_pipeline("dispnet")
    samples = SyntheticStereo(num_samples=2, height=256, width=512, max_disparity=64, seed=1)
    ours, constant = [], []
    for sample in samples:
        with torch.no_grad():
            disparity = pipeline(sample.left[None], sample.right[None], 64)
        assert torch.isfinite(disparity).all() and disparity.min() >= 0 and disparity.max() <= 63
        truth, valid = sample.disparity, sample.valid_mask
        guess = torch.full_like(disparity[0], float(truth[valid].median()))
        ours.append(disparity_metrics(disparity[0], truth, valid).bad3)
        constant.append(disparity_metrics(guess, truth, valid).bad3)
    assert sum(ours) < 0.75 * sum(constant), (ours, constant)


# The smallest image each pipeline accepts (found by trying, see docs/predict.md): MC-CNN's
# border fix needs W >= 5 (4-layer network, 9x9 patch), OpenCV SGBM W > numDisparities (D rounded
# up to a multiple of 16), census and DispNetCorr1D only W > D.
SMALLEST = {
    "wta": (1, 5),
    "sgm": (1, 5),
    "crf": (1, 5),
    "crf-sgm": (1, 5),
    "census": (1, 3),
    "dispnet": (1, 3),
    "opencv-sgbm": (1, 17),
}


def test_every_pipeline_has_a_stated_smallest_image():
    assert sorted(SMALLEST) == sorted(available_pipelines())


@pytest.mark.parametrize("post", [True, False])
@pytest.mark.parametrize("name", available_pipelines())
def test_smallest_image_runs_and_one_pixel_less_is_refused_in_user_terms(name, post):
    """At D = 2 each pipeline runs on its stated minimum and refuses one column less with an
    "expected images of at least ..." (or the max-disparity) message, never an internal one."""
    height, width = SMALLEST[name]
    pipeline = build_pipeline(name, post=post)
    generator = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, height, width, generator=generator)
    with torch.no_grad():
        disparity = pipeline(left, left.roll(-1, -1), 2)
    assert disparity.shape == (1, 1, height, width) and torch.isfinite(disparity).all()
    narrow = left[..., : width - 1]
    expected = "max-disparity < image width" if width == 3 else "expected images of at least"
    with pytest.raises(InputError, match=expected) as error:
        pipeline(narrow, narrow, 2)
    assert "num_columns" not in str(error.value)
    if width > 3:
        assert f"1 x {width} pixels (H x W) for the {name} pipeline" in str(error.value)


def test_three_by_three_crf_pair_says_what_mccnn_needs():
    pair = torch.rand(1, 3, 3, 3, generator=torch.Generator().manual_seed(0))
    with pytest.raises(InputError) as error:
        build_pipeline("crf")(pair, pair, 2)
    message = str(error.value)
    assert "at least 1 x 5 pixels (H x W) for the crf pipeline" in message
    assert "9x9 patch" in message and "got 3 x 3" in message


def test_middlebury_mccnn_needs_one_column_more():
    pipeline = build_pipeline("wta", weights="mccnn-fast-middlebury")
    assert pipeline.minimum_size(2).width == 6  # 5 layers: 11x11 patch, border fix of 5 columns


def test_opencv_limit_follows_max_disparity():
    if "opencv-sgbm" not in available_pipelines():
        pytest.skip("opencv-python-headless is not installed (dev extra)")
    pipeline = build_pipeline("opencv-sgbm")
    assert [pipeline.minimum_size(d).width for d in (1, 16, 17, 32, 33)] == [17, 17, 33, 33, 49]
    left = torch.rand(1, 3, 8, 32, generator=torch.Generator().manual_seed(0))
    with pytest.raises(InputError, match="rounded up to a multiple of 16 = 32"):
        pipeline(left, left, 17)  # OpenCV itself would fail (or crash) here


@pytest.fixture(scope="module")
def crf_volumes(synthetic_sample):
    """Each CRF pipeline built for a read-out that keeps the CRF's inputs, and the volume it
    hands its read-out (the CRF runs once per pipeline here)."""
    sample = synthetic_sample
    built = {}
    with torch.no_grad():
        for name in ("crf", "crf-sgm"):
            pipeline = build_pipeline(name, post=True, subpixel="expectation")
            built[name] = pipeline, pipeline.cost_volume(sample.left[None], sample.right[None], 16)
    return built


@pytest.mark.parametrize(
    "subpixel, data_cost, marginals",
    [("sgm-window", True, False), ("expectation", True, True), ("parabola", False, False)],
)
def test_crf_pipelines_keep_only_the_volumes_their_readout_reads(
    subpixel, data_cost, marginals, synthetic_sample
):
    # sgm-window and cost-parabola read the matching cost; expectation and q-parabola Q
    sample = synthetic_sample
    pipeline = build_pipeline("crf", subpixel=subpixel)
    with torch.no_grad():
        volume = pipeline.cost_volume(sample.left[None], sample.right[None], 16)
    assert (volume.data_cost is not None) == data_cost
    assert (volume.marginals is not None) == marginals


@pytest.mark.parametrize("post", [True, False])
@pytest.mark.parametrize("name", ["crf", "crf-sgm"])
def test_crf_pipelines_take_each_subpixel_readout(name, post, synthetic_sample, crf_volumes):
    """Every read-out runs on both CRF pipelines' volumes, with and without post-processing;
    without it the integer read-out stays the WTA map and the others move it by at most their
    window."""
    from crfstereo.readout import SUBPIXEL_METHODS
    from crfstereo.stages import MCCNNPostProcessing

    sample = synthetic_sample
    pipeline, volume = crf_volumes[name]
    assert isinstance(pipeline.readout, MCCNNPostProcessing)
    assert volume.data_cost is not None and volume.marginals is not None
    images = sample.left[None], sample.right[None]
    integer = WinnerTakeAll(subpixel=False)(volume, *images)
    if name == "crf-sgm":  # SGM's integer WTA on -Q
        integer = MCCNNPostProcessing(pipeline.readout.preset, post=False)(volume, *images)
    # With post-processing (SGM in both views for crf-sgm, per read-out) two methods suffice.
    methods = ("cost-parabola", "sgm-window") if post else SUBPIXEL_METHODS
    for method in methods:
        if not post and name == "crf":
            readout = WinnerTakeAll(subpixel=method)
        else:
            readout = MCCNNPostProcessing(
                pipeline.readout.preset, post=post, sgm=pipeline.readout.sgm, subpixel=method
            )
        with torch.no_grad():
            disparity = readout(volume, *images)
        assert disparity.shape == (1, 1, 64, 96) and torch.isfinite(disparity).all(), method
        if not post:
            window = 2 if method == "sgm-window" else 1  # its label may move by one, then +-1
            assert (disparity - integer).abs().max() <= window, method
            assert (method == "none") == torch.equal(disparity, integer), method


def test_subpixel_readout_is_refused_by_pipelines_without_a_crf():
    with pytest.raises(InputError, match="applies to crf, crf-sgm"):
        build_pipeline("sgm", subpixel="cost-parabola")
    with pytest.raises(InputError, match="valid: parabola, cost-parabola"):
        build_pipeline("crf", subpixel="cubic")
