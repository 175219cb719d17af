"""Process-wide runtime settings: CPU threads for torch and the Numba kernels, the precision of
the pipelines' CRF lattice buffers, and how freed tensor memory is handled on Linux (glibc).

Lattice buffers: :func:`lattice_buffers` (``crfstereo --lattice-buffers``, default ``"auto"``:
float16 buffers for the appearance lattice in inference on the CPU, see
:func:`crfstereo.crf.mean_field.run_bilateral_filter`) is what the pipelines' CRF stage runs
with; ``"float32"`` gives the buffers the CRF configs name.

Threads: :func:`num_threads` is the one place every compiled (Numba) kernel reads its thread count
from; :func:`set_num_threads` (``crfstereo --threads N``) sets it together with torch's pool. The
default is the number of cores this process may run on (``os.sched_getaffinity``), never more:
a container or ``taskset`` limited to 2 cores gets 2 threads even on a 64-core host.

Memory:

PyTorch's CPU tensors come from ``malloc``; glibc serves every block above 32 MiB with a fresh
``mmap`` and gives it back with ``munmap`` when the tensor dies. The mean-field CRF at KITTI size
allocates and frees about 35 GB of such blocks per forward (lattice buffers, messages, marginals),
and the kernel must zero every fresh page again: on this project's 2-core VM a 375x1242x228 forward
of 28.7 s wall spent 20.5 s of system time in 8.6 M page faults. :func:`reuse_freed_memory` keeps
freed memory in the process heap instead, so later blocks reuse it without page faults, at the price
of a higher resident peak (fragmentation) that is not returned to the OS until exit. Measured
numbers: ``docs/crf.md`` ("Freed memory and page faults").

Fresh pages cost less when they are huge: one fault zeroes 2 MiB instead of 4 KiB. NumPy
already asks Linux for transparent huge pages (``madvise(MADV_HUGEPAGE)``) on its large arrays;
PyTorch does so for CPU tensors of 2 MiB or more when ``THP_MEM_ALLOC_ENABLE=1``, which
``import crfstereo`` sets (:func:`request_huge_pages`) unless the variable is already set.
PyTorch reads it at its first CPU allocation, so it takes effect when crfstereo is imported
before any tensor is made (always for the ``crfstereo`` command); :func:`huge_pages_status`
says whether it did. ``THP_MEM_ALLOC_ENABLE=0`` turns it off.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from typing import TextIO

__all__ = [
    "FIRST_COMPILATION_NOTICE",
    "announce_first_compilation",
    "available_cores",
    "huge_pages_status",
    "lattice_buffers",
    "numba_threads",
    "num_threads",
    "numba_available",
    "request_huge_pages",
    "reuse_freed_memory",
    "set_lattice_buffers",
    "set_num_threads",
]

_threads: int | None = None  # set by set_num_threads; None = available_cores()
#: Choices of :func:`set_lattice_buffers`.
LATTICE_BUFFER_CHOICES = ("auto", "float32", "float16", "bfloat16")
_lattice_buffers = "auto"


def lattice_buffers() -> str:
    """The precision the pipelines' CRF runs its appearance lattice's buffers in (one of
    :data:`LATTICE_BUFFER_CHOICES`; :func:`set_lattice_buffers`)."""
    return _lattice_buffers


def set_lattice_buffers(choice: str) -> str:
    """Set the pipelines' lattice buffers: ``"auto"`` (default: float16 in inference where
    the compiled engine runs them, else the config's), ``"float32"``, ``"float16"`` or
    ``"bfloat16"`` (docs/crf.md). CLI: ``crfstereo --lattice-buffers``."""
    global _lattice_buffers
    if choice not in LATTICE_BUFFER_CHOICES:
        raise ValueError(f"expected lattice buffers in {LATTICE_BUFFER_CHOICES}, got {choice!r}")
    _lattice_buffers = choice
    return choice


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def num_threads() -> int:
    """Threads for CPU kernels: the value of :func:`set_num_threads`, else
    :func:`available_cores`."""
    return available_cores() if _threads is None else _threads


def set_num_threads(threads: int | None) -> int:
    """Use ``threads`` CPU threads in torch and in the Numba kernels (``None``: the cores this
    process may use). Returns the count now in force. CLI: ``crfstereo --threads N``."""
    global _threads
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ValueError(f"expected threads >= 1 or None, got {threads!r}")
    _threads = threads
    import torch

    torch.set_num_threads(num_threads())
    return num_threads()


def numba_available() -> bool:
    """Whether Numba imports (the compiled CPU kernels need it; the PyTorch paths do not)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def numba_threads() -> int:
    """Set Numba's pool to :func:`num_threads` (capped at its size), with dynamic scheduling
    of parallel loops (chunks of one iteration), and return the count.

    Called by the kernel wrappers right before a parallel kernel runs, so the count always
    follows :func:`set_num_threads` without a global set behind the caller's back.
    """
    import numba
    import torch

    torch_threads = torch.get_num_threads()
    threads = min(num_threads(), numba.config.NUMBA_NUM_THREADS)
    numba.set_num_threads(threads)
    if torch.get_num_threads() != torch_threads:
        # Numba's OpenMP pool, launched by its first call, resets the OpenMP runtime it shares
        # with torch to all cores: put torch's count back (crfstereo --threads must hold)
        torch.set_num_threads(torch_threads)
    # Dynamic scheduling: the kernels' parallel loops run over blocks of rows, handed out one
    # block at a time, so a thread that shares its core with another process does fewer blocks
    # instead of holding up the loop's end (static halves would run at the slower core's pace).
    numba.set_parallel_chunksize(1)
    return threads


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


