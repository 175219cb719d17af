"""Benchmark: the fused compatibility + softmax (``_softmax_numba.banded_softmax``) with a
Toeplitz ``mu`` applied by one coefficient per diagonal (``toeplitz_band``) against the same band
as rows of coefficients (``band_of``), alternating in one process.

    python benchmarks/bench_toeplitz_band.py [--height 375 --width 1242 --labels 228]
        [--repeats 5] [--output result.json]

Both priors the CRF uses: the paper's ``mu`` (9 diagonals) and the shipped trained CRF's
label-difference prior (``crf-trained-kitti``, 17 diagonals). Inputs: N(0, 5^2) messages and a
label-major N(0, 1) unary ``(1, D, H W)``, as the fused inference reads the caller's volume; no
mask; ``q`` only (an iteration before the last). Medians over ``--repeats`` rounds (the first,
which compiles or loads the kernels, is not kept); after timing, both versions' ``q`` and
logits compared bit for bit.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import environment, run_volume_benchmark


def _worker(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from crfstereo import runtime
    from crfstereo.crf import _mean_field_numba as fused
    from crfstereo.crf.compatibility import paper_compatibility
    from crfstereo.pipeline import build_pipeline

    runtime.set_num_threads(None)
    runtime.numba_threads()
    M, D = args.height * args.width, args.labels
    rng = np.random.default_rng(0)
    message = (rng.standard_normal((M, D), dtype=np.float32)) * 5
    energy = rng.standard_normal((1, D, M), dtype=np.float32)
    mask = np.zeros((1, D), np.bool_)
    one, empty = np.float32(1.0), np.zeros((0, D), np.float32)
    q = np.empty_like(message)
    trained = build_pipeline("crf").regularizer.crf.crf.compatibility.as_matrix(D).detach()
    record: dict = {"size": {"height": args.height, "width": args.width, "labels": D}}
    for name, matrix in (("paper", paper_compatibility(D)), ("label_difference", trained)):
        rows = fused.band_of(matrix).astype(np.float32)
        versions = {"rows": rows, "toeplitz": fused.toeplitz_band(rows)}
        times: dict[str, list[float]] = {key: [] for key in versions}
        for _ in range(args.repeats + 1):
            for key, band in versions.items():
                start = time.perf_counter()
                fused.banded_softmax(message, energy, one, band, mask, False, 0.0, q, empty)
                times[key].append(time.perf_counter() - start)
        outputs = {}
        for key, band in versions.items():  # the logits too (written over a message copy)
            logits, marginals = message.copy(), np.empty_like(q)
            fused.banded_softmax(logits, energy, one, band, mask, False, 0.0, marginals, logits)
            outputs[key] = (logits, marginals)
        medians = {key: statistics.median(value[1:]) for key, value in times.items()}
        record[name] = {
            "diagonals": int(rows.shape[0]),
            "seconds": {key: value[1:] for key, value in times.items()},
            "median_s": medians,
            "toeplitz_over_rows": medians["toeplitz"] / medians["rows"],
            "bit_identical": all(
                np.array_equal(a, b)
                for a, b in zip(outputs["rows"], outputs["toeplitz"], strict=True)
            ),
        }
    record.update(environment(torch, torch.device("cpu")))
    return record


def main() -> None:
    run_volume_benchmark(_worker, __file__, __doc__.splitlines()[0])


if __name__ == "__main__":
    main()
