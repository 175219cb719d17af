"""Compare the CRF pipelines' sub-pixel read-outs on the dev validation pairs, from a cache.

For each pair the expensive parts run once and are cached (default ``/tmp/crfstereo-readout``,
never the repository): the MC-CNN cost of both views, the dense CRF's ``log Q`` of both views and
SGM's aggregation of ``-Q`` (MC-CNN–CRF–SGM) and of the MC-CNN cost (the ``"sgm-window"``
read-out, left view). Every read-out of ``crfstereo.readout`` is then
scored from the cache for ``crf`` and ``crf-sgm``, with and without MC-CNN's post-processing, and
with post-processing after each of its last three steps (subpixel, 5x5 median, thresholded
Gaussian) to see what the filters do to bad1. The volumes are exactly those the pipelines build
(``build_pipeline``'s cost stage and CRF), so the "parabola" rows equal ``crfstereo table``'s.

    python tools/readout_dev.py --sets kitti2015-val kitti2012-val flyingthings3d-val \
        --output runs/readout/readouts.json

Also reports, per pair, "label bad1": the percent of pixels whose *integer* label is 1.5 px or
more from the ground truth, which no refinement of at most +-0.5 px can bring within 1 px.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from crfstereo.cost.mccnn import normalize_grey
from crfstereo.data import build_dataset
from crfstereo.metrics import disparity_metrics
from crfstereo.pipeline import build_pipeline, default_preset
from crfstereo.postprocess.chain import mccnn_stereo_method
from crfstereo.postprocess.presets import get_preset
from crfstereo.readout import refine_subpixel, winner_take_all
from crfstereo.sgm import semi_global_matching

DATA = Path(
    os.environ.get("CRFSTEREO_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)
# name -> (dataset, root, options, preset or None (by weights), labels)
SETS = {
    "kitti2015-val": ("kitti2015", "kitti2015", {"split": "val"}, "kitti2015-fast", 228),
    "kitti2012-val": ("kitti2012", "kitti2012", {"split": "val"}, None, 228),
    "flyingthings3d-val": ("flyingthings3d", "flyingthings3d", {"split": "val"}, None, 256),
    "synthetic-val": ("synthetic", None, {"num_samples": 1}, None, 64),
}
# (label, method, radius)
READOUTS = [
    ("none", "none", 1),
    ("parabola", "parabola", 1),
    ("cost-parabola", "cost-parabola", 1),
    ("q-parabola", "q-parabola", 1),
    ("expectation k=1", "expectation", 1),
    ("expectation k=2", "expectation", 2),
    ("expectation k=3", "expectation", 3),
    ("sgm-window k=1", "sgm-window", 1),
    ("sgm-window k=2", "sgm-window", 2),
]


def _stem(sample, labels: int, weights: str | None, crf_config: str | None) -> str:
    tag = "" if crf_config is None else "_" + Path(crf_config).stem
    return sample.name.replace("/", "_") + f"_{labels}_{weights or 'default'}{tag}"


def _volumes(sample, labels, weights, preset_name, cache: Path, crf_config, with_sgm: bool):
    path = cache / (_stem(sample, labels, weights, crf_config) + ".pt")
    if path.is_file():
        return torch.load(path, weights_only=True)
    pipeline = build_pipeline("crf", weights=weights, preset=preset_name, post=True)
    if crf_config is not None:  # the calibrated (untrained) CRF with these settings
        from crfstereo.pipeline import _LazyCRF, load_crf_config

        pipeline.regularizer.crf = _LazyCRF(load_crf_config(crf_config))
    left, right = sample.left[None], sample.right[None]
    start = time.perf_counter()
    with torch.inference_mode():
        volume = pipeline.cost.forward(left, right, labels)
        crf = pipeline.regularizer.crf
        log_q = torch.log_softmax(crf(-volume.cost, left, volume.match_mask).logits, 1)
        log_q_right = torch.log_softmax(
            crf(-volume.right_cost, right, volume.right_match_mask).logits, 1
        )
        crf_seconds = time.perf_counter() - start
        preset = get_preset(preset_name)
        greys = normalize_grey(left), normalize_grey(right)
        sgm = [None, None]
        sgm = (
            sgm
            if not with_sgm
            else [
                semi_global_matching(
                    -lq.exp().contiguous(),
                    penalties=preset.sgm_penalties(),
                    match_mask=mask,
                    left_grey=greys[0],
                    right_grey=greys[1],
                    directions=4,
                    reference=reference,
                )
                for lq, mask, reference in (
                    (log_q, volume.match_mask, "left"),
                    (log_q_right, volume.right_match_mask, "right"),
                )
            ]
        )
    entry = {
        "cost": volume.cost.contiguous(),
        "right_cost": volume.right_cost.contiguous(),
        "match_mask": volume.match_mask.expand_as(volume.cost).contiguous(),
        "right_match_mask": volume.right_match_mask.expand_as(volume.cost).contiguous(),
        "log_q": log_q.contiguous(),
        "log_q_right": log_q_right.contiguous(),
        **({"sgm": sgm[0].contiguous(), "sgm_right": sgm[1].contiguous()} if with_sgm else {}),
        "seconds": torch.tensor([crf_seconds, time.perf_counter() - start]),
    }
    torch.save(entry, path)
    return entry


def _sgm_of_cost(v, sample, preset_name: str, path: Path):
    if path.is_file():
        return torch.load(path, weights_only=True)
    preset = get_preset(preset_name)
    aggregated = semi_global_matching(
        v["cost"],
        penalties=preset.sgm_penalties(),
        match_mask=v["match_mask"],
        left_grey=normalize_grey(sample.left[None]),
        right_grey=normalize_grey(sample.right[None]),
        directions=4,
        reference="left",
    ).contiguous()
    torch.save(aggregated, path)
    return aggregated


def _score(disparity, truth, valid, labels):
    m = disparity_metrics(disparity[0, 0].numpy(), truth, valid, max_disparity=labels)
    return {"bad1": m.bad1, "bad3": m.bad3, "epe": m.epe}


def evaluate_pair(sample, labels, weights, preset_name, cache, crf_config=None, pipelines=None):
    pipelines = pipelines or ("crf", "crf-sgm")
    v = _volumes(
        sample, labels, weights, preset_name, cache, crf_config, with_sgm="crf-sgm" in pipelines
    )
    stem = _stem(sample, labels, weights, crf_config)
    aggregated = _sgm_of_cost(v, sample, preset_name, cache / f"{stem}_sgmraw.pt")
    truth = sample.disparity[0].numpy()
    valid = sample.valid_mask[0].numpy()
    greys = normalize_grey(sample.left[None]), normalize_grey(sample.right[None])
    q = v["log_q"].exp()
    mask, right_mask = v["match_mask"], v["right_match_mask"]
    negative_log_q = (-v["log_q"]).clamp(max=69.0)
    negative_log_q_right = (-v["log_q_right"]).clamp(max=69.0)
    results = {}
    runs = [("crf", negative_log_q, negative_log_q_right)]
    if "crf-sgm" in pipelines:
        runs.append(("crf-sgm", v["sgm"], v["sgm_right"]))
    for pipeline, left_cost, right_cost in runs:
        integer = winner_take_all(left_cost, mask)
        label_error = (integer[0, 0].numpy() - truth)[valid]
        results[f"{pipeline} label bad1.5"] = float(100 * (abs(label_error) >= 1.5).mean())
        for label, method, radius in READOUTS:

            def refine(disparity, cost, match_mask, method=method, radius=radius):
                return refine_subpixel(
                    disparity,
                    method,
                    cost=cost,
                    match_mask=match_mask,
                    data_cost=v["cost"],
                    marginals=q,
                    aggregated_cost=aggregated,
                    radius=radius,
                )

            start = time.perf_counter()
            results[f"{pipeline} no-post {label}"] = _score(
                refine(integer, left_cost, mask), truth, valid, labels
            )
            result = mccnn_stereo_method(
                left_cost,
                right_cost,
                mask,
                right_mask,
                *greys,
                preset=preset_name,
                post=True,
                sgm=False,
                subpixel=refine,
            )
            for stage in ("subpixel", "median", "disparity"):
                name = {"disparity": "post"}.get(stage, f"post until {stage}")
                results[f"{pipeline} {name} {label}"] = _score(
                    getattr(result, stage), truth, valid, labels
                )
            print(
                f"  {pipeline} {label}: no-post {results[f'{pipeline} no-post {label}']}, post "
                f"{results[f'{pipeline} post {label}']} ({time.perf_counter() - start:.0f} s)",
                flush=True,
            )
    results["seconds"] = v["seconds"].tolist()
    return results


SETTINGS = ("no-post", "post until subpixel", "post until median", "post")


def markdown(everything: dict) -> str:
    """The comparison as Markdown: one table per pipeline, bad1 / bad3 per pair and setting."""
    pairs = [key for key in everything if key != "command"]
    lines = []
    for pipeline in ("crf", "crf-sgm"):
        head = " | ".join(f"{pair.split()[0]} {setting}" for pair in pairs for setting in SETTINGS)
        lines += [f"**{pipeline}** (bad1 / bad3, %)", "", f"| read-out | {head} |"]
        lines.append("|---" * (1 + len(SETTINGS) * len(pairs)) + "|")
        if not any(key.startswith(f"{pipeline} ") for key in everything[pairs[0]]):
            continue
        for label, _, _ in READOUTS:
            cells = []
            for pair in pairs:
                for setting in SETTINGS:
                    value = everything[pair].get(f"{pipeline} {setting} {label}")
                    cells.append(
                        "–" if value is None else f"{value['bad1']:.2f} / {value['bad3']:.2f}"
                    )
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        labels = " | ".join(f"{everything[pair][f'{pipeline} label bad1.5']:.2f}" for pair in pairs)
        names = ", ".join(pair.split()[0] for pair in pairs)
        lines += ["", f"Integer labels >= 1.5 px off ({names}): {labels} %", ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    parser.add_argument("--weights", default=None, help="default: the crf pipelines' own")
    parser.add_argument("--cache", default="/tmp/crfstereo-readout")
    parser.add_argument("--output", default="runs/readout/readouts.json")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--crf-config", help="run the calibrated CRF with this config JSON (MC-CNN --weights)"
    )
    parser.add_argument("--pipelines", nargs="+", default=["crf", "crf-sgm"])
    parser.add_argument("--report-only", action="store_true", help="rewrite the .md from JSON")
    args = parser.parse_args()
    output = Path(args.output)
    if args.report_only:
        output.with_suffix(".md").write_text(markdown(json.loads(output.read_text())))
        return
    torch.set_num_threads(args.threads)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    output.parent.mkdir(parents=True, exist_ok=True)
    everything = json.loads(output.read_text()) if output.is_file() else {}
    everything["command"] = "python tools/readout_dev.py " + " ".join(sys.argv[1:])
    for name in args.sets:
        dataset_name, root, options, preset, labels = SETS[name]
        dataset = build_dataset(dataset_name, None if root is None else DATA / root, **options)
        preset = preset or default_preset(args.weights or "mccnn-fast-kitti2012")
        for index in range(len(dataset)):
            sample = dataset[index]
            print(f"== {name} {sample.name} ({labels} labels, preset {preset})", flush=True)
            with torch.inference_mode():
                everything[f"{name} {sample.name}"] = evaluate_pair(
                    sample, labels, args.weights, preset, cache, args.crf_config, args.pipelines
                )
            output.write_text(json.dumps(everything, indent=1) + "\n")
    output.with_suffix(".md").write_text(markdown(everything))


if __name__ == "__main__":
    main()
