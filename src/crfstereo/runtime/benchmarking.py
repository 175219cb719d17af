"""Measuring the pipelines: per-stage times and peak memory of one pair
(``crfstereo bench pipeline``), and a CPU-bound competing load that benchmarks can start beside
themselves (``--competing-load N``) to measure a busy machine.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "benchmark_pipeline",
    "competing_load",
    "environment",
    "status_kib",
    "summarize_stages",
]

# A pure-Python busy loop: one process keeps one core busy and allocates nothing.
_BUSY_LOOP = "while True:\n    pass\n"


@contextmanager
def competing_load(processes: int) -> Iterator[list[int]]:
    """Run ``processes`` CPU-bound busy-loop processes while the block runs; yields their pids.

    They are started before the block (and given a moment to be scheduled) and killed after it,
    also when it raises.
    """
    if processes < 0:
        raise ValueError(f"expected processes >= 0, got {processes}")
    children = [
        subprocess.Popen(
            [sys.executable, "-c", _BUSY_LOOP],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(processes)
    ]
    try:
        if children:
            time.sleep(0.5)
        yield [child.pid for child in children]
    finally:
        for child in children:
            child.kill()
        for child in children:
            child.wait()


def status_kib(field: str) -> int | None:
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``, ``VmHWM``), ``None`` off Linux."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset the peak resident set (``VmHWM``) to the current one (Linux >= 4.0)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def cpu_description() -> dict[str, Any]:
    """The CPU's model name and instruction-set flags (``/proc/cpuinfo``; ``None`` elsewhere):
    the same step took 2.5 s on a machine with AVX-512 and 6.1 s on one without, so every
    benchmark JSON records them."""
    model = flags = None
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model is None:
                    model = value.strip()
                elif key in ("flags", "Features") and flags is None:
                    flags = value.split()
                if model is not None and flags is not None:
                    break
    except OSError:
        pass
    return {"cpu_model": model, "cpu_flags": flags}


def environment(competing_processes: int = 0) -> dict[str, Any]:
    """Threads, versions, machine (CPU model and flags) and load average, for every benchmark
    JSON."""
    import numpy as np
    import torch

    from crfstereo import runtime

    record: dict[str, Any] = {
        "threads": runtime.num_threads(),
        "torch_threads": torch.get_num_threads(),
        "available_cores": runtime.available_cores(),
        "cpu_count": os.cpu_count(),
        "competing_processes": competing_processes,
        "load_average_1_5_15min": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "huge_pages": runtime.huge_pages_status(),
        "lattice_buffers": runtime.lattice_buffers(),
        **cpu_description(),
    }
    if runtime.numba_available():
        import numba

        record["numba"] = numba.__version__
        record["numba_max_threads"] = numba.config.NUMBA_NUM_THREADS
    return record


def summarize_stages(stages: dict[str, float], total: float) -> dict[str, float]:
    """``cost``, ``crf``, ``sgm``, ``postprocessing``, ``other`` and ``total`` seconds from the
    stage paths of :mod:`crfstereo.runtime.timing`.

    ``crf`` and ``sgm`` add up every stage of that name wherever it ran; ``postprocessing`` is
    the read-out stage without the SGM and CRF inside it; ``other`` is what no part claimed
    (input checks, moving tensors).
    """

    def named(name: str) -> float:
        return sum(t for path, t in stages.items() if path.rsplit("/", 1)[-1] == name)

    def inside(prefix: str, name: str) -> float:
        return sum(
            t
            for path, t in stages.items()
            if path.startswith(prefix + "/") and path.rsplit("/", 1)[-1] == name
        )

    readout = stages.get("readout", 0.0)
    regularizer = sum(
        t for path, t in stages.items() if "/" not in path and path not in ("cost", "readout")
    )
    postprocessing = readout - inside("readout", "sgm") - inside("readout", "crf")
    return {
        "cost": stages.get("cost", 0.0),
        "crf": named("crf"),
        "sgm": named("sgm"),
        "postprocessing": postprocessing,
        "other": total - stages.get("cost", 0.0) - regularizer - readout,
        "total": total,
    }


def benchmark_pipeline(
    pipeline: str,
    left_path: str | Path,
    right_path: str | Path,
    *,
    max_disparity: int,
    weights: str | None = None,
    preset: str | None = None,
    post: bool = True,
    repeats: int = 1,
    competing_processes: int = 0,
    device: str | None = None,
    engine: str | None = None,
) -> dict[str, Any]:
    """Per-stage seconds and peak memory of ``pipeline`` on one pair.

    The pipeline is built and run once untimed (weights loaded, kernels compiled, caches warm),
    then ``repeats`` timed runs; every stage's median is reported (``runs`` holds each run).
    Peak memory is the resident-set high-water mark (``VmHWM``, Linux) of the timed runs, reset
    to the current resident set before them (``peak_rss_increase_gib``: above the resident set
    before the runs, i.e. what one pair needs beyond the loaded model and images).

    Args:
        pipeline: a name of :data:`crfstereo.pipeline.PIPELINES`.
        left_path, right_path: the image pair.
        max_disparity: number of disparity labels ``D``.
        weights, preset, post: as ``crfstereo predict``.
        repeats: timed runs (median reported).
        competing_processes: CPU-bound busy-loop processes run beside the timed runs
            (:func:`competing_load`).
        device: torch device (``None``: CUDA when available, else CPU).
        engine: ``"numba"``, ``"torch"`` or ``"auto"`` set on every part of the pipeline that
            has an ``engine`` (SGM and the compiled post-processing stages); ``None`` leaves the
            pipeline's own choice. ``"torch"`` measures the PyTorch reference implementations.

    Returns:
        A JSON-serialisable dict: ``seconds`` (``cost``, ``crf``, ``sgm``, ``postprocessing``,
        ``other``, ``total``), ``stages`` (every stage path: inside ``crf``, with the Numba
        engine, ``crf/filter_build`` (the lattice build and the kernels' normalisation),
        ``crf/lattice`` (its splat, blur and slice with the message), ``crf/separable``,
        ``crf/softmax`` (compatibility, unary, mask and softmax) and ``crf/output`` (the
        output volumes), both views added up), ``runs``, ``peak_rss_gib``, ...
    """
    import torch

    from crfstereo.io import read_image
    from crfstereo.pipeline import build_pipeline
    from crfstereo.predict import array_to_batch, predict_disparity
    from crfstereo.runtime.timing import record_stages

    if repeats < 1:
        raise ValueError(f"expected repeats >= 1, got {repeats}")
    model = build_pipeline(pipeline, weights=weights, preset=preset, post=post)
    if engine is not None:
        for part in model.modules():
            if hasattr(part, "engine"):
                part.engine = engine
    left = array_to_batch(read_image(left_path))
    right = array_to_batch(read_image(right_path))
    start = time.perf_counter()
    predict_disparity(model, left, right, max_disparity, device=device)
    warm_up = time.perf_counter() - start
    runs = []
    rss_before = status_kib("VmRSS")
    peak_reset = _reset_peak_rss()
    with competing_load(competing_processes):
        environment_record = environment(competing_processes)
        for _ in range(repeats):
            with record_stages() as stages:
                start = time.perf_counter()
                disparity = predict_disparity(model, left, right, max_disparity, device=device)
                total = time.perf_counter() - start
            runs.append({"stages": dict(stages), "seconds": summarize_stages(stages, total)})
    peak = status_kib("VmHWM")
    keys = runs[0]["seconds"].keys()
    seconds = {key: statistics.median(run["seconds"][key] for run in runs) for key in keys}
    stage_paths = sorted({path for run in runs for path in run["stages"]})
    stage_median = {
        path: statistics.median(run["stages"].get(path, 0.0) for run in runs)
        for path in stage_paths
    }
    return {
        "what": f"crfstereo bench pipeline: {pipeline}, one pair, per-stage wall seconds",
        "pipeline": pipeline,
        "left": str(left_path),
        "right": str(right_path),
        "height": int(left.shape[-2]),
        "width": int(left.shape[-1]),
        "max_disparity": max_disparity,
        "weights": weights,
        "preset": preset,
        "post": post,
        "engine": engine,
        "device": str(device or ("cuda" if torch.cuda.is_available() else "cpu")),
        "repeats": repeats,
        "seconds": seconds,
        "stages": stage_median,
        "runs": runs,
        "warm_up_seconds": warm_up,
        "peak_rss_gib": None if peak is None or not peak_reset else peak / 2**20,
        "peak_rss_increase_gib": None
        if peak is None or rss_before is None or not peak_reset
        else (peak - rss_before) / 2**20,
        "memory_method": "VmHWM of this process, reset before the timed runs (clear_refs 5)",
        "disparity_range": [float(disparity.min()), float(disparity.max())],
        "environment": environment_record,
    }
