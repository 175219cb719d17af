"""Regenerate crfstereo's shipped MC-CNN weights and their registry from ../shared/data.

    python tools/convert_mccnn_weights.py [--data ../shared/data] [--measure]

Writes ``src/crfstereo/weights/{mccnn-fast-kitti2012,mccnn-fast-middlebury}.safetensors``,
their licence notices and ``registry.json`` (file, sha256, config, origin, metrics). With
``--measure`` the winner-take-all bad3 of each network on the dev pairs (KITTI 2012 000000,
KITTI 2015 000000/000001 at D = 228, Middlebury 2014 Q Motorcycle at its calib ndisp) is
measured and stored; otherwise metrics already in the registry are kept. ``--evaluate W...``
only measures the given weights (registry names or .safetensors files).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from crfstereo.cost.cost_volume import MCCNNCost  # noqa: E402
from crfstereo.cost.weights import (  # noqa: E402
    REGISTRY_FILE,
    WEIGHTS_DIR,
    convert_cnes_state_dict,
    read_torch7_mccnn,
    save_mccnn,
)

ORIGINAL = "weights/mccnn-original/net_kitti_fast_-a_train_all.t7"
CNES = "weights/mccnn-cnes/mc_cnn_fast_mb_weights.pt"


def _image(path: Path) -> torch.Tensor:
    from crfstereo.io import read_image

    array = read_image(path)  # (H, W, C) in [0, 1]
    return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))[None]


def _wta_bad3(network, left: Path, right: Path, ground_truth: Path, max_disparity: int) -> float:
    from crfstereo.io import read_disparity

    with torch.no_grad():
        volume = MCCNNCost(network)(_image(left), _image(right), max_disparity)
        cost = volume.cost.masked_fill(~volume.match_mask, float("inf"))
        disparity = cost.argmin(dim=1)[0].numpy().astype(np.float64)
    truth, valid = read_disparity(ground_truth)
    return float((np.abs(disparity - truth)[valid] > 3).mean() * 100)


def measure(network, data: Path) -> dict[str, float]:
    kitti12 = data / "kitti2012/training"
    kitti15 = data / "kitti2015/training"
    motorcycle = data / "middlebury2014/trainingQ/Motorcycle"
    calib = dict(
        line.split("=", 1) for line in (motorcycle / "calib.txt").read_text().split() if "=" in line
    )
    pairs = {
        "kitti2012/000000": (
            kitti12 / "colored_0/000000_10.png",
            kitti12 / "colored_1/000000_10.png",
            kitti12 / "disp_occ/000000_10.png",
            228,
        ),
        "kitti2015/000000": (
            kitti15 / "image_2/000000_10.png",
            kitti15 / "image_3/000000_10.png",
            kitti15 / "disp_occ_0/000000_10.png",
            228,
        ),
        "kitti2015/000001": (
            kitti15 / "image_2/000001_10.png",
            kitti15 / "image_3/000001_10.png",
            kitti15 / "disp_occ_0/000001_10.png",
            228,
        ),
        "middlebury2014Q/Motorcycle": (
            motorcycle / "im0.png",
            motorcycle / "im1.png",
            motorcycle / "disp0GT.pfm",
            int(calib["ndisp"]),
        ),
    }
    results = {}
    for name, (left, right, truth, max_disparity) in pairs.items():
        results[name] = round(_wta_bad3(network, left, right, truth, max_disparity), 2)
        print(f"  {name} (D={max_disparity}): WTA bad3 {results[name]:.2f} %")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--measure", action="store_true", help="measure WTA bad3 on dev pairs")
    parser.add_argument(
        "--evaluate",
        nargs="+",
        metavar="WEIGHTS",
        help="only print the WTA bad3 of these weights (names or .safetensors paths) as JSON",
    )
    args = parser.parse_args()
    data: Path = args.data
    if args.evaluate:
        from crfstereo.cost.weights import load_mccnn

        results = {}
        for weights in args.evaluate:
            print(weights)
            results[weights] = measure(load_mccnn(weights), data)
        print(json.dumps(results, indent=2))
        return

    old = json.loads(REGISTRY_FILE.read_text())["weights"] if REGISTRY_FILE.is_file() else {}
    kitti_network, options = read_torch7_mccnn(data / ORIGINAL)
    stored_options = {
        key: options[key]
        for key in sorted(options)
        if isinstance(options[key], (int, float, str, bool))
    }
    entries = {
        "mccnn-fast-kitti2012": (
            kitti_network,
            {
                "description": "MC-CNN fast, KITTI 2012, trained on all training pairs "
                "(original Torch7 file net_kitti_fast_-a_train_all.t7)",
                "paper": "Zbontar & LeCun, Stereo Matching by Training a Convolutional Neural "
                "Network to Compare Image Patches, JMLR 17 (2016)",
                "url": "https://github.com/jzbontar/mc-cnn",
                "license": "BSD-2-Clause (LICENSE-mccnn-original)",
                "converted_from": "net_kitti_fast_-a_train_all.t7 (Torch7 ASCII)",
                "training_options": stored_options,
            },
            "LICENSE-mccnn-original",
            data / "weights/mccnn-original/LICENSE",
        ),
        "mccnn-fast-middlebury": (
            convert_cnes_state_dict(data / CNES),
            {
                "description": "MC-CNN fast, Middlebury, trained by CNES (PyPI mccnn 1.4.1)",
                "paper": "Zbontar & LeCun (2016); CNES re-implementation",
                "url": "https://github.com/CNES/Pandora_MCCNN",
                "license": "Apache-2.0 (LICENSE-mccnn-cnes)",
                "converted_from": "mc_cnn_fast_mb_weights.pt (PyTorch state dict conv_blocks.*)",
            },
            "LICENSE-mccnn-cnes",
            data / "weights/mccnn-cnes/LICENSE",
        ),
    }
    registry = {}
    for name, (network, origin, license_name, license_source) in entries.items():
        file_name = f"{name}.safetensors"
        digest = save_mccnn(network, WEIGHTS_DIR / file_name, origin=origin)
        shutil.copyfile(license_source, WEIGHTS_DIR / license_name)
        print(f"{name}: {file_name} sha256 {digest}")
        metrics = old.get(name, {}).get("metrics", {})
        if args.measure:
            metrics = {
                "wta_bad3_percent": measure(network, data),
                "how": "winner-take-all on the raw cost with the border fix, match mask honoured; "
                "bad3 = % of valid GT pixels with |d - gt| > 3 (KITTI disp_occ, Middlebury "
                "disp0GT finite); command: python tools/convert_mccnn_weights.py --measure",
            }
        registry[name] = {
            "file": file_name,
            "sha256": digest,
            "config": network.config.to_dict(),
            "origin": {key: value for key, value in origin.items() if key != "training_options"},
            "metrics": metrics,
        }
    # Entries this tool does not make (trained MC-CNN + CRF bundles) are kept as they are.
    registry.update({key: value for key, value in old.items() if key not in registry})
    REGISTRY_FILE.write_text(
        json.dumps({"format": "crfstereo.weights-registry/1", "weights": registry}, indent=2) + "\n"
    )
    print(f"wrote {REGISTRY_FILE}")
    print("options stored in the Torch7 file:", json.dumps(stored_options, sort_keys=True))


if __name__ == "__main__":
    main()
