"""Write a training checkpoint of tools/train_crf_dev.py (or crfstereo train) as the MC-CNN + CRF
safetensors file the crf pipelines take (for a run stopped before it wrote model.safetensors).

    python tools/export_crf_checkpoint.py runs/crf-train-tol/crf/best.pt \
        runs/crf-train-tol/model.safetensors
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from crfstereo.cost import load_mccnn
from crfstereo.crf import MeanFieldConfig
from crfstereo.training.crf import StereoCRFNet, save_stereo_crf


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("output", type=Path)
    args = parser.parse_args()
    checkpoint = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    settings = checkpoint["crf_training_config"]
    model = StereoCRFNet(
        load_mccnn(settings["weights"]), MeanFieldConfig(**settings["crf"]), settings["num_labels"]
    )
    model.load_state_dict(checkpoint["model"])
    path = save_stereo_crf(
        args.output, model, origin=f"{args.checkpoint} (epoch {checkpoint.get('epoch')})"
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
