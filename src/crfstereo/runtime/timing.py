"""Per-stage wall-clock times of a pipeline run, recorded only when asked for.

Parts of a pipeline mark their work with :func:`stage`; a caller that wants the times wraps the
run in :func:`record_stages` and gets a dict ``{path: seconds}``. Nested stages get paths joined
by ``/`` (``"readout/sgm"``: SGM inside the read-out stage); a stage entered several times (SGM
on both views) adds up. Outside :func:`record_stages`, :func:`stage` only reads a context
variable, so the marks cost nothing measurable in normal runs.

Example:
    >>> with record_stages() as times:
    ...     with stage("cost"):
    ...         pass
    ...     with stage("readout"):
    ...         with stage("sgm"):
    ...             pass
    >>> sorted(times)
    ['cost', 'readout', 'readout/sgm']

On CUDA the times are host times: :func:`stage` synchronises the device at both ends while
recording, so a stage's kernels are charged to it.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

__all__ = ["record_stages", "stage"]

# (times being recorded, the current stage path) or None when nothing records.
_recording: ContextVar[tuple[dict[str, float], str] | None] = ContextVar(
    "crfstereo_stage_times", default=None
)


@contextmanager
def record_stages() -> Iterator[dict[str, float]]:
    """Record the :func:`stage` times of the work inside; yields the dict being filled."""
    times: dict[str, float] = {}
    token = _recording.set((times, ""))
    try:
        yield times
    finally:
        _recording.reset(token)


def _synchronize() -> None:
    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


@contextmanager
def stage(name: str) -> Iterator[None]:
    """Charge the enclosed work to stage ``name`` (nested in the enclosing stage, if any)."""
    current = _recording.get()
    if current is None:
        yield
        return
    times, parent = current
    path = f"{parent}/{name}" if parent else name
    token = _recording.set((times, path))
    _synchronize()
    start = time.perf_counter()
    try:
        yield
    finally:
        _synchronize()
        times[path] = times.get(path, 0.0) + time.perf_counter() - start
        _recording.reset(token)
