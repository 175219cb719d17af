"""The calibrated CRF's argmax on training crops for wider appearance kernels and more
mean-field iterations: does a longer reach help where the labels must come from neighbours?

Issue 23's question after session 18: with ``unmatched="mean"`` the labels beyond the left
border and the occluded pixels can only be right if the pairwise terms carry the neighbours'
labels there, and the shipped widths (``theta_alpha`` 45 px, 5 iterations; the paper's
18.65 px) may not reach far enough. Each setting is scored as ``tools/train_crf_scale.py``
validates (the CRF's argmax, mean over pairs of bad1 / bad3), on *training* data only, so that
a setting can be chosen without the validation pairs: the first ``--scenes`` scenes of each
synthetic training pool (seeds 1000 / 1001, the ``objects`` and ``road`` layouts of
``--synthetic-pairs 32``) and the 256x512 centre crops of the three dev training pairs.
``--validation`` also scores the runs' validation sets (for the record, once a setting is
chosen). ``--trained FILE`` scores a trained MC-CNN + CRF file (in its own settings) on the
same sets after the sweep: for a pooled run (``--synthetic-pairs``), ``--scenes`` of at most
the pool's size are scenes it trained on, which tells underfitting from a failure to
generalise. No default changes.

    python tools/crf_reach_check.py --threads 2 --theta-alpha 18.65 40 80 \\
        --iterations 5 10 --output docs/results/training-scale/crf-reach-1.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_crf_scale  # noqa: E402
from train_crf_dev import _CentreCropped, _real  # noqa: E402

from crfstereo.cost import load_mccnn  # noqa: E402
from crfstereo.pipeline import load_crf_config  # noqa: E402
from crfstereo.runtime import set_num_threads  # noqa: E402
from crfstereo.training.crf import StereoCRFNet, evaluate_stereo_crf  # noqa: E402


def training_sets(scenes: int) -> dict[str, torch.utils.data.Dataset]:
    """The first ``scenes`` items of each synthetic training pool and the dev training crops."""
    args = train_crf_scale.run_defaults()
    sets = {}
    for offset, layout in enumerate(("objects", "road")):
        sets[f"train-{layout}"] = train_crf_scale._synthetic(
            args, num_samples=scenes, seed=1000 + offset, layout=layout
        )
    for name, dataset in zip(
        ("kitti2015", "kitti2012", "flyingthings3d"), _real("train"), strict=True
    ):
        sets[f"train-{name}"] = _CentreCropped(dataset, 256, 512)
    return sets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--theta-alpha", type=float, nargs="+", default=None, help="px (default: the shipped)"
    )
    parser.add_argument("--iterations", type=int, nargs="+", default=None, help="(the shipped)")
    parser.add_argument("--unmatched", choices=("mask", "mean"), default="mean")
    parser.add_argument("--scenes", type=int, default=4, help="scenes per synthetic pool")
    parser.add_argument("--validation", action="store_true", help="also the validation sets")
    parser.add_argument("--trained", type=Path, nargs="*", default=[], help="MC-CNN + CRF files")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--output", type=Path, default=None, help="JSON of the scores")
    args = parser.parse_args()
    if args.threads:
        set_num_threads(args.threads)
    sets = training_sets(args.scenes)
    if args.validation:
        sets.update(train_crf_scale._validation_sets(train_crf_scale.run_defaults()))
    base = replace(load_crf_config(None), compatibility="toeplitz", max_offset=8)
    network = load_mccnn("mccnn-fast-kitti2012")
    scores = []
    thetas = args.theta_alpha or [base.theta_alpha]
    settings = list(itertools.product(thetas, args.iterations or [base.num_iterations]))
    settings += args.trained
    for setting in settings:
        if isinstance(setting, Path):
            from crfstereo.training.crf import load_stereo_crf

            net = load_stereo_crf(setting).eval()
            theta, iterations = net.crf.config.theta_alpha, net.crf.config.num_iterations
            row = {"trained": str(setting), "theta_alpha": theta, "num_iterations": iterations}
            row["unmatched"] = net.crf.config.unmatched
        else:
            theta, iterations = setting
            crf = replace(
                base, theta_alpha=theta, num_iterations=iterations, unmatched=args.unmatched
            )
            net = StereoCRFNet(network, crf, train_crf_scale.LABELS).eval()
            row = {"theta_alpha": theta, "num_iterations": iterations, "unmatched": args.unmatched}
        start = time.perf_counter()
        with torch.no_grad():
            for name, dataset in sets.items():
                for key, value in evaluate_stereo_crf(net, dataset).items():
                    row[f"{name}_{key}"] = value
        synthetic = [row[f"train-{layout}_bad1"] for layout in ("objects", "road")]
        real = [row[f"train-{n}_bad1"] for n in ("kitti2015", "kitti2012", "flyingthings3d")]
        row["train_synthetic_bad1"] = sum(synthetic) / 2
        row["train_real_bad1"] = sum(real) / 3
        row["seconds"] = time.perf_counter() - start
        scores.append(row)
        print({k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
        if args.output:  # after every setting, so a stopped sweep keeps what it measured
            args.output.write_text(json.dumps(scores, indent=1) + "\n")


if __name__ == "__main__":
    main()
