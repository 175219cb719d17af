"""Benchmark: one end-to-end training step of MC-CNN + dense CRF on a crop.

    python benchmarks/bench_train_step.py [--height 256 --width 512 --labels 228]
        [--stage crf|joint] [--compatibility full|toeplitz] [--bilateral-filter NAME]
        [--repeats 3] [--threads N]
        [--device cpu|cuda] [--engine auto|numba|torch] [--loss-engine auto|numba|torch]
        [--ab band|pool|loss] [--reuse-memory] [--output result.json]

A step is forward (descriptors, cost volume, 5 mean-field iterations), the PL loss with the
entropy penalty, backward and an Adagrad update, exactly as ``crfstereo train`` runs it
(``crf``: MC-CNN frozen, the paper's stage 1; ``joint``: both). The input is a synthetic pair
with real occlusions and ground truth, so the appearance lattice is that of a textured scene.
The measurement runs in a fresh subprocess: its peak resident memory (``VmHWM``) belongs to
this work alone. Times are medians over ``--repeats`` steps after one warm-up step (its time,
``warmup_step_s``, includes loading or compiling the Numba kernels); threads,
versions and the load average are recorded. After timing: the loss is finite, every trainable
parameter got a finite gradient, and the step changed the CRF parameters.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import (
    add_reuse_memory_argument,
    environment,
    memory_record,
    run_benchmark,
    status_kib,
)

_CHANGES = ("band", "pool", "loss")


def _alternate(args: argparse.Namespace, step) -> dict:
    """``--repeats`` rounds of (change off, change on): per setting an untimed step (it settles
    the pool or the caches), then a timed one; medians and their ratio. Off: ``band`` the dense
    GEMMs (no band counts as narrow), ``pool`` a pool that keeps nothing, ``loss`` the composite
    loss."""
    from crfstereo.crf import _mean_field_numba as fused

    defaults = (fused.MAX_BAND, fused.POOL.limit_bytes, args.loss_engine)

    def switch(on: bool) -> None:
        widest, limit, engine = defaults
        if args.ab == "band":
            fused.MAX_BAND = widest if on else 0
        elif args.ab == "pool":
            fused.POOL.clear()
            fused.POOL.limit_bytes = limit if on else 0
        else:
            args.loss_engine = engine if on else "torch"

    times = {"off_step_s": [], "on_step_s": []}
    for _ in range(args.repeats):
        for key, on in (("off_step_s", False), ("on_step_s", True)):
            switch(on)
            step()
            times[key].append(step()[1]["step_s"])
    switch(True)
    off, on = (statistics.median(times[key]) for key in ("off_step_s", "on_step_s"))
    return {"change": args.ab, **times, "on_over_off": on / off}


def _worker(args: argparse.Namespace) -> dict:
    import torch

    from crfstereo.cost import load_mccnn
    from crfstereo.data.synthetic import make_synthetic_pair
    from crfstereo.losses import disparity_distribution_loss_from_logits
    from crfstereo.pipeline import load_crf_config
    from crfstereo.runtime import reuse_freed_memory, set_num_threads
    from crfstereo.training.crf import StereoCRFNet

    reuse_memory = reuse_freed_memory() if args.reuse_memory else False
    set_num_threads(args.threads)
    device = torch.device(args.device)
    pair = make_synthetic_pair(
        height=args.height, width=args.width, max_disparity=min(args.labels, 160), seed=0
    )
    left = torch.from_numpy(pair.left).permute(2, 0, 1)[None].float().to(device)
    right = torch.from_numpy(pair.right).permute(2, 0, 1)[None].float().to(device)
    truth = torch.from_numpy(pair.disparity)[None, None].float().to(device)
    valid = torch.from_numpy(pair.nonoccluded_mask)[None, None].to(device)
    from dataclasses import replace

    config = replace(load_crf_config(None), compatibility=args.compatibility, engine=args.engine)
    if args.bilateral_filter is not None:
        config = replace(config, bilateral_filter=args.bilateral_filter)
    model = StereoCRFNet(load_mccnn("mccnn-fast-kitti2012"), config, args.labels).to(device)
    for parameter in model.network.parameters():
        parameter.requires_grad_(args.stage == "joint")
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adagrad(trainable, lr=0.01)

    def synchronize() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    def step() -> tuple[float, dict[str, float]]:
        timings = {}
        start = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        logits, match_mask = model(left, right)
        loss = disparity_distribution_loss_from_logits(
            logits, truth, valid, kind="pl", entropy_weight=0.1, match_mask=match_mask,
            engine=args.loss_engine,
        )  # fmt: skip
        synchronize()
        timings["forward_s"] = time.perf_counter() - start
        middle = time.perf_counter()
        loss.backward()
        optimizer.step()
        synchronize()
        timings["backward_and_update_s"] = time.perf_counter() - middle
        timings["step_s"] = time.perf_counter() - start
        return float(loss), timings

    rss_before_kib = status_kib("VmRSS")
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    warmup = time.perf_counter()
    step()  # warm-up: loads (or, with an empty Numba cache, compiles) the kernels
    warmup_s = time.perf_counter() - warmup
    ab = _alternate(args, step) if args.ab else None
    samples = [step()[1] for _ in range(args.repeats)]
    peak_kib = status_kib("VmHWM")
    # Correctness after timing.
    before = [p.detach().clone() for p in model.crf.parameters()]
    loss, _ = step()
    assert torch.isfinite(torch.tensor(loss)), loss
    for name, parameter in model.named_parameters():
        if parameter.requires_grad:
            assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
    changed = any(
        not torch.equal(old, new.detach())
        for old, new in zip(before, model.crf.parameters(), strict=True)
    )
    assert changed, "the update left every CRF parameter unchanged"
    result = {
        "benchmark": "mccnn_crf_training_step",
        "shape": {"height": args.height, "width": args.width, "labels": args.labels},
        "stage": args.stage,
        "compatibility": args.compatibility,
        "bilateral_filter": config.bilateral_filter,
        "engine": args.engine,
        "loss_engine": args.loss_engine,
        "trainable_parameters": sum(p.numel() for p in trainable),
        "device": str(device),
        "repeats": args.repeats,
        "reuse_memory": reuse_memory,
        "median_s": {key: statistics.median(s[key] for s in samples) for key in samples[0]},
        "min_s": {key: min(s[key] for s in samples) for key in samples[0]},
        "warmup_step_s": warmup_s,
        "ab": ab,
        "final_loss": loss,
        **memory_record(rss_before_kib, peak_kib),
        **environment(torch, device),
        "correctness_checks": "finite loss, finite gradients, CRF parameters updated",
    }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--labels", type=int, default=228)
    parser.add_argument("--stage", choices=["crf", "joint"], default="crf")
    parser.add_argument("--compatibility", choices=["full", "toeplitz"], default="full")
    parser.add_argument(
        "--bilateral-filter",
        help="appearance filter (default: the packaged CRF's, permutohedral; "
        "permutohedral-fp16 for float16 buffers)",
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--threads", type=int, help="torch and Numba threads (default: the cores we may use)"
    )
    parser.add_argument(
        "--engine", choices=["auto", "numba", "torch"], default="auto", help="lattice engine"
    )
    parser.add_argument(
        "--ab",
        choices=_CHANGES,
        help="also time steps alternating with one change off and on, in this process: band (the "
        "label-difference mu by its diagonals, with --compatibility toeplitz, vs the dense "
        "GEMMs), pool (the fused Function's buffer pool), loss (the fused loss vs the composite); "
        "each timed step follows an untimed one with the same setting ('ab' in the JSON)",
    )
    parser.add_argument(
        "--loss-engine",
        choices=["auto", "numba", "torch"],
        default="auto",
        help="the loss's engine (disparity_distribution_loss_from_logits; auto as crfstereo train)",
    )
    add_reuse_memory_argument(parser)
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
