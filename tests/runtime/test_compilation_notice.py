"""The first run's one-line notice before Numba compiles a kernel, and its silence when warm."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from crfstereo.runtime import FIRST_COMPILATION_NOTICE

pytest.importorskip("numba")
pytestmark = pytest.mark.slow  # four fresh interpreters, each importing torch

KERNEL = textwrap.dedent(
    """
    from numba import njit

    @njit(cache=True)
    def add_one(x):
        return x + 1

    @njit(cache=True)
    def add_two(x):
        return x + 2
    """
)
RUN = textwrap.dedent(
    """
    import io, sys
    from crfstereo.runtime import announce_first_compilation
    assert announce_first_compilation(modules=("fake_kernels",))
    assert not announce_first_compilation(modules=("fake_kernels",))  # once per process
    import fake_kernels
    print("result", fake_kernels.add_one(1), fake_kernels.add_two(1))
    """
)


def test_notice_once_on_a_cold_cache_and_never_on_a_warm_one(tmp_path, run_isolated):
    (tmp_path / "fake_kernels.py").write_text(KERNEL)
    cold = run_isolated(RUN, tmp_path, tmp_path / "cache")
    assert cold.stdout.strip() == "result 2 3"
    assert cold.stderr.count(FIRST_COMPILATION_NOTICE) == 1  # two kernels compiled, one line
    warm = run_isolated(RUN, tmp_path, tmp_path / "cache")
    assert warm.stdout.strip() == "result 2 3"
    assert FIRST_COMPILATION_NOTICE not in warm.stderr


def test_other_modules_compiling_say_nothing(tmp_path):
    (tmp_path / "other_kernels.py").write_text(KERNEL)
    script = RUN.replace("import fake_kernels", "import other_kernels as fake_kernels")
    result = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env={"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)},
        cwd=tmp_path,
        timeout=300,
        check=True,
    )
    assert FIRST_COMPILATION_NOTICE not in result.stderr
