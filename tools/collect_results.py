"""Collect docs/results/*.json (written by tools/dev_results.sh) into one Markdown summary.

    python tools/collect_results.py > docs/results/summary.md

One row per pipeline and post setting, one bad3 / bad1 column pair per dev dataset (means over
the dataset's pairs, percent).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
# File suffix -> row label: a CRF trained end to end (tools/train_crf_dev.py, its own MC-CNN, the
# KITTI one), and the calibrated CRF run with the KITTI MC-CNN on Middlebury (the control for it).
LABELS = {"-crf-trained": " (trained)", "-crf-kittinet": " (KITTI net)"}


def main() -> None:
    tables = {}
    for path in sorted(RESULTS.glob("*.json")):
        payload = json.loads(path.read_text())
        rows = payload.get("rows") if isinstance(payload, dict) else None
        if not rows or not isinstance(rows, list) or "pipeline" not in rows[0]:
            continue  # not a `crfstereo table` file (the read-out and pseudo-label studies')
        name, label = path.stem, ""
        for suffix, tag in LABELS.items():
            if name.endswith(suffix):
                name, label = name.removesuffix(suffix), tag
        for suffix in ("-baselines", "-crf", "-dispnet"):
            name = name.removesuffix(suffix)
        tables.setdefault(name, {})
        for row in payload["rows"]:
            tables[name][(row["pipeline"] + label, row["post"])] = row
    datasets = list(tables)
    rows = []
    for table in tables.values():
        for key in table:
            if key not in rows:
                rows.append(key)
    order = [
        "MC-CNN–WTA",
        "MC-CNN–SGM",
        "MC-CNN–CRF",
        "MC-CNN–CRF (KITTI net)",
        "MC-CNN–CRF (trained)",
        "MC-CNN–CRF–SGM",
        "MC-CNN–CRF–SGM (KITTI net)",
        "MC-CNN–CRF–SGM (trained)",
        "DispNetCorr1D",
    ]
    rows.sort(
        key=lambda key: (order.index(key[0]) if key[0] in order else len(order), key[1] == "no")
    )
    out = sys.stdout
    out.write("| pipeline | post | " + " | ".join(f"{d} bad3 / bad1" for d in datasets) + " |\n")
    out.write("|---|---|" + "---|" * len(datasets) + "\n")
    for pipeline, post in rows:
        cells = []
        for dataset in datasets:
            row = tables[dataset].get((pipeline, post))
            cells.append("–" if row is None else f"{row['bad3']:.2f} / {row['bad1']:.2f}")
        out.write(f"| {pipeline} | {post} | " + " | ".join(cells) + " |\n")


if __name__ == "__main__":
    main()
