"""crfstereo.runtime: the thread count of torch and the kernels; freed tensor memory reused
without page faults when asked."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest
import torch

from crfstereo.runtime import reuse_freed_memory

glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="mallopt is glibc's (Linux); elsewhere reuse_freed_memory() is a no-op returning False",
)

# Page faults of each of six rounds allocating, filling and freeing a 256 MiB tensor.
_SCRIPT = """
import resource, sys, torch
from crfstereo.runtime import reuse_freed_memory
applied = reuse_freed_memory() if sys.argv[1] == "reuse" else False
faults = []
for _ in range(6):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(64 * 2**20)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(applied, *faults)
"""


def _faults(mode: str) -> tuple[str, list[int]]:
    output = subprocess.run(
        [sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True
    ).stdout.split()
    return output[0], [int(count) for count in output[1:]]


@glibc
def test_reuse_freed_memory_avoids_the_page_faults_of_later_large_tensors():
    applied, reused = _faults("reuse")
    _, default = _faults("default")
    assert applied == "True"
    # glibc's default maps a fresh 256 MiB every round (65536 pages of 4 KiB, fewer with huge
    # pages); with reuse the heap settles within the first rounds (small allocations may split
    # a freed block once or twice) and later rounds touch no new page
    assert min(default[3:]) > 100
    assert sum(reused[3:]) < sum(default[3:]) / 100


@glibc
def test_reuse_freed_memory_can_be_switched_back():
    assert reuse_freed_memory() is True
    assert reuse_freed_memory(False) is True


def test_thread_count_defaults_to_the_process_affinity_and_sets_torch_and_numba():
    from crfstereo import runtime

    previous = torch.get_num_threads()
    try:
        assert runtime.set_num_threads(None) == runtime.available_cores()
        if hasattr(os, "sched_getaffinity"):
            assert runtime.available_cores() == len(os.sched_getaffinity(0))
        assert runtime.set_num_threads(1) == 1 == runtime.num_threads()
        assert torch.get_num_threads() == 1
        if runtime.numba_available():
            import numba

            assert runtime.numba_threads() == 1 == numba.get_num_threads()
            assert torch.get_num_threads() == 1  # launching Numba's pool must not reset torch's
        with pytest.raises(ValueError, match="threads >= 1"):
            runtime.set_num_threads(0)
    finally:
        runtime.set_num_threads(None)
        torch.set_num_threads(previous)


def test_cli_threads_option_reaches_the_runtime(monkeypatch, tmp_path):
    from crfstereo import runtime
    from crfstereo.cli import main

    seen = []
    monkeypatch.setattr(runtime, "set_num_threads", seen.append)
    missing = str(tmp_path / "missing.pfm")
    assert (
        main(["--threads", "3", "score", "--prediction", missing, "--ground-truth", missing]) == 2
    )
    assert main(["score", "--prediction", missing, "--ground-truth", missing]) == 2
    assert seen == [3, None]
