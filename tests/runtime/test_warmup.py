"""crfstereo.runtime.warmup: the listed kernels resolve, their types round-trip, and compiling a
list with two processes fills the cache once (the second run only loads, starting nothing)."""

from __future__ import annotations

import inspect
import json
import textwrap

import pytest

from crfstereo.runtime import FIRST_COMPILATION_NOTICE

numba = pytest.importorskip("numba")

from numba.core import types  # noqa: E402

from crfstereo.runtime.warmup import (  # noqa: E402
    KernelSpecialization,
    compile_kernels,
    demo_kernels,
    describe_type,
    parse_type,
)


@pytest.mark.parametrize(
    "numba_type, text",
    [
        (types.Array(types.float32, 2, "C"), "float32[:, ::1]"),
        (types.Array(types.int16, 1, "C"), "int16[::1]"),
        (types.Array(types.boolean, 4, "A"), "bool[:, :, :, :]"),
        (types.Array(types.float64, 3, "F"), "float64[::1, :, :]"),
        (types.Array(types.uint16, 2, "C", readonly=True), "readonly uint16[:, ::1]"),
        (types.int64, "int64"),
        (types.float32, "float32"),
        (types.boolean, "bool"),
    ],
)
def test_argument_types_round_trip(numba_type, text):
    assert describe_type(numba_type) == text
    assert parse_type(text) == numba_type


def test_types_the_list_cannot_hold_are_refused():
    with pytest.raises(ValueError, match="expected an array or a number type"):
        describe_type(types.unicode_type)
    with pytest.raises(ValueError, match="expected a number type"):
        parse_type("unicode_type")
    with pytest.raises(ValueError, match="expected axes"):
        parse_type("float32[::1, ::1]")


def test_every_listed_kernel_resolves_with_its_argument_count():
    kernels = demo_kernels()
    assert kernels and [k.seconds for k in kernels] == sorted(
        (k.seconds for k in kernels), reverse=True
    )
    for kernel in kernels:
        dispatcher = kernel.dispatcher()
        assert isinstance(dispatcher, numba.core.registry.CPUDispatcher), kernel.name
        assert len(kernel.signature()) == len(inspect.signature(dispatcher.py_func).parameters)
        assert set(kernel.pipelines) <= {"crf", "sgm", "wta"}, kernel.name
    names = {(k.module, k.function, k.arguments) for k in kernels}
    assert len(names) == len(kernels)  # each specialisation once


def test_the_list_is_filtered_by_pipeline():
    wta = demo_kernels(["wta"])
    assert wta and all("wta" in kernel.pipelines for kernel in wta)
    assert len(wta) < len(demo_kernels()) and demo_kernels(["census"]) == []


KERNELS = textwrap.dedent(
    """
    from numba import njit

    @njit(cache=True)
    def add(x, y):
        return x + y

    @njit(cache=True)
    def scale(values, factor):
        for i in range(values.shape[0]):
            values[i] *= factor
    """
)
RUN = textwrap.dedent(
    """
    import json
    from crfstereo.runtime import announce_first_compilation
    from crfstereo.runtime.warmup import KernelSpecialization, compile_kernels
    announce_first_compilation(modules=("fake_kernels",))
    kernels = [
        KernelSpecialization("fake_kernels", "add", ("int64", "int64"), seconds=2.0),
        KernelSpecialization("fake_kernels", "add", ("float32", "float32"), seconds=1.5),
        KernelSpecialization("fake_kernels", "scale", ("float64[::1]", "float64"), seconds=1.0),
        KernelSpecialization("fake_kernels", "gone", ("int64",), seconds=0.5),
    ]
    report = compile_kernels(kernels, workers=2)
    print(json.dumps(report.__dict__))
    """
)


def _run(run_isolated, tmp_path):
    completed = run_isolated(RUN, tmp_path, tmp_path / "cache")
    return json.loads(completed.stdout.strip().splitlines()[-1]), completed.stderr


@pytest.mark.slow  # three fresh interpreters (one a helper), each importing torch
def test_two_processes_fill_the_cache_once_and_a_warm_run_starts_none(tmp_path, run_isolated):
    (tmp_path / "fake_kernels.py").write_text(KERNELS)
    cold, stderr = _run(run_isolated, tmp_path)
    assert cold["kernels"] == 4 and cold["compiled"] == 3 and cold["loaded"] == 0
    assert cold["processes"] == 2 and cold["failed_helpers"] == 0
    assert len(cold["skipped"]) == 1 and cold["skipped"][0].startswith("fake_kernels.gone: ")
    assert stderr.count(FIRST_COMPILATION_NOTICE) == 1  # the helper says nothing
    warm, stderr = _run(run_isolated, tmp_path)
    assert warm["compiled"] == 0 and warm["loaded"] == 3 and warm["processes"] == 1
    assert FIRST_COMPILATION_NOTICE not in stderr


def test_nothing_to_compile_starts_nothing():
    report = compile_kernels([])
    assert report.kernels == 0 and report.processes == 1
    with pytest.raises(ValueError, match="expected workers >= 1"):
        compile_kernels([KernelSpecialization("m", "f", ())], workers=0)
