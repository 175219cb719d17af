"""The calibrated CRF's argmax on the training runs' validation crops, with the labels whose
match leaves the right image masked (the paper), filled with the pixel's mean similarity
(``MeanFieldConfig(unmatched="mean")``), or with its lowest or highest one (variants, not in the
package).

Scores are pooled over each set's pixels (every set's pairs have one size, so they equal the
per-pair means that ``tools/train_crf_scale.py`` logs), with the left border (``x < d`` of the
ground truth) apart. ``--trained FILE`` (an MC-CNN + CRF file) scores that model too, in its own
``unmatched`` setting (mode ``trained``). Issue 23's measurement of where the border error goes;
no default changes. ``--export-mean PATH`` also writes the calibrated CRF with the mean fill as
an MC-CNN + CRF file (for ``tools/per_region_error.py --trained PATH``: the whole images).

    python tools/unmatched_border_check.py --threads 1 \
        --output docs/results/training-scale/unmatched-border.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_crf_scale  # noqa: E402

from crfstereo.cost import load_mccnn  # noqa: E402
from crfstereo.crf import fill_unmatched  # noqa: E402
from crfstereo.pipeline import load_crf_config  # noqa: E402
from crfstereo.readout import argmax_disparity  # noqa: E402
from crfstereo.runtime import set_num_threads  # noqa: E402
from crfstereo.training.crf import StereoCRFNet  # noqa: E402

MODES = ("mask", "mean", "min", "max")


def _fill_extreme(similarity: torch.Tensor, match_mask: torch.Tensor, mode: str) -> torch.Tensor:
    mask = match_mask.expand_as(similarity)
    if mode == "min":
        value = torch.where(mask, similarity, torch.inf).amin(dim=1, keepdim=True)
    else:
        value = torch.where(mask, similarity, -torch.inf).amax(dim=1, keepdim=True)
    return torch.where(mask, similarity, value.expand_as(similarity))


def _predict(net: StereoCRFNet, mode: str, left, right) -> torch.Tensor:
    volume = net.cost(left, right, net.num_labels)
    similarity, mask = volume.similarity, volume.match_mask
    if mode == "mask":
        return argmax_disparity(net.crf(similarity, left, mask).logits, mask)
    if mode == "mean":
        filled = fill_unmatched(similarity, mask)
    else:
        filled = _fill_extreme(similarity, mask, mode)
    return argmax_disparity(net.crf(filled, left, None).logits, None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--trained", type=Path, default=None, help="MC-CNN + CRF file")
    parser.add_argument(
        "--export-mean", type=Path, default=None, help="write the mean-fill calibrated CRF here"
    )
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--output", type=Path, default=None, help="JSON of the scores")
    args = parser.parse_args()
    if args.threads:
        set_num_threads(args.threads)
    sets = train_crf_scale._validation_sets(train_crf_scale.run_defaults())
    crf = replace(load_crf_config(None), compatibility="toeplitz", max_offset=8)
    net = StereoCRFNet(load_mccnn("mccnn-fast-kitti2012"), crf, train_crf_scale.LABELS).eval()
    if args.export_mean:
        from crfstereo.training.crf import save_stereo_crf

        mean = StereoCRFNet(net.network, replace(crf, unmatched="mean"), net.num_labels)
        origin = "calibrated CRF (crf-default.json), label-difference prior of half-width 8, "
        save_stereo_crf(args.export_mean, mean, origin=origin + 'unmatched="mean"')
    scores = {}
    modes = list(args.modes)
    if args.trained:
        from crfstereo.training.crf import load_stereo_crf

        trained = load_stereo_crf(args.trained).eval()
        modes.append("trained")
    for mode in modes:
        model = trained if mode == "trained" else net
        for name, dataset in sets.items():
            start = time.perf_counter()
            counts = torch.zeros(5)
            for index in range(len(dataset)):
                sample = dataset[index]
                with torch.no_grad():
                    if mode == "trained":
                        logits, labels = model(sample.left[None], sample.right[None])
                        disparity = argmax_disparity(logits, labels)[0, 0]
                    else:
                        disparity = _predict(model, mode, sample.left[None], sample.right[None])
                        disparity = disparity[0, 0]
                truth, valid = sample.disparity[0], sample.valid_mask[0]
                error = (disparity.float() - truth).abs()
                border = valid & (torch.arange(truth.shape[1]) < truth)
                counts += torch.tensor([
                    float(valid.sum()), float(((error > 1) & valid).sum()),
                    float(((error > 3) & valid).sum()), float(border.sum()),
                    float(((error > 1) & border).sum()),
                ])  # fmt: skip
            n, bad1, bad3, border_n, border_bad1 = counts.tolist()
            scores[f"{mode}/{name}"] = {
                "bad1": 100 * bad1 / n,
                "bad3": 100 * bad3 / n,
                "border_share": 100 * border_n / n,
                "border_bad1": 100 * border_bad1 / max(border_n, 1),
            }
            rounded = {key: round(value, 2) for key, value in scores[f"{mode}/{name}"].items()}
            print(mode, name, rounded, f"{time.perf_counter() - start:.0f} s", flush=True)
    if args.output:
        args.output.write_text(json.dumps(scores, indent=1) + "\n")


if __name__ == "__main__":
    main()
