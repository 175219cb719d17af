"""MC-CNN–CRF–SGM with post-processing of an MC-CNN + CRF file on the dev validation pairs, with
MC-CNN's left-right check changed: a left pixel whose disparity leaves the right image
(``x - d < 0``) is kept (labelled a match) instead of being called an occlusion and filled.

A diagnostic for a CRF with ``unmatched="mean"`` (docs/training.md, session 18), which can put
such disparities there; the package's check is unchanged. Presets and label counts as
``tools/per_region_error.py`` (whose runs of the unchanged check are the comparison).

    python tools/lr_check_border_variant.py FILE --sets kitti2015 flyingthings3d --threads 1
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import per_region_error  # noqa: E402

import crfstereo.postprocess.chain as chain  # noqa: E402
from crfstereo.postprocess.lr_check import MATCH  # noqa: E402
from crfstereo.runtime import set_num_threads  # noqa: E402

_check = chain.left_right_check


def _keep_outside(wta_left, wta_right, **options):
    labels = _check(wta_left, wta_right, **options)
    columns = torch.arange(wta_left.shape[-1], device=wta_left.device).view(1, 1, 1, -1)
    return torch.where(columns - wta_left < 0, torch.full_like(labels, MATCH), labels)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", help="an MC-CNN + CRF file")
    parser.add_argument(
        "--sets", nargs="+", default=[entry.dataset for entry in per_region_error.SETS]
    )
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        set_num_threads(args.threads)
    chain.left_right_check = _keep_outside  # the chain looks the check up at call time
    with tempfile.TemporaryDirectory() as cache:
        for entry in per_region_error.SETS:
            if entry.dataset not in args.sets:
                continue
            for sample in per_region_error._dataset(entry):
                disparity = per_region_error._prediction(
                    sample, entry, "variant", args.weights, Path(cache)
                )
                # only "all" and the border are read; the near / textureless settings do not matter
                regions = per_region_error.region_masks(sample, (64.0,), 2 / 255)
                labels = per_region_error._labels(sample)
                for name in ("all", "left border (x < d)"):
                    bad1, bad3 = per_region_error._scores(disparity, sample, regions[name], labels)
                    print(f"{sample.name} {name}: bad1 {bad1:.2f} bad3 {bad3:.2f}", flush=True)


if __name__ == "__main__":
    main()
