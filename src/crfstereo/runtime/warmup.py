"""Compiling the demo's CPU kernels before their first call, in parallel (``crfstereo warmup``).

Numba compiles a kernel the first time it is called with new argument types, and, every kernel
here being ``cache=True``, writes the machine code to its on-disk cache (``NUMBA_CACHE_DIR``,
else ``__pycache__`` beside the source), which later processes load in milliseconds. A process
compiles one kernel at a time (Numba holds a global compiler lock), so a first run leaves every
other core idle for as long as the compilation takes (``docs/results.md``, "The first run").

``demo_kernels.json`` lists the kernel specialisations (function and argument types) that the
demo's pipelines compile, which pipelines need each, and the seconds each took to compile,
recorded from Numba's ``"numba:compile"`` events by ``tools/record_demo_kernels.py``.
:func:`compile_kernels` compiles such a list with several processes: each takes the longest
entry no process has taken yet (a claim file per entry) and compiles it, or loads it where the
cache has it, so the cache ends up complete and every entry compiled once. This process starts
the others at its first cache miss: with a warm cache it only loads the listed kernels (what the
first calls would do anyway) and starts nothing. Only the listed specialisations compile; every
other dtype and layout stays lazy. An entry whose function no longer exists is skipped, and a
kernel the list lacks compiles at its first call as before, so a stale list costs time, never
a result.

Example:
    >>> report = compile_kernels(demo_kernels(["sgm"]), workers=2)  # doctest: +SKIP
    >>> report.compiled + report.loaded == report.kernels  # doctest: +SKIP
    True
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = [
    "KERNELS_FILE",
    "KernelSpecialization",
    "WarmupReport",
    "compile_kernels",
    "demo_kernels",
    "describe_type",
    "parse_type",
    "recording_compilations",
]

#: The kernels the demo's pipelines compile (``tools/record_demo_kernels.py`` writes it).
KERNELS_FILE = Path(__file__).with_name("demo_kernels.json")


@dataclass(frozen=True)
class KernelSpecialization:
    """One compiled specialisation of a Numba kernel.

    Attributes:
        module: the module defining the kernel, e.g. ``"crfstereo.sgm._numba"``.
        function: its name in that module, e.g. ``"scan_direction"``.
        arguments: the argument types as :func:`describe_type` writes them.
        pipelines: the pipelines whose run compiles it.
        seconds: its measured compile time (the longest are taken first).
    """

    module: str
    function: str
    arguments: tuple[str, ...]
    pipelines: tuple[str, ...] = ()
    seconds: float = 0.0

    @property
    def name(self) -> str:
        return f"{self.module}.{self.function}"

    def dispatcher(self):
        """The Numba dispatcher (imports its module)."""
        return getattr(importlib.import_module(self.module), self.function)

    def signature(self) -> tuple:
        """The argument types as Numba types."""
        return tuple(parse_type(text) for text in self.arguments)


@dataclass(frozen=True)
class WarmupReport:
    """What :func:`compile_kernels` did.

    Attributes:
        kernels: listed specialisations.
        compiled: those compiled (cache misses), in any of the processes.
        loaded: those found compiled (in the cache, or already in this process).
        skipped: ``"module.function: why"`` of entries that no longer resolve.
        processes: processes that took part (1: this one alone, e.g. a warm cache).
        seconds: wall time.
        compile_seconds: seconds spent compiling, summed over the processes.
        failed_helpers: helper processes that exited with an error (their unfinished entries
            compile at their first call).
    """

    kernels: int
    compiled: int
    loaded: int
    skipped: tuple[str, ...]
    processes: int
    seconds: float
    compile_seconds: float
    failed_helpers: int = 0


# --- argument types as text ------------------------------------------------------------------


def describe_type(numba_type) -> str:
    """``"float32[:, ::1]"`` (C-contiguous), ``"bool[:, :]"`` (any layout), ``"::1"`` first for
    Fortran order, a ``"readonly "`` prefix for read-only arrays; scalars by name (``"int64"``,
    ``"float32"``, ``"bool"``).

    Raises:
        ValueError: a type the list cannot hold (anything but arrays of numbers and scalars).
    """
    from numba.core import types

    if isinstance(numba_type, types.Array):
        if not numba_type.aligned:
            raise ValueError(f"expected an aligned array type, got {numba_type}")
        dtype = describe_type(numba_type.dtype)
        ndim, layout = numba_type.ndim, numba_type.layout
        axes = [":"] * ndim
        if layout == "C":
            axes[-1] = "::1"
        elif layout == "F":
            axes[0] = "::1"
        prefix = "" if numba_type.mutable else "readonly "
        return f"{prefix}{dtype}[{', '.join(axes)}]"
    if isinstance(numba_type, types.Boolean):
        return "bool"
    if isinstance(numba_type, (types.Integer, types.Float)):
        return str(numba_type)
    raise ValueError(
        f"expected an array or a number type, got {numba_type}; a kernel taking it cannot be "
        "listed for crfstereo warmup"
    )


def parse_type(text: str):
    """The Numba type :func:`describe_type` wrote as ``text``."""
    from numba.core import types

    readonly = text.startswith("readonly ")
    body = text.removeprefix("readonly ")
    if "[" not in body:
        if body == "bool":
            return types.boolean
        scalar = getattr(types, body, None)
        if not isinstance(scalar, (types.Integer, types.Float)):
            raise ValueError(f"expected a number type like 'int64' or 'float32', got {text!r}")
        return scalar
    name, _, axes_text = body.partition("[")
    axes = [axis.strip() for axis in axes_text.rstrip("]").split(",")]
    if axes[-1] == "::1" and all(axis == ":" for axis in axes[:-1]):
        layout = "C"
    elif axes[0] == "::1" and all(axis == ":" for axis in axes[1:]):
        layout = "F"
    elif all(axis == ":" for axis in axes):
        layout = "A"
    else:
        raise ValueError(f"expected axes ':' with '::1' first or last, got {text!r}")
    return types.Array(parse_type(name), len(axes), layout, readonly=readonly)


# --- the list ----------------------------------------------------------------------------------


def demo_kernels(pipelines: Iterable[str] | None = None) -> list[KernelSpecialization]:
    """The listed specialisations that any of ``pipelines`` compiles (``None``: all), longest
    compilation first."""
    entries = json.loads(KERNELS_FILE.read_text())["kernels"]
    wanted = None if pipelines is None else set(pipelines)
    kernels = [
        KernelSpecialization(
            module=entry["module"],
            function=entry["function"],
            arguments=tuple(entry["arguments"]),
            pipelines=tuple(entry["pipelines"]),
            seconds=float(entry["seconds"]),
        )
        for entry in entries
        if wanted is None or wanted & set(entry["pipelines"])
    ]
    return sorted(kernels, key=lambda kernel: -kernel.seconds)


@contextlib.contextmanager
def recording_compilations(prefix: str = "crfstereo.") -> Iterator[list[dict]]:
    """Collect every outermost Numba compilation of a kernel defined in a module starting with
    ``prefix`` while the block runs: ``{"module", "function", "arguments", "seconds"}`` each
    (Numba's ``"numba:compile"`` events, which fire on cache misses only; helpers compiled
    inside a kernel's compilation count towards that kernel)."""
    from numba.core import event

    records: list[dict] = []
    starts: list[float] = []

    class _Recorder(event.Listener):
        def on_start(self, record) -> None:
            starts.append(time.perf_counter())

        def on_end(self, record) -> None:
            seconds = time.perf_counter() - starts.pop()
            function = getattr((record.data or {}).get("dispatcher"), "py_func", None)
            module = getattr(function, "__module__", "") or ""
            if starts or not module.startswith(prefix):
                return
            arguments = [describe_type(kind) for kind in record.data["args"]]
            records.append(
                {
                    "module": module,
                    "function": function.__qualname__,
                    "arguments": arguments,
                    "seconds": seconds,
                }
            )

    recorder = _Recorder()
    event.register("numba:compile", recorder)
    try:
        yield records
    finally:
        event.unregister("numba:compile", recorder)


# --- compiling -----------------------------------------------------------------------------


def _claim(claims: Path, index: int) -> bool:
    try:
        os.close(os.open(claims / f"{index}.claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def _compile_claimed(kernels: Sequence[KernelSpecialization], claims: Path) -> list[dict]:
    """Compile (or load) every entry no other process has claimed, in order; one record each."""
    done = []
    for index, kernel in enumerate(kernels):
        if not _claim(claims, index):
            continue
        start = time.perf_counter()
        try:
            dispatcher = kernel.dispatcher()
            signature = kernel.signature()
            misses = sum(dispatcher.stats.cache_misses.values())
            dispatcher.compile(signature)
        except (ImportError, AttributeError, ValueError, TypeError) as error:
            # the list is older than the code: this kernel compiles at its first call instead
            done.append({"kernel": kernel.name, "skipped": f"{type(error).__name__}: {error}"})
            continue
        compiled = sum(dispatcher.stats.cache_misses.values()) > misses
        seconds = time.perf_counter() - start
        done.append({"kernel": kernel.name, "compiled": compiled, "seconds": seconds})
    return done


@contextlib.contextmanager
def _on_first_compilation(callback) -> Iterator[None]:
    from numba.core import event

    class _FirstMiss(event.Listener):
        called = False

        def on_start(self, record) -> None:
            if not self.called:
                self.called = True
                callback()

        def on_end(self, record) -> None:
            pass

    listener = _FirstMiss()
    event.register("numba:compile", listener)
    try:
        yield
    finally:
        event.unregister("numba:compile", listener)


def compile_kernels(
    kernels: Sequence[KernelSpecialization], *, workers: int | None = None
) -> WarmupReport:
    """Compile ``kernels`` into Numba's on-disk cache with up to ``workers`` processes.

    This process goes through the list (longest first) and starts ``workers - 1`` helper
    processes (``python warmup.py``: this file as a script) at its first cache miss; each process
    takes the next entry nobody has taken. With a warm cache this process loads every entry
    and starts no helper.

    Args:
        kernels: e.g. :func:`demo_kernels`.
        workers: processes compiling at once (default: :func:`crfstereo.runtime.num_threads`,
            the cores this process may use); 1 compiles in this process alone.

    Returns:
        A :class:`WarmupReport`; with Numba missing, one of zero kernels.
    """
    from crfstereo.runtime import num_threads, numba_available

    start = time.perf_counter()
    if not numba_available() or not kernels:
        return WarmupReport(0, 0, 0, (), 1, 0.0, 0.0)
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"expected workers >= 1 or None, got {workers!r}")
    workers = min(num_threads() if workers is None else workers, len(kernels))
    with tempfile.TemporaryDirectory(prefix="crfstereo-warmup-") as folder:
        claims = Path(folder)
        (claims / "kernels.json").write_text(json.dumps([asdict(kernel) for kernel in kernels]))
        helpers: list[subprocess.Popen] = []

        def start_helpers() -> None:
            # this file as a script, not -m crfstereo.runtime.warmup: no package __init__ runs
            # (see _import_without_packages)
            command = [sys.executable, str(Path(__file__).resolve()), str(claims)]
            helpers.extend(
                subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
                for _ in range(workers - 1)
            )

        try:
            with _on_first_compilation(start_helpers):
                done = _compile_claimed(kernels, claims)
        except BaseException:
            for helper in helpers:  # no helper outlives its claims folder
                helper.kill()
                helper.wait()
            raise
        failed = sum(helper.wait() != 0 for helper in helpers)
        for path in sorted(claims.glob("done-*.json")):
            done += json.loads(path.read_text())
    finished = [record for record in done if "skipped" not in record]
    return WarmupReport(
        kernels=len(kernels),
        compiled=sum(record["compiled"] for record in finished),
        loaded=sum(not record["compiled"] for record in finished),
        skipped=tuple(
            f"{entry['kernel']}: {entry['skipped']}" for entry in done if "skipped" in entry
        ),
        processes=1 + len(helpers),
        seconds=time.perf_counter() - start,
        compile_seconds=sum(record["seconds"] for record in finished if record["compiled"]),
        failed_helpers=failed,
    )


def _import_without_packages(root: Path) -> None:
    """Let ``import crfstereo.crf._softmax_numba`` (say) run that module alone: every package
    under ``root`` (the folder holding ``crfstereo``) is registered as an empty module with its
    folder as its path, so no package ``__init__`` runs. A helper process compiles kernels
    only, and those ``__init__`` import PyTorch and the pipelines (about 2 s of CPU on these
    cores before its first compilation, while the demo's process compiles alone); the kernel
    modules themselves import NumPy and Numba. For the helper processes only."""
    import importlib.abc
    import importlib.machinery
    import types

    class _EmptyPackages(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            folder = root.joinpath(*name.split("."))
            if name.split(".")[0] != "crfstereo" or not (folder / "__init__.py").is_file():
                return None  # a module (found as usual), or not crfstereo's
            spec = importlib.machinery.ModuleSpec(name, _EmptyLoader(), is_package=True)
            spec.submodule_search_locations = [str(folder)]
            return spec

    class _EmptyLoader(importlib.abc.Loader):
        def create_module(self, spec):
            return types.ModuleType(spec.name)

        def exec_module(self, module) -> None:
            pass

    sys.meta_path.insert(0, _EmptyPackages())


def _helper(claims: Path) -> int:
    """A helper process of :func:`compile_kernels`: compile the entries nobody has taken."""
    entries = json.loads((claims / "kernels.json").read_text())
    kernels = [
        KernelSpecialization(
            **{
                **entry,
                "arguments": tuple(entry["arguments"]),
                "pipelines": tuple(entry["pipelines"]),
            }
        )
        for entry in entries
    ]
    done = _compile_claimed(kernels, claims)
    result = claims / f"done-{os.getpid()}.json"
    partial = result.with_suffix(".partial")
    partial.write_text(json.dumps(done))
    partial.replace(result)
    return 0


if __name__ == "__main__":
    # run as a script by compile_kernels: the folder holding crfstereo replaces this one on the
    # path, and crfstereo's packages import empty (_import_without_packages)
    _root = Path(__file__).resolve().parents[2]
    sys.path[0] = str(_root)
    _import_without_packages(_root)
    sys.exit(_helper(Path(sys.argv[1])))
