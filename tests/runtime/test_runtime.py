"""crfstereo.runtime: the thread count of torch and the kernels; freed tensor memory reused
without page faults when asked; transparent huge pages for PyTorch's large CPU tensors."""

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

# Twelve rounds allocating, filling and freeing a 256 MiB tensor: whether every block lay in the
# brk heap ("[heap]" in /proc/self/maps after the rounds), then each round's page faults.
_SCRIPT = """
import resource, sys, torch
from crfstereo.runtime import reuse_freed_memory
applied = reuse_freed_memory() if sys.argv[1] == "reuse" else False
pointers, faults = [], []
for _ in range(12):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    pointers.append(torch.ones(64 * 2**20).data_ptr())
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
with open("/proc/self/maps") as maps:
    heap = [line.split()[0] for line in maps if line.rstrip().endswith("[heap]")]
start, end = (int(bound, 16) for bound in heap[0].split("-")) if heap else (0, 0)
print(applied, all(start <= pointer < end for pointer in pointers), *faults)
"""


def _run(script: str, mode: str, huge_pages: str | None) -> str:
    """``script``'s output in a fresh interpreter, with ``THP_MEM_ALLOC_ENABLE`` set to
    ``huge_pages`` (``None``: unset, crfstereo's default applies)."""
    environment = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    if huge_pages is not None:
        environment["THP_MEM_ALLOC_ENABLE"] = huge_pages
    command = [sys.executable, "-c", script, mode]
    return subprocess.run(
        command, capture_output=True, text=True, check=True, env=environment
    ).stdout


def _faults(mode: str, huge_pages: str = "0") -> tuple[str, str, list[int]]:
    """Whether reuse applied, whether every block came from the heap, and each round's faults."""
    # huge pages off by default here: these tests count 4 KiB pages
    output = _run(_SCRIPT, mode, huge_pages).split()
    return output[0], output[1], [int(count) for count in output[2:]]


@glibc
def test_reuse_freed_memory_serves_large_tensors_from_the_heap_and_keeps_their_pages():
    applied, in_heap, reused = _faults("reuse")
    _, default_in_heap, default = _faults("default")
    assert applied == "True"
    # glibc's default maps every 256 MiB block freshly and unmaps it on free: 65536 faults of
    # 4 KiB pages in every round
    assert default_in_heap == "False"
    assert min(default) >= 65536
    # with reuse every block comes from the heap, which is never trimmed. Whether a later block
    # lands on a freed one varies from run to run: PyTorch's 64-byte-aligned request is larger
    # than a freed block that a small live allocation keeps from merging into the heap's top
    # (docs/crf.md: 1 or 6 of the 11 later rounds faulted, in 12 processes); some always reuse.
    assert in_heap == "True"
    assert sum(reused[1:]) < sum(default[1:]) - 65536


@glibc
def test_reuse_freed_memory_can_be_switched_back():
    assert reuse_freed_memory() is True
    assert reuse_freed_memory(False) is True


def _kernel_huge_page_mode() -> str | None:
    from crfstereo.runtime import _kernel_huge_page_mode

    return _kernel_huge_page_mode() if sys.platform.startswith("linux") else None


needs_huge_pages = pytest.mark.skipif(
    _kernel_huge_page_mode() not in ("always", "madvise"),
    reason="needs Linux with /sys/kernel/mm/transparent_hugepage/enabled set to always or madvise",
)
# with 'always' the kernel backs 4 KiB-aligned tensors with huge pages too: nothing to compare
needs_madvise_mode = pytest.mark.skipif(
    _kernel_huge_page_mode() != "madvise",
    reason="needs /sys/kernel/mm/transparent_hugepage/enabled set to madvise (huge pages only "
    "where asked for)",
)


def test_request_huge_pages_sets_the_variable_only_when_it_is_unset(monkeypatch):
    from crfstereo import runtime

    monkeypatch.setattr(runtime.sys, "platform", "linux")
    monkeypatch.delenv("THP_MEM_ALLOC_ENABLE", raising=False)
    runtime.request_huge_pages()
    assert os.environ["THP_MEM_ALLOC_ENABLE"] == "1"
    monkeypatch.setenv("THP_MEM_ALLOC_ENABLE", "0")
    runtime.request_huge_pages()
    assert os.environ["THP_MEM_ALLOC_ENABLE"] == "0"  # the user's choice stands


_STATUS = """
import sys
if sys.argv[1] == "tensor-first":
    import torch
    torch.ones(4)
import crfstereo
from crfstereo.runtime import huge_pages_status
print(huge_pages_status())
"""


def _status(mode: str, huge_pages: str | None = None) -> str:
    return _run(_STATUS, mode, huge_pages).strip()


@needs_huge_pages
def test_importing_crfstereo_first_gives_torch_huge_pages_and_the_status_says_why_not():
    assert _status("import-first").startswith("on (THP_MEM_ALLOC_ENABLE=1")
    assert _status("import-first", huge_pages="0") == "off (THP_MEM_ALLOC_ENABLE='0')"
    assert _status("tensor-first").startswith("off (PyTorch ignored THP_MEM_ALLOC_ENABLE=1")


@needs_madvise_mode
def test_huge_pages_take_over_20x_fewer_faults_for_a_large_tensor():
    _, _, small_pages = _faults("default", huge_pages="0")
    _, _, large_pages = _faults("default", huge_pages="1")
    # a fresh 256 MiB each round: 65536 faults of 4 KiB pages, or 128 of 2 MiB ones (where the
    # kernel has free huge pages; it falls back to small pages, so bound the sum loosely)
    assert min(small_pages) > 60000
    assert sum(large_pages) < sum(small_pages) / 20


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


def test_lattice_buffers_setting_is_checked():
    from crfstereo import runtime

    assert runtime.lattice_buffers() == "auto"
    try:
        assert runtime.set_lattice_buffers("float32") == "float32"
        assert runtime.lattice_buffers() == "float32"
        with pytest.raises(ValueError, match="lattice buffers in"):
            runtime.set_lattice_buffers("fp16")
        assert runtime.lattice_buffers() == "float32"
    finally:
        runtime.set_lattice_buffers("auto")
