"""crfstereo.runtime: freed tensor memory is reused without page faults when asked."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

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
