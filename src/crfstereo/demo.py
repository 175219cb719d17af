"""``crfstereo demo``: the default pipeline on the embedded Middlebury 2014 Motorcycle pair.

The pair ships inside scikit-image's wheel (``skimage.data.stereo_motorcycle()``), so the demo
needs no download. It writes ``disparity.pfm`` (float32, left-referenced), ``disparity.png``
(colour-mapped), ``error.png`` (KITTI-devkit-style error map), ``cloud.ply`` (the main
pipeline's coloured point cloud, from :data:`DEMO_CALIBRATION`) and prints the scores of the
main pipeline beside the comparison pipelines. Each pipeline's seconds exclude its first call:
it is built and run once on a small crop first (loading weights, compiling Numba kernels on a
first run), and that time is reported apart.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crfstereo.io.calibration import StereoCalibration
from crfstereo.pipeline import available_pipelines, build_pipeline, minimum_image_size
from crfstereo.predict import array_to_batch, predict_disparity

__all__ = [
    "DEMO_CALIBRATION",
    "DEMO_MAX_DISPARITY",
    "DemoConfig",
    "embedded_pair",
    "run_demo",
]

# ndisp of Middlebury 2014 Motorcycle at quarter resolution (calib.txt of trainingQ).
DEMO_MAX_DISPARITY = 70
# The calibration of skimage's pair, as its docstring states it for the 741 x 500 images
# (scikit-image 0.26 ``skimage.data.stereo_motorcycle``: focal length 994.978 px, principal
# point 311.193 / 254.877 px, dx 31.086 px, baseline 193.001 mm): Middlebury 2014's
# Motorcycle-perfect full-size calib.txt divided by 4. It is not MiddEval3's trainingQ calib.txt
# (741 x 497, f 999.421), which belongs to other images.
DEMO_CALIBRATION = StereoCalibration(
    focal_length=994.978,
    baseline=0.193001,
    cx=311.193,
    cy=254.877,
    doffs=31.086,
    width=741,
    height=500,
)
# The warm-up crop (rows, columns; larger where a pipeline needs it), run once, untimed,
# before each timed run.
_WARM_UP_SIZE = (32, 160)


@dataclass(frozen=True)
class DemoConfig:
    """Attributes:
    output: folder for the written files.
    pipeline: the main pipeline; ``None`` = :func:`default_pipeline`.
    compare: further pipelines scored beside it (those not installed are skipped).
    weights: weights of the MC-CNN pipelines: the trained MC-CNN + CRF file by default, whose
        MC-CNN (the original KITTI 2012 network) also serves ``wta`` and ``sgm``.
    compile_kernels: first compile (or load) every listed kernel of the pipelines, with as many
        processes as :func:`crfstereo.runtime.num_threads` (``crfstereo.runtime.warmup``);
        ``False`` leaves each kernel to its first call.
    """

    output: Path = Path("demo-output")
    pipeline: str | None = None
    compare: tuple[str, ...] = ("wta", "sgm", "opencv-sgbm")
    weights: str = "crf-trained-kitti"
    compile_kernels: bool = True


def default_pipeline() -> str:
    """The best trained pipeline for the embedded pair, by the measured ranking in
    docs/results.md (Middlebury 2014 Motorcycle with ``crf-trained-kitti``: crf 6.81 % bad3,
    crf-sgm 7.25 %)."""
    for name in ("crf", "sgm", "crf-sgm", "wta", "census"):
        if name in available_pipelines():
            return name
    raise AssertionError("no pipeline registered")


def embedded_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(left, right, disparity, valid_mask)`` of skimage's Motorcycle pair (500 x 741)."""
    from skimage.data import stereo_motorcycle

    left, right, disparity = stereo_motorcycle()
    valid = np.isfinite(disparity) & (disparity > 0)
    return left, right, np.where(valid, disparity, 0).astype(np.float32), valid


def run_demo(config: DemoConfig) -> list[dict[str, object]]:
    """Run the demo; returns one row per pipeline with its scores, ``seconds`` (the timed run)
    and ``warm_up_seconds`` (building it and its first call on a crop, compilation included; the
    first row's includes compiling every pipeline's listed kernels, ``config.compile_kernels``)."""
    from crfstereo.io import write_pfm
    from crfstereo.metrics import disparity_metrics
    from crfstereo.visualize import colorize_disparity, error_map, save_png

    left_array, right_array, truth, valid = embedded_pair()
    left, right = array_to_batch(left_array), array_to_batch(right_array)
    main = config.pipeline or default_pipeline()
    names = [main] + [
        name for name in config.compare if name != main and name in available_pipelines()
    ]
    output = Path(config.output)
    output.mkdir(parents=True, exist_ok=True)
    rows = []
    kernels_start = time.perf_counter()
    if config.compile_kernels:
        from crfstereo.runtime.warmup import compile_kernels, demo_kernels

        # a cold cache: every pipeline's kernels at once, in parallel (the first row's warm-up)
        compile_kernels(demo_kernels(names))
    kernel_seconds = time.perf_counter() - kernels_start
    for name in names:
        start = time.perf_counter()
        pipeline = build_pipeline(name, weights=config.weights)
        limit = minimum_image_size(pipeline, DEMO_MAX_DISPARITY)
        crop_height = max(_WARM_UP_SIZE[0], limit.height)
        crop_width = max(_WARM_UP_SIZE[1], limit.width)
        # First call on a crop: loads weights and compiles kernels (a first run), untimed.
        predict_disparity(
            pipeline,
            left[..., :crop_height, :crop_width],
            right[..., :crop_height, :crop_width],
            DEMO_MAX_DISPARITY,
        )
        warm_up_seconds = time.perf_counter() - start + (0.0 if rows else kernel_seconds)
        start = time.perf_counter()
        disparity = predict_disparity(pipeline, left, right, DEMO_MAX_DISPARITY)[0, 0].numpy()
        seconds = time.perf_counter() - start
        metrics = disparity_metrics(disparity, truth, valid, max_disparity=DEMO_MAX_DISPARITY)
        rows.append(
            {
                "pipeline": name,
                "bad1": metrics.bad1,
                "bad3": metrics.bad3,
                "epe": metrics.epe,
                "seconds": seconds,
                "warm_up_seconds": warm_up_seconds,
            }
        )
        if name == main:
            from crfstereo.depth import write_depth_and_points

            write_pfm(output / "disparity.pfm", disparity)
            write_depth_and_points(
                disparity,
                DEMO_CALIBRATION,
                image=left_array,
                point_cloud_path=output / "cloud.ply",
            )
            save_png(
                output / "disparity.png",
                colorize_disparity(disparity, max_disparity=DEMO_MAX_DISPARITY),
            )
            save_png(output / "error.png", error_map(disparity, truth, valid))
        else:
            save_png(
                output / f"disparity-{name}.png",
                colorize_disparity(disparity, max_disparity=DEMO_MAX_DISPARITY),
            )
    return rows