HUGE_PAGES_VARIABLE = "THP_MEM_ALLOC_ENABLE"  # read by PyTorch's CPU allocator (c10)
_HUGE_PAGE = 2 << 20
_THP_SETTING = "/sys/kernel/mm/transparent_hugepage/enabled"


def request_huge_pages() -> None:
    """Ask PyTorch for transparent huge pages on its CPU tensors of 2 MiB or more (Linux):
    ``THP_MEM_ALLOC_ENABLE=1`` unless the environment already sets it. PyTorch then
    page-aligns such a tensor and advises the kernel to back it with huge pages
    (``madvise(MADV_HUGEPAGE)``), so first touching it takes up to 512x fewer page faults; the
    values are the same. Effective only before PyTorch's first CPU allocation in the process
    (``import crfstereo`` calls it); child processes inherit it. Measured: ``docs/crf.md``
    ("Transparent huge pages for PyTorch's tensors")."""
    if sys.platform.startswith("linux"):
        os.environ.setdefault(HUGE_PAGES_VARIABLE, "1")


def _kernel_huge_page_mode() -> str | None:
    try:
        with open(_THP_SETTING) as setting:
            words = setting.read().split()
    except OSError:
        return None
    chosen = [word[1:-1] for word in words if word.startswith("[") and word.endswith("]")]
    return chosen[0] if chosen else None


def huge_pages_status() -> str:
    """Whether PyTorch's large CPU tensors get transparent huge pages in this process: ``"on
    (...)"`` or ``"off (why)"``, recorded by every benchmark. Probes three 2 MiB tensors:
    PyTorch aligns them to the page only when its huge-page allocation is on (else to 64
    bytes, which a page boundary matches by chance once in 64 per tensor)."""
    if not sys.platform.startswith("linux"):
        return "off (transparent huge pages are Linux's)"
    mode = _kernel_huge_page_mode()
    if mode == "never":
        return f"off (the kernel's {_THP_SETTING} is 'never')"
    import torch

    page = os.sysconf("SC_PAGESIZE")
    probes = [torch.empty(_HUGE_PAGE, dtype=torch.uint8) for _ in range(3)]
    aligned = all(probe.data_ptr() % page == 0 for probe in probes)
    value = os.environ.get(HUGE_PAGES_VARIABLE)
    if aligned:
        return f"on ({HUGE_PAGES_VARIABLE}={value}, kernel mode {mode!r})"
    if value != "1":
        return f"off ({HUGE_PAGES_VARIABLE}={value!r})"
    return (
        f"off (PyTorch ignored {HUGE_PAGES_VARIABLE}=1: it allocated CPU memory before "
        "crfstereo was imported, or this PyTorch version does not read it)"
    )


# --- the first run's compilation notice ----------------------------------------------------

FIRST_COMPILATION_NOTICE = (
    "crfstereo: compiling CPU kernels once (about a minute); later runs load them from the cache"
)
_compilation_listener: object | None = None


def announce_first_compilation(
    stream: TextIO | None = None, *, modules: tuple[str, ...] = ("crfstereo",)
) -> bool:
    """Print :data:`FIRST_COMPILATION_NOTICE` to ``stream`` (default stderr) when a Numba
    kernel of ``modules`` is about to be compiled, at most once per process.

    Numba fires its ``"numba:compile"`` event only on a cache miss, after looking in the
    on-disk cache (``cache=True``), so the line appears before the first real compilation
    (a cold cache, or kernels whose source changed) and never on a warm run, at no cost to
    the calls that load their kernels from the cache. ``crfstereo``'s command line calls this
    before running a command.

    Returns:
        True when the listener was installed now, False when it already was or Numba is
        missing.
    """
    global _compilation_listener
    if _compilation_listener is not None or not numba_available():
        return False
    from numba.core import event

    class _FirstCompilation(event.Listener):
        announced = False

        def on_start(self, record) -> None:
            if self.announced:
                return
            dispatcher = (record.data or {}).get("dispatcher")
            module = getattr(getattr(dispatcher, "py_func", None), "__module__", "") or ""
            if any(module == name or module.startswith(f"{name}.") for name in modules):
                self.announced = True
                print(FIRST_COMPILATION_NOTICE, file=stream or sys.stderr, flush=True)

        def on_end(self, record) -> None:
            pass

    _compilation_listener = _FirstCompilation()
    event.register("numba:compile", _compilation_listener)
    return True
