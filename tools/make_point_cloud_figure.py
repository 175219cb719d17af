"""Render the demo pair's point cloud from an oblique viewpoint into a PNG (matplotlib only).

Usage (from the repository root):

    .venv/bin/python tools/make_point_cloud_figure.py --output docs/images/point-cloud.png

Runs ``--pipeline`` (default ``crf``, the demo's main pipeline, with the demo's weights) on
skimage's Middlebury 2014 Motorcycle pair, turns the disparity into points of the left camera
with the pair's calibration (``crfstereo.demo.DEMO_CALIBRATION``) and draws every
``--step``-th pixel's point in its colour. ``--ply`` also writes the cloud.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from crfstereo.demo import DEMO_CALIBRATION, DEMO_MAX_DISPARITY, DemoConfig, embedded_pair  # noqa: E402
from crfstereo.depth import POINT_CLOUD_FRAME, disparity_to_points  # noqa: E402
from crfstereo.io import write_ply  # noqa: E402
from crfstereo.pipeline import build_pipeline  # noqa: E402
from crfstereo.predict import array_to_batch, predict_disparity  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("docs/images/point-cloud.png"))
    parser.add_argument("--pipeline", default="crf")
    parser.add_argument("--step", type=int, default=2, help="draw every N-th row and column")
    parser.add_argument("--ply", type=Path, help="also write the cloud here")
    args = parser.parse_args()

    left, right, _, _ = embedded_pair()
    pipeline = build_pipeline(args.pipeline, weights=DemoConfig().weights)
    disparity = predict_disparity(
        pipeline, array_to_batch(left), array_to_batch(right), DEMO_MAX_DISPARITY
    )[0, 0].numpy()
    cloud = disparity_to_points(disparity, DEMO_CALIBRATION, left)
    if args.ply is not None:
        write_ply(args.ply, cloud.points, cloud.colors, comment=POINT_CLOUD_FRAME)
    keep = (cloud.rows % args.step == 0) & (cloud.columns % args.step == 0)
    x, y, z = cloud.points[keep].T
    # Camera frame (x right, y down, z forward) -> plot axes (x, z forward, -y up).
    figure = plt.figure(figsize=(9, 6.5), dpi=110)
    axes = figure.add_subplot(projection="3d")
    axes.scatter(
        x, z, -y, c=cloud.colors[keep] / 255.0, s=3.0, marker=".", linewidths=0, depthshade=False
    )
    axes.set_box_aspect((np.ptp(x), np.ptp(z), np.ptp(y)))
    axes.view_init(elev=14, azim=-66)
    axes.set_xlabel("x (m)")
    axes.set_ylabel("z, depth (m)")
    axes.set_zlabel("-y (m)")
    axes.set_title(
        f"Middlebury 2014 Motorcycle (skimage), {args.pipeline} pipeline: "
        f"{keep.sum()} of {len(cloud.points)} points"
    )
    figure.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.output)
    print(f"wrote {args.output} ({keep.sum()} points drawn, depth {z.min():.2f}..{z.max():.2f} m)")


if __name__ == "__main__":
    main()
