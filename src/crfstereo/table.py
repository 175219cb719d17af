"""The paper's Table 1 on any dataset: every pipeline, with and without post-processing.

``run_table`` runs the chosen rows on the same pairs and writes ``table.md``, ``table.csv``
(columns exactly ``pipeline, post, bad3, bad1, d1, epe, seconds``: means over the pairs),
``table.json`` (the means plus every pair's scores) and ``report.html`` (per pair: the left image,
each row's disparity and error maps and its scores; the CRF's compatibility heat map and kernel
weights when a CRF row ran: "learned" for a trained CRF, "initial" for the calibrated
settings). Pipelines are named as in the paper (e.g. ``MC-CNN–CRF–SGM``).
"""

from __future__ import annotations

import csv
import html
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from crfstereo.data.iteration import PAIR_ERRORS, PairFailure, describe_error, iter_samples
from crfstereo.errors import InputError
from crfstereo.pipeline import SUBPIXEL_PIPELINES, available_pipelines, build_pipeline

__all__ = ["TableRow", "TABLE_ROWS", "run_table", "TableResult", "CSV_COLUMNS"]

CSV_COLUMNS = ("pipeline", "post", "bad3", "bad1", "d1", "epe", "seconds")


@dataclass(frozen=True)
class TableRow:
    """One row: a paper name, the CLI pipeline behind it, post-processing on or off."""

    title: str
    pipeline: str
    post: bool

    @property
    def key(self) -> str:
        return f"{self.pipeline}{'+post' if self.post else ''}"


# The paper's rows (Table 1) plus the raw MC-CNN cost and two classical baselines.
TABLE_ROWS: tuple[TableRow, ...] = (
    TableRow("MC-CNN–WTA", "wta", False),
    TableRow("MC-CNN–SGM", "sgm", True),
    TableRow("MC-CNN–SGM", "sgm", False),
    TableRow("MC-CNN–CRF", "crf", True),
    TableRow("MC-CNN–CRF", "crf", False),
    TableRow("MC-CNN–CRF–SGM", "crf-sgm", True),
    TableRow("MC-CNN–CRF–SGM", "crf-sgm", False),
    TableRow("DispNetCorr1D", "dispnet", False),
    TableRow("StereoSGBM (OpenCV)", "opencv-sgbm", False),
    TableRow("Census–WTA", "census", False),
)


@dataclass
class TableResult:
    """Means per row and every pair's scores; ``rows[i]`` pairs with ``means[i]``."""

    rows: list[TableRow]
    means: list[dict[str, float]]
    pairs: list[dict[str, object]] = field(default_factory=list)
    # Pairs left out (unreadable, or refused by a pipeline), with the reason.
    failed: list[PairFailure] = field(default_factory=list)


def _select_rows(pipelines: Sequence[str] | None) -> list[TableRow]:
    available = [row for row in TABLE_ROWS if row.pipeline in available_pipelines()]
    if pipelines is None:
        return available
    unknown = sorted(set(pipelines) - {row.pipeline for row in TABLE_ROWS})
    if unknown:
        valid = ", ".join(dict.fromkeys(row.pipeline for row in TABLE_ROWS))
        raise InputError(f"unknown table pipeline(s) {', '.join(unknown)}; valid: {valid}")
    missing = sorted(set(pipelines) - set(available_pipelines()))
    if missing:
        raise InputError(
            f"pipeline(s) {', '.join(missing)} are not available in this installation; "
            f"available: {', '.join(available_pipelines())}"
        )
    return [row for row in TABLE_ROWS if row.pipeline in pipelines]


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in text).strip("_")


