"""Benchmark: one DispNetCorr1D training step per network width and crop size.

    python benchmarks/bench_dispnet_step.py [--widths 0.25 0.5 1.0]
        [--crops 256x512 384x768] [--batch 1] [--repeats 3] [--threads N]
        [--output result.json]

A step is the forward of the six-scale network on a batch of random crops, the multi-scale L1
loss (:func:`crfstereo.dispnet.multiscale_loss`, default weights), backward and an Adam update,
as ``crfstereo train-dispnet`` runs it. Every (width, crop) runs in its own fresh worker
process, so its peak resident memory (``VmHWM``) belongs to that network alone; its time is the
median over ``--repeats`` steps after one untimed warm-up step. The input is a synthetic pair
(``crfstereo.data.synthetic``) with ground truth. After timing: the loss is finite and every
parameter got a finite gradient. The JSON records threads, versions, the load average and the
CPU's model and flags.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from _common import environment, memory_record, report, run_worker, status_kib


def _crop(text: str) -> tuple[int, int]:
    height, _, width = text.partition("x")
    return int(height), int(width)


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo.data.synthetic import SyntheticStereo
    from crfstereo.dispnet import DispNetConfig, DispNetCorr1D, multiscale_loss

    if args.threads:
        torch.set_num_threads(args.threads)
    height, width = _crop(args.crops[0])
    rss_before = status_kib("VmRSS")
    torch.manual_seed(0)
    model = DispNetCorr1D(DispNetConfig(width_multiplier=args.widths[0])).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    scenes = SyntheticStereo(num_samples=args.batch, height=height, width=width, max_disparity=160)
    samples = [scenes[index] for index in range(args.batch)]
    left = torch.stack([sample.left for sample in samples])
    right = torch.stack([sample.right for sample in samples])
    disparity = torch.stack([sample.disparity for sample in samples])
    valid = torch.stack([sample.valid_mask for sample in samples])

    def step() -> float:
        optimizer.zero_grad(set_to_none=True)
        loss, _ = multiscale_loss(model(left, right), disparity, valid)
        loss.backward()
        optimizer.step()
        return float(loss)

    start = time.perf_counter()
    step()
    warmup = time.perf_counter() - start
    times, losses = [], []
    for _ in range(args.repeats):
        start = time.perf_counter()
        losses.append(step())
        times.append(time.perf_counter() - start)
    gradients = [p.grad for p in model.parameters()]
    assert all(torch.isfinite(torch.tensor(losses))), losses
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in gradients)
    return {
        "width_multiplier": args.widths[0],
        "crop": [height, width],
        "batch": args.batch,
        "parameters": sum(p.numel() for p in model.parameters()),
        "warmup_step_s": warmup,
        "step_s": statistics.median(times),
        "step_times_s": times,
        "losses": losses,
        **memory_record(rss_before, status_kib("VmHWM")),
        **environment(torch, torch.device("cpu")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    parser.add_argument("--crops", nargs="+", default=["256x512", "384x768"])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--output", type=Path, help="also write the JSON here")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_worker(args)))
        return
    rows = []
    for crop in args.crops:
        for width in args.widths:
            arguments = ["--widths", str(width), "--crops", crop, "--batch", str(args.batch),
                         "--repeats", str(args.repeats)]  # fmt: skip
            if args.threads:
                arguments += ["--threads", str(args.threads)]
            row = run_worker(__file__, arguments)
            rows.append(row)
            print(
                f"width {width:g} crop {crop}: {row['step_s']:.2f} s/step, "
                f"peak {row['peak_rss_gib']:.2f} GiB, {row['parameters'] / 1e6:.2f} M parameters",
                file=sys.stderr,
                flush=True,
            )
    report({"benchmark": "dispnet_train_step", "rows": rows}, args.output)


if __name__ == "__main__":
    main()
