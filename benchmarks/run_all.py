"""Run every benchmark at the size its target is stated for (``make bench``).

    python benchmarks/run_all.py [--output-dir benchmarks/results]
        [--only cost crf crf-breakdown separable sgm train]

Writes one JSON per benchmark into ``--output-dir`` (the files docs/results.md quotes) and stops
at the first benchmark that fails its correctness checks. The CRF run compares pydensecrf2 and
the SGM run libsgm when the dev extra is installed. Expect tens of minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# The CRF benchmark's appearance kernel runs on a real KITTI image when ../shared/data is here
# (CRFSTEREO_SHARED_DATA, as for the tests), else on the embedded Middlebury pair.
DATA = Path(os.environ.get("CRFSTEREO_SHARED_DATA", HERE.parents[1] / "shared" / "data"))
KITTI_LEFT = DATA / "kitti2015" / "training" / "image_2"

# name -> (script, arguments, output file)
BENCHMARKS = {
    "cost": ("bench_cost_volume.py", ["--repeats", "7"], "cost_volume_375x1242x228.json"),
    "crf": (
        "bench_crf.py",
        ["--height", "375", "--width", "1242", "--labels", "228", "--iterations", "5"]
        + ["--repeats", "1", "--no-backward"],
        "crf_375x1242_forward.json",
    ),
    "crf-breakdown": (
        "bench_crf_breakdown.py",
        ["--height", "375", "--width", "1242", "--labels", "228", "--iterations", "5"],
        "crf_breakdown_375x1242x228.json",
    ),
    "separable": ("bench_separable.py", ["--repeats", "7"], "separable_375x1242x228.json"),
    "sgm": ("bench_sgm.py", ["--directions", "8", "--threads", "0"], "sgm_375x1242x228.json"),
    "train": ("bench_train_step.py", ["--repeats", "3"], "train_step_256x512x228_crf.json"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", type=Path, default=HERE / "results")
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), default=list(BENCHMARKS))
    args = parser.parse_args()
    for name in args.only:
        script, arguments, output = BENCHMARKS[name]
        if name.startswith("crf") and (KITTI_LEFT / "000000_10.png").is_file():
            arguments = [*arguments, "--image", str(KITTI_LEFT / "000000_10.png")]
        command = [sys.executable, str(HERE / script), *arguments]
        command += ["--output", str(args.output_dir / output)]
        print("==", " ".join(command), flush=True)
        subprocess.run(command, check=True)


if __name__ == "__main__":
    main()
