"""Timing of our SGM against CNES libsgm on the same random cost volume, plus post-processing.

Peak memory is measured in a fresh subprocess (``VmHWM`` of ``/proc/self/status``, Linux; the
resident-set high-water mark of a process that only builds the volume and runs one SGM), so the
parent's allocations do not count. ``benchmark_sgm`` is what ``benchmarks/bench_sgm.py`` and
``crfstereo bench sgm`` call.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np
import torch

from crfstereo.sgm.semi_global_matching import (
    EIGHT_DIRECTIONS,
    ConstantPenalties,
    MCCNNPenalties,
    semi_global_matching,
)

__all__ = ["benchmark_sgm"]


def _numba() -> bool:
    from crfstereo.runtime import numba_available

    return numba_available()


_PENALTIES = ConstantPenalties(p1=0.3, p2=1.1)


def _volume(height: int, width: int, num_disparities: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(1, num_disparities, height, width, generator=generator)


def _run(
    cost: torch.Tensor,
    directions: int,
    grey: tuple[torch.Tensor, torch.Tensor],
    num_threads: int | None = None,
    engine: str = "auto",
):
    with torch.inference_mode():
        if directions == 8:
            return semi_global_matching(
                cost, penalties=_PENALTIES, directions=8, num_threads=num_threads, engine=engine
            )
        penalties = MCCNNPenalties(p1=4, p2=55.72, q1=3, q2=2.5, v=1.5, d_threshold=0.02)
        return semi_global_matching(
            cost,
            penalties=penalties,
            left_grey=grey[0],
            right_grey=grey[1],
            directions=4,
            num_threads=num_threads,
            engine=engine,
        )


def _peak_mb(
    height: int,
    width: int,
    num_disparities: int,
    directions: int,
    seed: int,
    num_threads: int | None,
    engine: str,
) -> float:
    code = (
        "import torch\n"
        "from crfstereo.sgm.benchmark import _volume, _run\n"
        f"cost = _volume({height}, {width}, {num_disparities}, {seed})\n"
        f"grey = (torch.randn(1, 1, {height}, {width}), torch.randn(1, 1, {height}, {width}))\n"
        f"_run(cost, {directions}, grey, {num_threads}, {engine!r})\n"
        "print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1])\n"
    )
    output = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    return int(output.strip().splitlines()[-1]) / 1024


def _libsgm_inputs(cost: torch.Tensor) -> tuple:
    _, D, H, W = cost.shape
    volume = np.ascontiguousarray(cost[0].permute(1, 2, 0).numpy())  # (D, H, W) -> (H, W, D)
    p1 = np.full((H, W, 8), _PENALTIES.p1, np.float32)
    p2 = np.full((H, W, 8), _PENALTIES.p2, np.float32)
    directions = np.array(EIGHT_DIRECTIONS, np.int32)
    segmentation = np.ones((H, W), np.float32)
    return volume, p1, p2, directions, np.nan, segmentation, False, False, False


def _time(function) -> tuple[float, Any]:
    start = time.perf_counter()
    result = function()
    return time.perf_counter() - start, result


def benchmark_sgm(
    *,
    height: int = 375,
    width: int = 1242,
    num_disparities: int = 228,
    directions: int = 8,
    repeats: int = 3,
    compare_libsgm: bool = True,
    postprocess: bool = True,
    measure_memory: bool = True,
    num_threads: int | None = None,
    engine: str = "auto",
    competing_processes: int = 0,
    seed: int = 0,
) -> dict[str, Any]:
    """Times SGM (median of ``repeats``) on a random ``(1, D, H, W)`` float32 cost volume.

    Our scan and libsgm alternate run by run in this process (so a change of load hits both),
    after one untimed warm-up run of ours (Numba's compiled kernels load from its cache);
    agreement is checked after the timing.

    Args:
        height, width, num_disparities: volume size (default: a KITTI frame, D = 228).
        directions: 8 (constant penalties, compared with libsgm) or 4 (MC-CNN penalties).
        repeats: timed runs; the median is reported (also the minimum).
        compare_libsgm: time CNES libsgm on the same volume (8 directions, same penalties) and
            check agreement after timing.
        postprocess: time the MC-CNN post-processing after SGM (kitti2012-fast, both views).
        measure_memory: peak resident memory of one SGM run in a subprocess (``peak_mb``).
        num_threads: passed to :func:`semi_global_matching` (``None``:
            :func:`crfstereo.runtime.num_threads`).
        engine: our scan's engine (``"auto"``: numba on CPU). With the numba engine the torch
            scan's result is compared too (untimed).
        competing_processes: CPU-bound busy-loop processes running beside the timed runs
            (:func:`crfstereo.runtime.benchmarking.competing_load`).
        seed: volume seed.

    Returns:
        A JSON-serialisable dict: ``seconds``, ``seconds_min``, ``peak_mb``, ``threads``,
        ``versions``, ``libsgm`` (``seconds``, ``max_abs_diff``, ``wta_agreement``),
        ``ratio_to_libsgm`` (ours / libsgm), ...
    """
    from crfstereo.runtime import num_threads as runtime_threads
    from crfstereo.runtime.benchmarking import competing_load, environment

    cost = _volume(height, width, num_disparities, seed)
    grey = (torch.randn(1, 1, height, width), torch.randn(1, 1, height, width))
    _run(cost[:, :8, :16, :16], directions, (grey[0][..., :16, :16], grey[1][..., :16, :16]),
         num_threads, engine)  # fmt: skip
    with_libsgm = compare_libsgm and directions == 8
    if with_libsgm:
        import c_libsgm

        libsgm_inputs = _libsgm_inputs(cost)
    times, libsgm_times, ours, theirs = [], [], None, None
    with competing_load(competing_processes):
        environment_record = environment(competing_processes)
        for _ in range(repeats):
            seconds, ours = _time(lambda: _run(cost, directions, grey, num_threads, engine))
            times.append(seconds)
            if with_libsgm:
                seconds, theirs = _time(lambda: c_libsgm.sgm_api(*libsgm_inputs)["cv"])
                libsgm_times.append(seconds)
        environment_record["load_average_after"] = list(os.getloadavg())
    resolved_engine = ("numba" if _numba() else "torch") if engine == "auto" else engine
    result: dict[str, Any] = {
        "what": f"semi_global_matching, {directions} directions, float32 CPU",
        "height": height,
        "width": width,
        "num_disparities": num_disparities,
        "directions": directions,
        "repeats": repeats,
        "engine": resolved_engine,
        "seconds": statistics.median(times),
        "seconds_min": min(times),
        "seconds_all": times,
        "threads": num_threads if num_threads is not None else runtime_threads(),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "competing_processes": competing_processes,
        "load_average": environment_record["load_average_1_5_15min"],
        "environment": environment_record,
        "device": "cpu",
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
    }
    if measure_memory:
        result["peak_mb"] = _peak_mb(
            height, width, num_disparities, directions, seed, num_threads, engine
        )
        result["peak_mb_method"] = "VmHWM of a fresh subprocess running one SGM"
    assert ours is not None
    if resolved_engine == "numba":  # correctness after timing: the torch scan, untimed
        reference = _run(cost, directions, grey, num_threads, "torch")
        result["torch_engine"] = {
            "max_abs_diff": float((ours - reference).abs().max()),
            "max_abs": float(reference.abs().max()),
        }
    if with_libsgm:
        ours_hwd = ours[0].permute(1, 2, 0).numpy()
        try:
            from importlib.metadata import version

            result["versions"]["libsgm"] = version("libsgm")
        except Exception:  # noqa: BLE001 - the version is informative only
            result["versions"]["libsgm"] = "unknown"
        result["libsgm"] = {
            "seconds": statistics.median(libsgm_times),
            "seconds_min": min(libsgm_times),
            "seconds_all": libsgm_times,
            "max_abs_diff": float(np.abs(ours_hwd - theirs).max()),
            "wta_agreement": float((ours_hwd.argmin(-1) == theirs.argmin(-1)).mean()),
        }
        result["ratio_to_libsgm"] = result["seconds"] / result["libsgm"]["seconds"]
        result["speedup_vs_libsgm"] = result["libsgm"]["seconds"] / result["seconds"]
    if postprocess:
        from crfstereo.postprocess import mccnn_stereo_method

        x = torch.arange(width).view(1, 1, 1, width)
        d = torch.arange(num_disparities).view(1, -1, 1, 1)
        mask_left, mask_right = x - d >= 0, x + d <= width - 1
        seconds = {}
        with torch.inference_mode():
            for post in (True, False):  # the whole chain, then SGM + WTA of the left view only
                start = time.perf_counter()
                mccnn_stereo_method(
                    cost,
                    cost,
                    mask_left,
                    mask_right,
                    *grey,
                    preset="kitti2012-fast",
                    post=post,
                    num_threads=num_threads,
                )
                seconds[post] = time.perf_counter() - start
        result["postprocess"] = {
            "preset": "kitti2012-fast",
            "seconds_whole_chain": seconds[True],
            "seconds_sgm_wta_left_only": seconds[False],
            "note": "whole chain = SGM (4 dirs) in both views + WTA + check + fills + subpixel "
            "+ median + thresholded Gaussian, one run",
        }
    return result


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(benchmark_sgm(), indent=2))
