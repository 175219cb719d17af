"""Does a lattice variant change the CRF's results? The shipped pipeline run twice per pair.

``--compare fp16`` (default): the pipelines' appearance lattice (the symmetric
``permutohedral`` of the shipped CRFs) with float32 buffers vs float16 buffers (``crfstereo
--lattice-buffers float32`` / ``float16``; the pipelines' default ``auto`` is float16 on the
CPU); ``--compare bf16``: float32 vs bfloat16 buffers (both on the Numba engine on the CPU).
``--compare engine``: the PyTorch lattice and mean field (``engine="torch"``, the reference)
vs the compiled Numba kernels (``"numba"``, the CPU default), both with float32 buffers.
``--weights`` chooses the CRF: the pipelines' default (the trained ``crf-trained-kitti``) or,
with an MC-CNN name such as ``mccnn-fast-kitti2012``, the calibrated CRF of
``weights/crf-default.json``. For each dev validation pair (KITTI 2015 / 2012 and
FlyingThings3D split "val", synthetic seed 0) prints bad3 / bad1 (all valid pixels) of both,
the share of pixels whose disparity changed by more than 0.5 px, and both times (the whole
pipeline: cost, CRF, read-out).

    python tools/lattice_variant_check.py [--compare fp16|bf16|engine] [--pipeline crf|crf-sgm]
        [--weights NAME] [--post] [--threads 1] [--output runs/fp16-check.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import torch

from crfstereo.crf import MeanFieldCRF
from crfstereo.data import build_dataset
from crfstereo.metrics import disparity_metrics
from crfstereo.pipeline import build_pipeline
from crfstereo.runtime import set_lattice_buffers

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def _datasets():
    yield build_dataset("kitti2015", DATA / "kitti2015", split="val"), 228
    yield build_dataset("kitti2012", DATA / "kitti2012", split="val"), 228
    yield build_dataset("flyingthings3d", DATA / "flyingthings3d", split="val"), 228
    yield (
        build_dataset(
            "synthetic", None, num_samples=2, height=256, width=512, max_disparity=64, seed=0
        ),
        64,
    )


VARIANTS = {"fp16": ("fp32", "fp16"), "bf16": ("fp32", "bf16"), "engine": ("torch", "numba")}
BUFFERS = {"fp32": "float32", "fp16": "float16", "bf16": "bfloat16"}


def _predict(
    sample, labels: int, post: bool, variant: str, pipeline_name: str, weights: str | None
) -> tuple[torch.Tensor, float]:
    pipeline = build_pipeline(pipeline_name, weights=weights, post=post)
    # the pipelines' lattice buffers (crfstereo --lattice-buffers); the engines are compared
    # on float32 buffers
    set_lattice_buffers(BUFFERS.get(variant, "float32"))
    for module in pipeline.modules():  # label-count copies inherit the config
        if isinstance(module, MeanFieldCRF) and variant in ("torch", "numba"):
            module.config = replace(module.config, engine=variant)
    start = time.perf_counter()
    with torch.no_grad():
        disparity = pipeline(sample.left[None], sample.right[None], labels)[0]
    return disparity, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--post", action="store_true", help="with MC-CNN post-processing")
    parser.add_argument("--compare", choices=sorted(VARIANTS), default="fp16")
    parser.add_argument("--pipeline", choices=["crf", "crf-sgm"], default="crf")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--weights",
        help="the pipelines' weights (default: theirs, the trained crf-trained-kitti; "
        "mccnn-fast-kitti2012 for the calibrated CRF of weights/crf-default.json)",
    )
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    from crfstereo.runtime import set_num_threads

    set_num_threads(args.threads)
    first, second = VARIANTS[args.compare]
    rows = []
    for dataset, labels in _datasets():
        for index in range(len(dataset)):
            sample = dataset[index]
            row = {"pair": sample.name, "labels": labels}
            predictions = {}
            for lattice in (first, second):
                disparity, seconds = _predict(
                    sample, labels, args.post, lattice, args.pipeline, args.weights
                )
                metrics = disparity_metrics(
                    disparity, sample.disparity, sample.valid_mask, max_disparity=labels
                )
                predictions[lattice] = disparity
                row[lattice] = {"bad3": metrics.bad3, "bad1": metrics.bad1, "seconds": seconds}
            changed = (predictions[first] - predictions[second]).abs() > 0.5
            row["changed_over_half_px_percent"] = 100.0 * float(changed.float().mean())
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "post": args.post,
            "compare": args.compare,
            "pipeline": args.pipeline,
            "weights": args.weights or "crf-trained-kitti (the pipelines' default)",
            "threads": torch.get_num_threads(),
            "load_average_at_end": os.getloadavg(),
            "rows": rows,
        }
        args.output.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
