"""Record the Numba kernels the demo's pipelines compile (``crfstereo/runtime/demo_kernels.json``).

    .venv/bin/python tools/record_demo_kernels.py [--pipelines crf wta sgm] [--output FILE]

Each pipeline runs the demo's path (``run_demo`` with that pipeline alone, no listed kernels
compiled first) in a fresh process with a new, empty ``NUMBA_CACHE_DIR``, so every kernel it
calls compiles there; Numba's ``"numba:compile"`` events give each outermost compilation's
function, argument types and seconds (``crfstereo.runtime.warmup.recording_compilations``).
An entry compiled by several pipelines lists them all, with the longest of its times.
``crfstereo warmup`` and a cold ``crfstereo demo`` compile this list in parallel. Rerun it
after changing a kernel's argument types or the pipelines' dtypes (a stale list only costs
time: a kernel it lacks compiles at its first call). Takes a few minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORD = """
import json, sys, tempfile
from pathlib import Path
from crfstereo.demo import DemoConfig, run_demo
from crfstereo.runtime.warmup import recording_compilations
with tempfile.TemporaryDirectory() as output, recording_compilations() as records:
    run_demo(DemoConfig(output=Path(output), pipeline=sys.argv[1], compare=(),
                        compile_kernels=False))
print(json.dumps(records))
"""


def _record(pipeline: str) -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="crfstereo-record-") as cache:
        environment = {**os.environ, "NUMBA_CACHE_DIR": cache}
        completed = subprocess.run(
            [sys.executable, "-c", RECORD, pipeline],
            capture_output=True,
            text=True,
            env=environment,
            check=True,
        )
    return json.loads(completed.stdout.strip().splitlines()[-1])


def main() -> None:
    from crfstereo.demo import DemoConfig, default_pipeline
    from crfstereo.runtime.warmup import KERNELS_FILE

    demo = [default_pipeline(), *DemoConfig().compare]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pipelines", nargs="+", default=demo)
    parser.add_argument("--output", type=Path, default=KERNELS_FILE)
    args = parser.parse_args()
    entries: dict[tuple, dict] = {}
    for pipeline in args.pipelines:
        records = _record(pipeline)
        print(f"{pipeline}: {len(records)} kernels, {sum(r['seconds'] for r in records):.1f} s")
        for record in records:
            key = (record["module"], record["function"], tuple(record["arguments"]))
            entry = entries.setdefault(key, {**record, "pipelines": [], "seconds": 0.0})
            entry["pipelines"].append(pipeline)
            entry["seconds"] = round(max(entry["seconds"], record["seconds"]), 2)
    kernels = sorted(entries.values(), key=lambda entry: (entry["module"], entry["function"]))
    document = {
        "about": "Numba kernel specialisations the demo's pipelines compile, with their "
        "compile seconds on the machine that recorded them; written by "
        "tools/record_demo_kernels.py, read by crfstereo.runtime.warmup",
        "kernels": [
            {key: entry[key] for key in ("module", "function", "arguments", "pipelines", "seconds")}
            for entry in kernels
        ],
    }
    args.output.write_text(json.dumps(document, indent=1) + "\n")
    print(f"wrote {len(kernels)} kernels to {args.output}")


if __name__ == "__main__":
    main()
