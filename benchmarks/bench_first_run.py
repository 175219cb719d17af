"""A first ``crfstereo demo`` against a second one: cold Numba cache, then warm (issue 25).

Usage:
    .venv/bin/python benchmarks/bench_first_run.py [--source src] [--label after]
        [--note "training paused"] [--warmup-workers 1 2]
        [--output benchmarks/results/first_run_demo_after.json]

Runs ``crfstereo demo --output DIR`` twice, each in a fresh process, with one new, empty
``NUMBA_CACHE_DIR``: first cold (every kernel compiles), then warm (every kernel loads from that
cache). Records each run's wall time as the parent sees it (interpreter start to exit, what a
user waits for), their ratio, whether the first-run notice appeared on stderr (it must on the
cold run and must not on the warm one), the printed table, and the compile seconds of every
kernel and kernel family: a ``sitecustomize`` hook put first on ``PYTHONPATH`` records Numba's
``numba:compile`` events in every Python process of the run, the demo's and any it starts, each
outermost compilation once (the helpers it compiles inside count towards it), as wall seconds in
its process and as that process's CPU seconds (the fair sum when processes compile side by side
and share the cores: their wall seconds overlap). ``--source``
picks the ``src`` folder whose crfstereo runs (e.g. a ``git worktree`` of an older commit).
Correctness, checked after timing: both runs exit 0 and write byte-identical ``disparity.pfm``;
the file's SHA-256 is recorded so that two JSONs (before and after a change) can be compared.
``--warmup-workers 1 2`` also times ``crfstereo warmup --workers N`` alone, each N with a new,
empty cache (code that has the command): what compiling in parallel gains on this machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from _common import environment

HERE = Path(__file__).resolve().parent
NOTICE = "crfstereo: compiling CPU kernels once"
# The kernel families: the module each kernel is defined in.
FAMILIES = {
    "crfstereo.crf._lattice_build_numba": "lattice build",
    "crfstereo.crf._lattice_filter_numba": "lattice filter (splat, blur, slice)",
    "crfstereo.crf._softmax_numba": "CRF softmax and marginals",
    "crfstereo.crf._separable_numba": "separable filter",
    "crfstereo.crf._mean_field_numba": "mean field",
    "crfstereo.sgm._numba": "SGM",
    "crfstereo.cost._numba": "cost volume",
    "crfstereo.readout._numba": "read-out (winner-take-all)",
    "crfstereo.postprocess._numba": "post-processing",
    "crfstereo.losses._numba": "losses",
}
HOOK = """
import atexit, json, os, time
try:
    from numba.core import event
except ImportError:
    event = None
if event is not None:
    _records, _starts = [], []

    class _Recorder(event.Listener):
        def on_start(self, record):
            _starts.append((time.perf_counter(), time.process_time()))

        def on_end(self, record):
            start, cpu_start = _starts.pop()
            seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
            if _starts:
                return  # compiled inside an outer kernel's compilation: counted there
            data = record.data or {}
            function = getattr(data.get("dispatcher"), "py_func", None)
            _records.append({
                "module": getattr(function, "__module__", "?"),
                "kernel": getattr(function, "__qualname__", "?"),
                "signature": str(data.get("args")),
                "seconds": seconds,
                "cpu_seconds": cpu_seconds,
                "pid": os.getpid(),
            })

    event.register("numba:compile", _Recorder())

    def _write():
        if _records:
            with open(os.environ["CRFSTEREO_BENCH_COMPILE_LOG"], "a") as log:
                for record in _records:
                    log.write(json.dumps(record) + "\\n")

    atexit.register(_write)
"""
DEMO = "import sys; from crfstereo.cli import main; sys.exit(main(sys.argv[1:]))"


def _table(stdout: str) -> list[dict]:
    """The demo's printed rows: pipeline, bad1, bad3, EPE, seconds, warm-up seconds."""
    rows = []
    for line in stdout.splitlines():
        words = line.split()
        if len(words) == 6:
            try:
                numbers = [float(word) for word in words[1:]]
            except ValueError:
                continue
            keys = ("bad1", "bad3", "epe", "seconds", "warm_up_seconds")
            rows.append({"pipeline": words[0], **dict(zip(keys, numbers, strict=True))})
    return rows


def _environment(source: Path, cache: Path, hook: Path, log: Path) -> dict[str, str]:
    """This environment with Numba's cache at ``cache``, ``source`` (and the compile-log hook)
    first on the path, compilations logged to ``log``."""
    environment_variables = dict(os.environ)
    environment_variables.update(
        NUMBA_CACHE_DIR=str(cache),
        PYTHONPATH=os.pathsep.join([str(hook), str(source)]),
        CRFSTEREO_BENCH_COMPILE_LOG=str(log),
    )
    return environment_variables


