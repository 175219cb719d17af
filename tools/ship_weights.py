"""Ship a trained network inside the package: copy it to src/crfstereo/weights/ and register it.

    python tools/ship_weights.py crf runs/crf-train-tol/model.safetensors --name crf-trained-kitti \
        --description "..." --metrics docs/results/crf-trained-metrics.json --preset kitti2012-fast
    python tools/ship_weights.py dispnet runs/dispnet-train/best.pt --name dispnet-corr1d \
        --description "..." --metrics metrics.json

``crf``: a trained MC-CNN + CRF file (``crfstereo train``), registered with kind ``mccnn+crf``
(``--weights NAME`` of the crf / crf-sgm pipelines; its MC-CNN serves wta / sgm). ``dispnet``: a
DispNetCorr1D checkpoint or safetensors file, written in float16 as ``NAME.safetensors``
(kind ``dispnet``; the dispnet pipeline's default when NAME is ``dispnet-corr1d``). The registry
entry records file, sha256, config, origin (description, how it was trained) and the measured
metrics given by ``--metrics`` (a JSON object).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

import torch

from crfstereo.cost.weights import REGISTRY_FILE, WEIGHTS_DIR


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("kind", choices=("crf", "dispnet"))
    parser.add_argument("source", type=Path)
    parser.add_argument("--name", required=True)
    parser.add_argument("--description", required=True)
    parser.add_argument("--metrics", type=Path, help="JSON object of measured metrics")
    parser.add_argument("--license", default="same as crfstereo", help="licence of the file")
    parser.add_argument(
        "--preset",
        help="SGM / post-processing preset the pipelines default to with these weights (that "
        "of its MC-CNN, e.g. kitti2012-fast for mccnn-fast-kitti2012)",
    )
    args = parser.parse_args()
    target = WEIGHTS_DIR / f"{args.name}.safetensors"
    if args.kind == "crf":
        from crfstereo.training.crf import is_stereo_crf_file, load_stereo_crf

        if not is_stereo_crf_file(args.source):
            raise SystemExit(f"{args.source} is not an MC-CNN + CRF file (crfstereo train)")
        shutil.copyfile(args.source, target)
        model = load_stereo_crf(target)
        config = {
            "mccnn": model.network.config.to_dict(),
            "crf": model.crf.config.to_dict(),
            "num_labels": model.num_labels,
        }
        kind = "mccnn+crf"
    else:
        from crfstereo.dispnet.train import load_dispnet, save_dispnet_weights

        model = load_dispnet(args.source)
        save_dispnet_weights(model, target, dtype=torch.float16)
        config = model.config.to_dict()
        kind = "dispnet"
    digest = hashlib.sha256(target.read_bytes()).hexdigest()
    payload = json.loads(REGISTRY_FILE.read_text())
    payload["weights"][args.name] = {
        "kind": kind,
        "file": target.name,
        "sha256": digest,
        "config": config,
        "origin": {"description": args.description, "license": args.license},
        "metrics": json.loads(args.metrics.read_text()) if args.metrics else {},
    }
    if args.preset:
        payload["weights"][args.name]["preset"] = args.preset
    REGISTRY_FILE.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"{args.name}: {target} ({target.stat().st_size / 2**20:.1f} MiB) sha256 {digest}")


if __name__ == "__main__":
    main()
