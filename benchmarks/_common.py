"""Shared by the benchmark scripts: each measurement runs in a fresh worker process, so that its
peak resident memory (``VmHWM`` of ``/proc/self/status``, Linux) belongs to that work alone, and
every JSON records the same environment (threads, versions, machine, load average)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from crfstereo.runtime import huge_pages_status
from crfstereo.runtime.benchmarking import status_kib  # noqa: F401  (used by the scripts)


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
    }
    if device.type == "cuda":
        record["cuda_peak_allocated_gib"] = torch.cuda.max_memory_allocated() / 2**30
        record["gpu"] = torch.cuda.get_device_name(device)
    return record


def load_module(path: Path, name: str):
    """Import the Python file ``path`` as module ``name`` (another version of a kernel module,
    to time against this checkout's in the same process)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # Numba's on-disk cache re-imports it by name
    spec.loader.exec_module(module)
    return module


def add_comparison_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of a benchmark that times this checkout's kernels against another version's
    on the lattice of one image resized to H x W."""
    parser.add_argument("--old-module", type=Path, required=True, help="the version to compare")
    add_lattice_image_arguments(parser)


def add_lattice_image_arguments(parser: argparse.ArgumentParser) -> None:
    """The image, its size and the rounds of a benchmark on the lattice of one image."""
    parser.add_argument("--image", required=True, help="image path (the lattice's features)")
    parser.add_argument("--height", type=int, default=375, help="resized height (375)")
    parser.add_argument("--width", type=int, default=1242, help="resized width (1242)")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (5)")


def message_inputs(args: argparse.Namespace, labels: int):
    """The image ``(1, 3, H, W)`` in [0, 1] and seeded uniform ``q`` ``(N, labels)``, the
    self coefficients ``(N,)`` and label weights ``(labels,)`` of one mean-field message."""
    import numpy as np
    import torch

    from crfstereo.crf.benchmark import load_benchmark_image

    H, W = args.height, args.width
    rgb = load_benchmark_image(args.image, H, W)
    image = torch.from_numpy(np.array(rgb)).permute(2, 0, 1)[None].float() / 255.0
    rng = np.random.default_rng(0)
    q = rng.random((H * W, labels), dtype=np.float32)
    own = rng.random(H * W, dtype=np.float32)
    label_weight = rng.random(labels, dtype=np.float32)
    return image, q, own, label_weight


def lattice_positions(features):
    """``(positions (N, d) float64 contiguous, elevation scale (d,))`` of ``(1, d, H, W)``
    features: what ``NumbaLattice`` is built from."""
    import numpy as np
    import torch

    from crfstereo.crf.permutohedral import _elevation_scale

    d = features.shape[1]
    positions = features.permute(0, 2, 3, 1).reshape(-1, d).to(torch.float64).numpy()
    return np.ascontiguousarray(positions), _elevation_scale(d).numpy()


def lattice_cases(image):
    """``(name, symmetric, positions, scale)`` of the two appearance lattices the lattice
    benchmarks time on ``image`` ``(1, 3, H, W)``: the paper's widths with the one-pass blur
    and the shipped CRF's with the symmetrised one."""
    from crfstereo.crf.benchmark import PAPER, crf_settings
    from crfstereo.crf.mean_field import appearance_features

    for name, widths, symmetric in [
        ("paper_onepass", PAPER, False),
        ("shipped_symmetric", crf_settings("shipped"), True),
    ]:
        features = appearance_features(
            image, theta_alpha=widths["theta_alpha"], theta_beta=widths["theta_beta"]
        )
        yield (name, symmetric, *lattice_positions(features))


def float32_lattice(module, positions, scale, symmetric: bool, **options):
    """``module.NumbaLattice`` of one image, float32 buffers, default channel blocks."""
    import numpy as np

    return module.NumbaLattice(
        positions,
        scale,
        positions.shape[0],
        symmetric=symmetric,
        weight_dtype=np.float32,
        storage="native",
        block_channels=None,
        **options,
    )


def lattice_record(record: dict, args: argparse.Namespace, labels: int, torch) -> dict:
    """``record`` with the size of a benchmark on the lattice of one image and the
    environment."""
    record.update(
        size={"height": args.height, "width": args.width, "labels": labels},
        environment=environment(torch, torch.device("cpu")),
    )
    return record


def comparison_record(record: dict, args: argparse.Namespace, labels: int, torch) -> dict:
    """``record`` with the comparison's module, size and environment."""
    record["old_module"] = str(args.old_module)
    return lattice_record(record, args, labels, torch)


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
    command = [sys.executable, script, "--worker", *arguments]
    completed = subprocess.run(command, capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        sys.stderr.write(completed.stderr)
        raise SystemExit(completed.returncode)
    text = json.dumps(json.loads(completed.stdout.strip().splitlines()[-1]), indent=2)
    print(text)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")


def add_crf_arguments(parser: argparse.ArgumentParser) -> None:
    """The CRF benchmarks' shared options: size, labels, iterations, image, repeats, memory."""
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--labels", type=int, default=228)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--image", default=None, help="image path (default: skimage motorcycle)")
    parser.add_argument("--repeats", type=int, default=3)
    add_reuse_memory_argument(parser)


def add_volume_arguments(parser: argparse.ArgumentParser) -> None:
    """The volume kernels' benchmarks' options: ``(H W, D)`` size and timed rounds."""
    parser.add_argument("--height", type=int, default=375, help="image height (375)")
    parser.add_argument("--width", type=int, default=1242, help="image width (1242)")
    parser.add_argument("--labels", type=int, default=228, help="labels D (228)")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (5)")


def run_volume_benchmark(
    worker: Callable[[argparse.Namespace], dict], script: str, description: str
) -> None:
    """``main()`` of a volume kernel's benchmark: :func:`add_volume_arguments`'s options, then
    :func:`run_benchmark`."""
    parser = argparse.ArgumentParser(description=description)
    add_volume_arguments(parser)
    run_benchmark(parser, worker, script)


def add_reuse_memory_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--reuse-memory", action="store_true", help="as crfstereo --reuse-memory (glibc heap reuse)"
    )
