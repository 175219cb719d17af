"""Benchmark: the fused compatibility + unary + mask + softmax kernel of the Numba mean field
against the previous two passes (the logits kernel that preceded it, kept here as
``_banded_logits_reference``, then ``torch.softmax``).

    python benchmarks/bench_fused_softmax.py [--height 375 --width 1242 --labels 228]
        [--iterations 5] [--image PATH] [--repeats 3] [--no-forward] [--output result.json]

Inputs as ``benchmarks/bench_crf.py`` (seeded N(0, 1) unary energies, the image resized to
H x W, the paper's widths, weights and banded ``mu``). One ``mean_field`` forward records the
message buffer that enters the compatibility step of its third iteration (real logit spreads,
which decide how many exponentials underflow); on copies of it both versions run alternately,
``--repeats`` times each, without and with a match mask (``x - d < 0`` invalid), in float32.
Then the whole forward runs alternately with the fused kernel and with the previous two passes
(reconstructed by patching the fused kernel's name in ``_mean_field_numba``). After timing:
the logits of both versions bit for bit, ``q`` against ``torch.softmax`` of those logits
(max relative error where ``q > 1e-30``, max absolute error, row sums, masked entries exactly 0).
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import add_crf_arguments, environment, run_benchmark


def _banded_logits_reference():
    """The previous logits kernel (``banded_logits``, removed from the package when
    ``banded_softmax`` replaced it), compiled here: the "old" of this benchmark."""
    import numpy as np
    from numba import njit, prange

    from crfstereo.crf._softmax_numba import _BLOCK, _energy_rows, _logits_row

    @njit(parallel=True)
    def banded_logits(message, energy, diagonals, invalid, masked, fill):
        M, D = message.shape
        K = diagonals.shape[0]
        last = invalid.shape[0] - 1
        for block in prange((M + _BLOCK - 1) // _BLOCK):
            padded = np.zeros(D + 2 * (K // 2), message.dtype)
            local = np.empty((_BLOCK, D), message.dtype)
            start, stop = block * _BLOCK, min(M, (block + 1) * _BLOCK)
            rows = _energy_rows(energy, start, stop, local)
            for pixel in range(start, stop):
                row_mask = invalid[min(pixel, last)]
                _logits_row(
                    message[pixel], padded, rows[pixel - start], diagonals, row_mask, masked, fill
                )

    return banded_logits


def _worker(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from crfstereo.crf import _mean_field_numba as fused
    from crfstereo.crf import mean_field, paper_compatibility
    from crfstereo.crf.benchmark import PAPER, load_benchmark_image
    from crfstereo.crf.mean_field import _masked_logit
    from crfstereo.runtime import numba_threads

    torch.set_grad_enabled(False)
    banded_logits = _banded_logits_reference()
    D, H, W = args.labels, args.height, args.width
    rgb = load_benchmark_image(args.image, H, W)
    image = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0
    unary = torch.randn(1, D, H, W, generator=torch.Generator().manual_seed(0))
    options = dict(
        theta_alpha=PAPER["theta_alpha"],
        theta_beta=PAPER["theta_beta"],
        theta_gamma=PAPER["theta_gamma"],
        kernel_weights=(PAPER["w1"], PAPER["w2"]),
        compatibility=paper_compatibility(D),
        num_iterations=args.iterations,
        engine="numba",
    )
    new_kernel = fused.banded_softmax
    recorded = {}

    def recording(message, *rest):
        recorded["calls"] = recorded.get("calls", 0) + 1
        if recorded["calls"] == 3:  # q0, iteration 1, then iteration 2's messages
            recorded["message"] = message.copy()
        return new_kernel(message, *rest)

    mean_field(unary[:, :, :16, :16], image[:, :, :16, :16], **options)  # compile / load
    fused.banded_softmax = recording
    mean_field(unary, image, **options)
    fused.banded_softmax = new_kernel
    message0 = recorded.pop("message")
    M = H * W
    energy = unary.reshape(D, M).t().contiguous().numpy()
    band = fused.band_of(paper_compatibility(D)).astype(np.float32)
    fill = _masked_logit(torch.float32)
    columns = np.tile(np.arange(W), H)
    mask = columns[:, None] < np.arange(D)[None, :]  # no match where x - d < 0
    message = np.empty_like(message0)
    q = np.empty_like(message0)
    q_tensor, message_tensor = torch.from_numpy(q), torch.from_numpy(message)

    def old(invalid, masked):
        banded_logits(message, energy, band, invalid, masked, fill)
        torch.softmax(message_tensor, dim=-1, out=q_tensor)

    def new(invalid, masked):
        one = np.float32(1.0)
        fused.banded_softmax(message, energy, one, band, invalid, masked, fill, q, message)

    numba_threads()
    record = {"kernel": {}}
    for name, invalid, masked in [
        ("unmasked", np.zeros((1, D), np.bool_), False),
        ("masked", mask, True),
    ]:
        for function in (old, new):  # warm-up
            np.copyto(message, message0)
            function(invalid, masked)
        times = {"old": [], "new": []}
        for _ in range(args.repeats):
            for key, function in (("old", old), ("new", new)):
                np.copyto(message, message0)
                start = time.perf_counter()
                function(invalid, masked)
                times[key].append(time.perf_counter() - start)
        np.copyto(message, message0)
        old(invalid, masked)
        old_logits, old_q = message.copy(), q.copy()
        np.copyto(message, message0)
        new(invalid, masked)
        reference = torch.softmax(torch.from_numpy(message), dim=-1).numpy()
        large = reference > 1e-30
        relative = np.abs(q - reference)[large] / reference[large]
        logits = torch.from_numpy(message)
        record["kernel"][name] = {
            "old_seconds": times["old"],
            "new_seconds": times["new"],
            "old_median_s": statistics.median(times["old"]),
            "new_median_s": statistics.median(times["new"]),
            "new_over_old": statistics.median(times["new"]) / statistics.median(times["old"]),
            "logits_identical": bool(np.array_equal(message, old_logits)),
            "q_max_relative_error_vs_torch_softmax": float(relative.max()),
            "q_max_abs_error_vs_torch_softmax": float(np.abs(q - reference).max()),
            "q_max_abs_diff_vs_old": float(np.abs(q - old_q).max()),
            "row_sum_max_error": float(np.abs(q.sum(axis=1, dtype=np.float64) - 1).max()),
            "masked_entries_max": float(q[mask].max()) if masked else None,
            "finite": bool(np.isfinite(q).all()),
            "logit_spread_median": None
            if masked
            else float(torch.median(logits.max(dim=1).values - logits.min(dim=1).values)),
            "share_of_exps_below_exp_minus_80": float(
                (logits - logits.max(dim=1, keepdim=True).values < -80).float().mean()
            ),
        }
    if args.forward:

        def two_passes(message, energy, energy_scale, diagonals, invalid, masked, fill, q, logits):
            # (the logits over the message, also where the caller asks for none: it drops them;
            # mean_field runs here without a unary scale)
            assert energy_scale == 1.0
            banded_logits(message, energy, diagonals, invalid, masked, fill)
            torch.softmax(torch.from_numpy(message), dim=-1, out=torch.from_numpy(q))

        forward = {"old": [], "new": []}
        results = {}
        for _ in range(args.repeats):
            for key, kernel in (("old", two_passes), ("new", new_kernel)):
                fused.banded_softmax = kernel
                start = time.perf_counter()
                results[key] = mean_field(unary, image, **options).q
                forward[key].append(time.perf_counter() - start)
        fused.banded_softmax = new_kernel
        record["forward"] = {
            "old_seconds": forward["old"],
            "new_seconds": forward["new"],
            "old_median_s": statistics.median(forward["old"]),
            "new_median_s": statistics.median(forward["new"]),
            "q_max_abs_diff": float((results["old"] - results["new"]).abs().max()),
            "argmax_agreement": float(
                (results["old"].argmax(1) == results["new"].argmax(1)).float().mean()
            ),
        }
    record.update(
        size={"height": H, "width": W, "labels": D, "rows": M, "iterations": args.iterations},
        dtype="float32",
        environment=environment(torch, torch.device("cpu")),
    )
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_crf_arguments(parser)
    parser.add_argument(
        "--no-forward", dest="forward", action="store_false", help="time the kernels only"
    )
    run_benchmark(parser, _worker, __file__)


if __name__ == "__main__":
    main()
