"""Shared by the benchmark scripts: each measurement runs in a fresh worker process, so that its
peak resident memory (``VmHWM`` of ``/proc/self/status``, Linux) belongs to that work alone, and
every JSON records the same environment (threads, versions, machine, load average)."""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from crfstereo.runtime import huge_pages_status
from crfstereo.runtime.benchmarking import (
    cpu_description,
    status_kib,  # noqa: F401  (used by the scripts)
)


def memory_record(rss_before_kib: int | None, peak_kib: int | None) -> dict:
    """Peak resident set of the worker and its increase over ``rss_before_kib`` (GiB)."""
    return {
        "peak_rss_gib": None if peak_kib is None else peak_kib / 2**20,
        "peak_rss_increase_gib": None
        if peak_kib is None or rss_before_kib is None
        else (peak_kib - rss_before_kib) / 2**20,
        "memory_method": "VmHWM (peak resident set) of a fresh worker process, /proc/self/status",
    }


def environment(torch, device) -> dict:
    """Threads, versions, machine and load average; the GPU and its peak memory on CUDA."""
    record = {
        "load_average_1_5_15min": list(os.getloadavg()),
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "huge_pages": huge_pages_status(),
        **cpu_description(),
    }
    if device.type == "cuda":
        record["cuda_peak_allocated_gib"] = torch.cuda.max_memory_allocated() / 2**30
        record["gpu"] = torch.cuda.get_device_name(device)
    return record


def run_benchmark(
    parser: argparse.ArgumentParser, worker: Callable[[argparse.Namespace], dict], script: str
) -> None:
    """Parse the command line; measure ``worker(args)`` in a fresh ``python script --worker``
    process, print its JSON and write it to ``--output`` when given."""
    parser.add_argument("--output", type=Path, help="also write the JSON here")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args)))
        return
    arguments = sys.argv[1:]
    if args.output is not None:
        index = arguments.index("--output") if "--output" in arguments else None
        if index is not None:
            del arguments[index : index + 2]
        else:  # --output=PATH
            arguments = [a for a in arguments if not a.startswith("--output=")]
    report(run_worker(script, arguments), args.output)


def run_worker(script: str, arguments: list[str]) -> dict:
    """The JSON ``python script --worker *arguments`` prints last, from a fresh process (its
    stderr is shown and the run stops when it fails)."""
    command = [sys.executable, script, "--worker", *arguments]
    completed = subprocess.run(command, capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        sys.stderr.write(completed.stderr)
        raise SystemExit(completed.returncode)
    return json.loads(completed.stdout.strip().splitlines()[-1])


def report(result: dict, output: Path | None) -> None:
    """Print ``result`` as indented JSON and write it to ``output`` when given."""
    text = json.dumps(result, indent=2)
    print(text)
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(text + "\n")


def add_crf_arguments(parser: argparse.ArgumentParser) -> None:
    """The CRF benchmarks' shared options: size, labels, iterations, image, repeats, memory."""
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--labels", type=int, default=228)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--image", default=None, help="image path (default: skimage motorcycle)")
    parser.add_argument("--repeats", type=int, default=3)
    add_reuse_memory_argument(parser)


def add_reuse_memory_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--reuse-memory", action="store_true", help="as crfstereo --reuse-memory (glibc heap reuse)"
    )
