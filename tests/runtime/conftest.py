"""Shared by the compilation tests: a script in a fresh interpreter with its own Numba cache."""

from __future__ import annotations

import subprocess
import sys

import pytest


def _run_isolated(script: str, folder, cache) -> subprocess.CompletedProcess:
    """``script`` in a fresh interpreter run in ``folder`` (on its path), Numba's cache at
    ``cache``, one thread, no other environment."""
    environment = {"NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(folder)}
    environment.update({"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "PATH": "/usr/bin"})
    return subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env=environment,
        cwd=folder,
        timeout=300,
        check=True,
    )


@pytest.fixture
def run_isolated():
    return _run_isolated