def _run_demo(source: Path, cache: Path, hook: Path, output: Path, log: Path) -> dict:
    environment_variables = _environment(source, cache, hook, log)
    command = [sys.executable, "-c", DEMO, "demo", "--output", str(output)]
    load_before = list(os.getloadavg())
    start = time.perf_counter()
    completed = subprocess.run(
        command, capture_output=True, text=True, env=environment_variables, check=False
    )
    seconds = time.perf_counter() - start
    compilations = (
        [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    )
    families: dict[str, float] = {}
    cpu_families: dict[str, float] = {}
    for record in compilations:
        family = FAMILIES.get(record["module"], record["module"])
        families[family] = families.get(family, 0.0) + record["seconds"]
        cpu_families[family] = cpu_families.get(family, 0.0) + record["cpu_seconds"]
    disparity = output / "disparity.pfm"
    return {
        "seconds": seconds,
        "returncode": completed.returncode,
        "notice_on_stderr": NOTICE in completed.stderr,
        "stderr": completed.stderr[-4000:],
        "table": _table(completed.stdout),
        "disparity_sha256": hashlib.sha256(disparity.read_bytes()).hexdigest()
        if disparity.is_file()
        else None,
        "processes_compiling": len({record["pid"] for record in compilations}),
        "compile_seconds_total": sum(record["seconds"] for record in compilations),
        "compile_cpu_seconds_total": sum(record["cpu_seconds"] for record in compilations),
        "compile_seconds_by_family": dict(sorted(families.items(), key=lambda item: -item[1])),
        "compile_cpu_seconds_by_family": dict(
            sorted(cpu_families.items(), key=lambda item: -item[1])
        ),
        "compilations": sorted(compilations, key=lambda record: -record["seconds"]),
        "load_average_before": load_before,
        "load_average_after": list(os.getloadavg()),
    }


def _run_warmup(source: Path, cache: Path, hook: Path, log: Path, workers: int) -> dict:
    environment_variables = _environment(source, cache, hook, log)
    command = [sys.executable, "-c", DEMO, "warmup", "--workers", str(workers)]
    start = time.perf_counter()
    completed = subprocess.run(
        command, capture_output=True, text=True, env=environment_variables, check=False
    )
    seconds = time.perf_counter() - start
    compilations = [json.loads(line) for line in log.read_text().splitlines()]
    return {
        "workers": workers,
        "seconds": seconds,
        "returncode": completed.returncode,
        "stdout": completed.stdout.strip(),
        "processes_compiling": len({record["pid"] for record in compilations}),
        "compile_cpu_seconds_total": sum(record["cpu_seconds"] for record in compilations),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=HERE.parent / "src")
    parser.add_argument("--label", default="", help="recorded as is (e.g. before, after)")
    parser.add_argument("--note", default="", help="recorded as is (e.g. the machine's state)")
    parser.add_argument("--warmup-workers", type=int, nargs="*", default=[])
    parser.add_argument("--output", type=Path, help="also write the JSON here")
    args = parser.parse_args()
    source = args.source.resolve()
    commit = subprocess.run(
        ["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no", "."],
        capture_output=True,
        text=True,
    ).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="crfstereo-first-run-") as folder:
        folder = Path(folder)
        (folder / "hook").mkdir()
        (folder / "hook" / "sitecustomize.py").write_text(HOOK)
        cache = folder / "numba-cache"  # new and empty: the cold run fills it
        runs = {}
        for name in ("cold", "warm"):
            runs[name] = _run_demo(
                source, cache, folder / "hook", folder / name, folder / f"{name}.jsonl"
            )
            print(f"{name}: {runs[name]['seconds']:.1f} s", file=sys.stderr, flush=True)
        warmups = []
        for workers in args.warmup_workers:
            cache = folder / f"warmup-cache-{workers}"
            log = folder / f"warmup-{workers}.jsonl"
            warmups.append(_run_warmup(source, cache, folder / "hook", log, workers))
            print(f"warmup --workers {workers}: {warmups[-1]['seconds']:.1f} s", file=sys.stderr)
    cold, warm = runs["cold"], runs["warm"]
    record = {
        "benchmark": "first crfstereo demo (empty NUMBA_CACHE_DIR) against a second (same cache)",
        "label": args.label,
        "note": args.note,
        "command": "crfstereo demo --output DIR (each in a fresh process)",
        "source": str(source),
        "commit": commit,
        "uncommitted_changes_in_source": bool(dirty),
        "cold_seconds": cold["seconds"],
        "warm_seconds": warm["seconds"],
        "cold_over_warm": cold["seconds"] / warm["seconds"],
        "target_cold_over_warm": 3.0,
        "notice_cold": cold["notice_on_stderr"],
        "notice_warm": warm["notice_on_stderr"],
        "compile_seconds_by_family_cold": cold["compile_seconds_by_family"],
        "compile_cpu_seconds_by_family_cold": cold["compile_cpu_seconds_by_family"],
        "environment": environment(torch, torch.device("cpu")),
        "warmup_alone": warmups,
        "runs": runs,
    }
    text = json.dumps(record, indent=2)
    print(text)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    failures = [
        message
        for failed, message in (
            (cold["returncode"] != 0 or warm["returncode"] != 0, "a demo run failed"),
            (not cold["notice_on_stderr"], "no first-run notice on the cold run"),
            (warm["notice_on_stderr"], "the first-run notice on the warm run"),
            (warm["compilations"] != [], "the warm run compiled kernels"),
            (any(run["returncode"] != 0 for run in warmups), "a warmup run failed"),
            (
                cold["disparity_sha256"] != warm["disparity_sha256"],
                "cold and warm disparity.pfm differ",
            ),
        )
        if failed
    ]
    if failures:
        raise SystemExit("bench_first_run: " + "; ".join(failures))


if __name__ == "__main__":
    main()
