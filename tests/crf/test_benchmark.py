"""crfstereo.crf.benchmark: our side of ``crfstereo bench crf`` (the peer's is
tests/crf/test_peer_pydensecrf.py)."""

from __future__ import annotations

import numpy as np
import pytest

from crfstereo.crf import benchmark
from crfstereo.errors import InputError


def _task(layout: str) -> dict:
    return {
        "settings": benchmark.crf_settings("shipped"),
        "engine": "auto",
        "height": 12,
        "width": 20,
        "num_labels": 7,
        "num_iterations": 3,
        "seed": 2,
        "rgb": benchmark.load_benchmark_image(None, 12, 20),
        "repeats": 1,
        "device": "cpu",
        "threads": None,
        "bilateral_filter": None,
        "spatial_filter": "separable",
        "compatibility": "full",
        "backward": False,
        "reuse_memory": False,
        "unary_layout": layout,
    }


def test_both_unary_layouts_give_the_same_argmax():
    # the layout changes how the fused kernels read the unary, not the values
    pixel_major = benchmark._run_ours(_task("pixel-major"))
    label_major = benchmark._run_ours(_task("label-major"))
    assert np.array_equal(pixel_major["argmax"], label_major["argmax"])
    assert pixel_major["finite"] and pixel_major["max_sum_error"] < 1e-5


def test_an_unknown_unary_layout_is_refused_before_any_work():
    with pytest.raises(InputError, match="unary layout"):
        benchmark.benchmark_crf(
            height=4, width=4, num_labels=2, num_iterations=1, unary_layout="columns"
        )
