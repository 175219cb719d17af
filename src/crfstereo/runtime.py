"""Process-wide runtime settings: how freed tensor memory is handled on Linux (glibc).

PyTorch's CPU tensors come from ``malloc``; glibc serves every block above 32 MiB with a fresh
``mmap`` and gives it back with ``munmap`` when the tensor dies. The mean-field CRF at KITTI size
allocates and frees about 35 GB of such blocks per forward (lattice buffers, messages, marginals),
and the kernel must zero every fresh page again: on this project's 2-core VM a 375x1242x228 forward
of 28.7 s wall spent 20.5 s of system time in 8.6 M page faults. :func:`reuse_freed_memory` keeps
freed memory in the process heap instead, so later blocks reuse it without page faults, at the price
of a higher resident peak (fragmentation) that is not returned to the OS until exit. Measured
numbers: ``docs/crf.md`` ("Freed memory and page faults").
"""

from __future__ import annotations

import ctypes
import platform
import sys

__all__ = ["reuse_freed_memory"]

# <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_DEFAULT_MMAP_MAX = 65536
_DEFAULT_TRIM_THRESHOLD = 128 * 1024


def _libc():
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(None)  # the symbols already loaded into this process
        mallopt, malloc_trim = libc.mallopt, libc.malloc_trim
    except (OSError, AttributeError):
        return None
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    malloc_trim.argtypes, malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    return mallopt, malloc_trim


def reuse_freed_memory(enable: bool = True) -> bool:
    """Keep freed memory for reuse in this process (``True``) or restore glibc's defaults.

    ``enable=True``: large blocks come from the heap (``M_MMAP_MAX = 0``) and the heap is never
    trimmed (``M_TRIM_THRESHOLD = -1``), so a freed tensor's pages are reused by the next one
    without page faults. Faster for repeated large work (every mean-field iteration, every pair
    of ``crfstereo table``, every training step); the resident set stays at its high-water mark,
    which fragmentation raises (measured 5.9 GB against 4.3 GB for three 375x1242x228 CRF
    forwards, ``docs/crf.md``).
    ``enable=False`` puts back glibc's default values (65536 mmaps, 128 KiB trim threshold; its
    dynamic threshold adjustment stays off, as after any ``mallopt``) and returns the free heap
    to the OS (``malloc_trim(0)``).

    Returns whether the setting took effect: ``False`` off Linux/glibc, where nothing changes.
    CLI: ``crfstereo --reuse-memory COMMAND``.
    """
    functions = _libc()
    if functions is None:
        return False
    mallopt, malloc_trim = functions
    if enable:
        return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, -1))
    restored = bool(mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)) and bool(
        mallopt(_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD)
    )
    malloc_trim(0)
    return restored