def run_table(
    dataset,
    *,
    output: str | Path,
    pipelines: Sequence[str] | None = None,
    max_disparity: int | None = None,
    progress: bool = True,
    device: str | None = None,
    weights: str | None = None,
    preset: str | None = None,
    dispnet_weights: str | None = None,
    subpixel: str | None = None,
) -> TableResult:
    """Run the table rows on every pair of ``dataset`` that has ground truth.

    Args:
        dataset: any crfstereo dataset (items are :class:`crfstereo.data.StereoSample`).
        output: folder for the Markdown, CSV, JSON and HTML files and the images.
        pipelines: CLI pipeline names to include (default: every available one).
        max_disparity: labels per pair; default the pair's own (Middlebury ``ndisp``), else 228.
        progress: show a progress bar.
        device: torch device (default: CUDA when available).
        weights: MC-CNN weights of the MC-CNN rows (default: each pipeline's).
        preset: SGM / post-processing preset (default: the one matching the weights).
        dispnet_weights: weights of the DispNetCorr1D row (default: the packaged network).
        subpixel: sub-pixel read-out of the CRF rows (``crfstereo.readout.SUBPIXEL_METHODS``;
            default: each CRF pipeline's own).
    """
    from tqdm.auto import tqdm

    from crfstereo.runtime.devices import resolve_device

    device = resolve_device(device)  # an unusable --device fails before any network loads
    rows = _select_rows(pipelines)
    if not rows:
        raise InputError("no table pipeline is available in this installation")
    output = Path(output)
    if output.is_file():
        raise InputError(
            f"expected an output folder at '{output}', got a file; fix by choosing another "
            "--output (missing folders are created)"
        )
    images = output / "images"
    images.mkdir(parents=True, exist_ok=True)
    built = {
        row.key: build_pipeline(
            row.pipeline,
            weights=dispnet_weights if row.pipeline == "dispnet" else weights,
            preset=preset,
            post=row.post,
            **({"subpixel": subpixel} if subpixel and row.pipeline in SUBPIXEL_PIPELINES else {}),
        )
        for row in rows
    }
    per_row: dict[str, list[dict[str, float]]] = {row.key: [] for row in rows}
    pairs: list[dict[str, object]] = []
    failed: list[PairFailure] = []
    eth3d = bool(getattr(dataset, "eth3d_metrics", False))  # ETH3D's own metrics, per pair
    bar = tqdm(total=len(dataset), disable=not progress, desc="table", unit="pair")
    for name, sample, failure in iter_samples(dataset):
        if failure is None and sample.disparity is not None:
            try:
                pair_entry, maps = _run_pair(
                    sample, rows, built, max_disparity, device, bar, eth3d=eth3d
                )
            except PAIR_ERRORS as error:
                failure = PairFailure(name, describe_error(error))
            else:
                # Scores and images are kept only when every row ran, so all rows average
                # over the same pairs.
                _save_pair_images(images, sample, rows, maps, int(pair_entry["max_disparity"]))
                for row in rows:
                    per_row[row.key].append(pair_entry["rows"][row.key])
                pairs.append(pair_entry)
        if failure is not None:
            failed.append(failure)
        bar.update(1)
    bar.close()
    if not pairs:
        if failed:
            reasons = "; ".join(f"{failure.name}: {failure.reason}" for failure in failed[:3])
            raise InputError(f"no pair could be run ({len(failed)} failed: {reasons})")
        raise InputError("the dataset has no pairs with ground truth; the table needs them")
    means = [
        {
            key: float(np.mean([scores[key] for scores in per_row[row.key]]))
            for key in CSV_COLUMNS[2:]
        }
        for row in rows
    ]
    result = TableResult(rows=rows, means=means, pairs=pairs, failed=failed)
    _write_crf_figures(built.values(), images)
    _write_outputs(result, output)
    return result


def _run_pair(sample, rows, built, max_disparity, device, bar, *, eth3d: bool = False):
    """Every row on one pair -> ``(pair entry with scores, {row key: disparity})``; ``eth3d``
    adds ETH3D's own metrics to each row's scores."""
    from crfstereo.metrics import disparity_metrics
    from crfstereo.predict import predict_disparity

    labels = max_disparity or sample.max_disparity or 228
    labels = min(labels, sample.left.shape[-1] - 1)
    truth = sample.disparity[0].numpy()
    valid = sample.valid_mask[0].numpy()
    pair_entry: dict[str, object] = {"name": sample.name, "max_disparity": labels, "rows": {}}
    maps = {}
    for row in rows:
        bar.set_postfix_str(f"{sample.name} {row.key}")
        start = time.perf_counter()
        disparity = predict_disparity(
            built[row.key], sample.left[None], sample.right[None], labels, device=device
        )[0, 0].numpy()
        seconds = time.perf_counter() - start
        metrics = disparity_metrics(disparity, truth, valid, max_disparity=labels)
        pair_entry["rows"][row.key] = {
            "bad3": metrics.bad3,
            "bad1": metrics.bad1,
            "d1": metrics.d1,
            "epe": metrics.epe,
            "seconds": seconds,
        }
        if eth3d:
            from crfstereo.metrics import eth3d_metrics

            nonoccluded = sample.nonoccluded_mask
            pair_entry["rows"][row.key]["eth3d"] = eth3d_metrics(
                disparity,
                truth,
                valid,
                nonoccluded_mask=None if nonoccluded is None else nonoccluded[0].numpy(),
                max_disparity=labels,
            )
        maps[row.key] = disparity
    return pair_entry, maps


def _save_pair_images(images: Path, sample, rows, maps, labels: int) -> None:
    from crfstereo.visualize import colorize_disparity, error_map, save_png

    slug = _slug(sample.name)
    truth = sample.disparity[0].numpy()
    valid = sample.valid_mask[0].numpy()
    save_png(images / f"{slug}_left.png", _to_rgb(sample.left))
    for row in rows:
        disparity = maps[row.key]
        save_png(
            images / f"{slug}_{_slug(row.key)}_disparity.png",
            colorize_disparity(disparity, max_disparity=labels),
        )
        save_png(images / f"{slug}_{_slug(row.key)}_error.png", error_map(disparity, truth, valid))


