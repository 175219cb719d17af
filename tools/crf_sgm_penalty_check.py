"""MC-CNN–CRF–SGM (with post-processing) on the dev validation pairs with SGM's penalties scaled.

A diagnostic for issue 23: the ``crf-sgm`` pipeline runs SGM on ``-Q`` with the MC-CNN preset's
penalties ``P1``/``P2``, which were calibrated for MC-CNN's ``-dot`` cost. This scales both by each
``--factors`` value (SGM is linear in cost and penalties, so a factor ``f`` equals scaling ``-Q``
by ``1 / f``) and prints bad1 / bad3 for each ``--weights`` file, on the pairs and presets of
``tools/per_region_error.py`` (``crfstereo table``'s). It only measures; no default changes.

    python tools/crf_sgm_penalty_check.py --sets flyingthings3d kitti2015 kitti2012 \\
        --factors 0.25 0.5 1 2 --weights mccnn-fast-kitti2012 --weights trained.safetensors \\
        --threads 1
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import torch

from crfstereo.pipeline import build_pipeline
from crfstereo.postprocess.presets import get_preset
from crfstereo.predict import predict_disparity
from crfstereo.runtime import set_num_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
from per_region_error import SETS, _dataset, _labels, _scores  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    names = [entry.dataset for entry in SETS]
    parser.add_argument("--sets", nargs="+", choices=names, default=names)
    parser.add_argument("--factors", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0])
    parser.add_argument("--weights", action="append", required=True, help="repeatable")
    parser.add_argument("--threads", type=int)
    args = parser.parse_args()
    set_num_threads(args.threads)
    print("| set | weights | penalty factor | bad1 | bad3 |\n|---|---|---|---|---|", flush=True)
    for entry in SETS:
        if entry.dataset not in args.sets:
            continue
        dataset = _dataset(entry)
        base = get_preset(entry.preset)
        for weights in args.weights:
            for factor in args.factors:  # one pipeline (one weights load) per set and factor
                preset = replace(base, p1=base.p1 * factor, p2=base.p2 * factor)
                pipeline = build_pipeline("crf-sgm", weights=weights, preset=preset, post=True)
                for index in range(len(dataset)):
                    sample = dataset[index]
                    labels = _labels(sample)
                    with torch.no_grad():
                        disparity = predict_disparity(
                            pipeline, sample.left[None], sample.right[None], labels
                        )
                    valid = sample.valid_mask[0].numpy()
                    bad1, bad3 = _scores(disparity[0, 0].numpy(), sample, valid, labels)
                    print(
                        f"| {sample.name} | `{Path(weights).name}` | {factor:g} | "
                        f"{bad1:.2f} | {bad3:.2f} |",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
