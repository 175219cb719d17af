"""Fine-tune MC-CNN with its own patch recipe on pseudo-labelled KITTI-rig pairs and dev pairs.

Starts from ``mccnn-fast-kitti2012`` (``--initial-weights``), the hinge loss on positive and
negative patch pairs with the KITTI offsets and augmentation (``crfstereo.cost.patch_training``),
SGD at a tenth of the original rate by default, on

- the pseudo-labelled pairs of ``--pseudo`` folders (``crfstereo pseudo-label``; patches only at
  labelled pixels),
- the dev training pairs with ground truth: KITTI 2015 000001 and KITTI 2012 000001 (split
  ``train``), never a validation pair.

Resumable: rerunning the same command continues from the checkpoint beside ``--output``. Judge
the result with the MC-CNN pipelines on the dev validation pairs, e.g. ``WEIGHTS=OUT.safetensors
ONLY="kitti2015-val kitti2012-val" tools/dev_results.sh wta,sgm finetuned``, and keep it only if
it helps.

    python tools/finetune_mccnn.py --pseudo ~/crfstereo-runs/pseudo/kitti \\
        --output ~/crfstereo-runs/mccnn-finetune/mccnn.safetensors --threads 2
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from crfstereo.cost.patch_training import PatchTrainingConfig, train_mccnn
from crfstereo.data import build_dataset

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pseudo", action="append", default=[], help="pseudo-label folder(s)")
    parser.add_argument("--output", required=True, help="the fine-tuned network (.safetensors)")
    parser.add_argument("--initial-weights", default="mccnn-fast-kitti2012")
    parser.add_argument("--learning-rate", type=float, default=2e-4)
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--steps-per-epoch", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        from crfstereo.runtime import set_num_threads

        set_num_threads(args.threads)
    datasets = [build_dataset("folder", Path(root).expanduser()) for root in args.pseudo]
    datasets += [
        build_dataset("kitti2015", DATA / "kitti2015", split="train"),
        build_dataset("kitti2012", DATA / "kitti2012", split="train"),
    ]
    config = PatchTrainingConfig(
        dataset_kind="kitti",
        learning_rate=args.learning_rate,
        epochs=args.epochs,
        steps_per_epoch=args.steps_per_epoch,
        lr_drop_epoch=max(args.epochs - 2, 0),
        seed=args.seed,
        checkpoint_every=100,
    )
    output = Path(args.output).expanduser()
    output.parent.mkdir(parents=True, exist_ok=True)
    checkpoint = output.parent / f"{output.stem}.checkpoint.pt"
    network, digest = train_mccnn(
        datasets,
        config=config,
        output=output,
        resume=checkpoint.is_file(),
        initial_weights=args.initial_weights,
        origin={"recipe": "tools/finetune_mccnn.py", "pseudo": [str(p) for p in args.pseudo]},
    )
    print(f"wrote {output} (sha256 {digest})")


if __name__ == "__main__":
    main()