def _crf_of(pipeline) -> tuple[torch.nn.Module, str] | None:
    """The MeanFieldCRF a pipeline ran, with "learned" or "initial" (calibrated config)."""
    regularizer = getattr(pipeline, "regularizer", None)
    holder = getattr(regularizer, "crf", None)
    if holder is None:
        return None
    if hasattr(holder, "crfs"):  # calibrated settings, built per label count
        crfs = list(holder.crfs.values())
        return (max(crfs, key=lambda crf: crf.num_labels), "initial") if crfs else None
    return (holder.crf, "learned") if hasattr(holder, "crf") else None


def _write_crf_figures(pipelines, images: Path) -> None:
    from crfstereo.plots import crf_figures

    for pipeline in pipelines:
        found = _crf_of(pipeline)
        if found is not None:
            crf_figures(found[0], images, label=found[1])
            return


def _to_rgb(image: torch.Tensor) -> np.ndarray:
    # (3, H, W) float [0, 1] -> (H, W, 3) uint8
    return (image.permute(1, 2, 0).clamp(0, 1) * 255).round().byte().numpy()


def _write_outputs(result: TableResult, output: Path) -> None:
    records = [
        {"pipeline": row.title, "post": "yes" if row.post else "no", **mean}
        for row, mean in zip(result.rows, result.means, strict=True)
    ]
    with open(output / "table.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for record in records:
            writer.writerow({key: record[key] for key in CSV_COLUMNS})
    (output / "table.json").write_text(
        json.dumps(
            {
                "rows": records,
                "pairs": result.pairs,
                "failed": [asdict(failure) for failure in result.failed],
                "cli": [asdict(row) for row in result.rows],
            },
            indent=2,
        )
    )
    lines = [
        f"Average over {len(result.pairs)} pairs (percent; EPE in px; seconds per pair).",
        "",
        "| pipeline | post | bad3 | bad1 | D1 | EPE | seconds |",
        "|---|---|---|---|---|---|---|",
    ]
    for record in records:
        lines.append(
            "| {pipeline} | {post} | {bad3:.2f} | {bad1:.2f} | {d1:.2f} | {epe:.3f} | "
            "{seconds:.1f} |".format(**record)
        )
    if result.failed:
        lines += ["", f"Failed and not counted ({len(result.failed)}):"]
        lines += [f"- {failure.name}: {failure.reason}" for failure in result.failed]
    (output / "table.md").write_text("\n".join(lines) + "\n")
    _write_html(result, records, output)


def _write_html(result: TableResult, records: list[dict[str, object]], output: Path) -> None:
    head = "".join(f"<th>{html.escape(column)}</th>" for column in CSV_COLUMNS)
    body = "".join(
        "<tr>" + "".join(f"<td>{_format(record[column])}</td>" for column in CSV_COLUMNS) + "</tr>"
        for record in records
    )
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>crfstereo table</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}"
        "figure{display:inline-block;margin:4px;text-align:center}"
        "img{max-width:360px}img.figure{max-width:640px}table.pair td{padding:2px}"
        "td.name{text-align:left;"
        "white-space:nowrap}</style></head><body>",
        "<h1>Disparity pipelines</h1>",
        f"<p>Mean over {len(result.pairs)} pairs; errors in percent, EPE in pixels.</p>",
        f"<table><tr>{head}</tr>{body}</table>",
    ]
    mu_image = output / "images" / "compatibility.png"
    if mu_image.is_file():
        parts.append(
            "<h2>The CRF's compatibility μ and kernel weights</h2>"
            "<img class='figure' src='images/compatibility.png'> "
            "<img class='figure' src='images/kernel_weights.png'>"
        )
    for pair in result.pairs:
        slug = _slug(str(pair["name"]))
        parts.append(f"<h2>{html.escape(str(pair['name']))}</h2>")
        parts.append(
            f"<figure><img src='images/{slug}_left.png'><figcaption>left image"
            "</figcaption></figure>"
        )
        parts.append("<table class='pair'><tr><th>pipeline</th><th>disparity</th><th>error"
                     "</th></tr>")  # fmt: skip
        for row in result.rows:
            scores = pair["rows"][row.key]
            label = html.escape(f"{row.title} ({'post' if row.post else 'no post'})")
            numbers = f"bad3 {scores['bad3']:.2f} %<br>bad1 {scores['bad1']:.2f} %"
            cells = "".join(
                f"<td><img src='images/{slug}_{_slug(row.key)}_{kind}.png' alt='{kind}'></td>"
                for kind in ("disparity", "error")
            )
            parts.append(f"<tr><td class='name'>{label}<br>{numbers}</td>{cells}</tr>")
        parts.append("</table>")
    parts.append("</body></html>")
    (output / "report.html").write_text("\n".join(parts))


def _format(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.2f}"
    return html.escape(str(value))
