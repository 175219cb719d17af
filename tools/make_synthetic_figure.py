"""Draw four synthetic stereo pairs (left, right, disparity, occlusion mask) into a PNG.

Usage (from the repository root):

    .venv/bin/python tools/make_synthetic_figure.py --output docs/images/synthetic_samples.png
    .venv/bin/python tools/make_synthetic_figure.py --road --output docs/images/synthetic_road.png

``--road`` draws road scenes with photo textures (the scikit-image photos, plus the images of
``--photo-roots`` folders if given; keep data-set photos out of figures that are committed), the
last one with ``view_differences=True, max_blur_sigma=0.8``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from crfstereo.data.synthetic import SyntheticStereo  # noqa: E402
from crfstereo.visualize import colorize_disparity  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("docs/images/synthetic_samples.png"))
    parser.add_argument("--height", type=int, default=216)
    parser.add_argument("--width", type=int, default=384)
    parser.add_argument("--max-disparity", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--road", action="store_true", help="road layout, photo textures")
    parser.add_argument("--photo-roots", nargs="*", default=[], help="extra photo folders")
    arguments = parser.parse_args()

    size = {
        "height": arguments.height,
        "width": arguments.width,
        "max_disparity": arguments.max_disparity,
        "seed": arguments.seed,
    }
    if arguments.road:
        road = {"layout": "road", "textures": "photo", "photo_roots": arguments.photo_roots}
        clean = SyntheticStereo(num_samples=3, **size, **road)
        degraded = SyntheticStereo(
            num_samples=4, view_differences=True, max_blur_sigma=0.8, **size, **road
        )
        label = "road, photo textures"
        rows = [(clean[index], label) for index in range(3)]
        rows.append((degraded[3], f"{label}\nview differences, blur <= 0.8"))
    else:
        clean = SyntheticStereo(num_samples=3, **size)
        degraded = SyntheticStereo(num_samples=4, photometric=True, noise_std=0.02, **size)
        rows = [(clean[index], "clean") for index in range(3)]
        rows.append((degraded[3], "photometric + noise 0.02"))

    figure, axes = plt.subplots(len(rows), 4, figsize=(16, 2.35 * len(rows) + 0.4), dpi=80)
    titles = [
        "left",
        "right",
        f"disparity (0 to {arguments.max_disparity - 1} px)",
        "non-occluded mask (black = occluded)",
    ]
    for row, (sample, label) in enumerate(rows):
        panels = [
            sample.left.permute(1, 2, 0).numpy(),
            sample.right.permute(1, 2, 0).numpy(),
            colorize_disparity(sample.disparity, max_disparity=arguments.max_disparity - 1),
            sample.nonoccluded_mask[0].numpy(),
        ]
        for column, panel in enumerate(panels):
            axis = axes[row, column]
            axis.imshow(panel, cmap="gray" if column == 3 else None, interpolation="nearest")
            axis.set_xticks([])
            axis.set_yticks([])
            if row == 0:
                axis.set_title(titles[column], fontsize=11)
        axes[row, 0].set_ylabel(f"{sample.name}\n{label}", fontsize=9)
    figure.suptitle(
        f"crfstereo.data.SyntheticStereo: {arguments.height} x {arguments.width}, "
        f"max_disparity {arguments.max_disparity}, seed {arguments.seed}",
        fontsize=12,
    )
    figure.tight_layout()
    arguments.output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(arguments.output)
    print(f"wrote {arguments.output}")


if __name__ == "__main__":
    main()
