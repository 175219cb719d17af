"""The fused separable smoothness kernel of the Numba mean field (``separable_message``) against
:class:`SeparableGaussian` (PyTorch ``conv2d``) composed with the message's epilogue."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crfstereo import runtime
from crfstereo.crf.separable import SeparableGaussian

pytest.importorskip("numba")

from crfstereo.crf._separable_numba import separable_message  # noqa: E402


def _inputs(batch, height, width, labels, dtype, seed=0):
    """Random ``q`` ``(M, D)``, ``scale``, ``self_coefficient`` ``(M,)``, ``label_weight``
    ``(D,)`` and a prior ``out`` ``(M, D)`` in float64 (cast by the caller)."""
    generator = np.random.default_rng(seed)
    M = batch * height * width
    return (
        generator.random((M, labels)),
        generator.random(M) + 0.5,
        generator.random(M),
        generator.random(labels) + 0.5,
        generator.standard_normal((M, labels)),
    )


def _expected(q, scale, own, label_weight, prior, batch, height, width, theta, accumulate):
    """``prior (+) label_weight * (scale * G(scale * q) - own * q)`` in float64 through the
    PyTorch separable filter."""
    M, D = q.shape
    gaussian = SeparableGaussian.from_width(batch, height, width, theta, dtype=torch.float64)
    scaled = torch.from_numpy(scale[:, None] * q).reshape(batch, height * width, D)
    filtered = gaussian.filter_pixels(scaled).reshape(M, D).numpy()
    message = label_weight * (scale[:, None] * filtered - own[:, None] * q)
    return prior + message if accumulate else message


def _run(q, scale, own, label_weight, prior, height, width, theta, accumulate, strip, dtype):
    taps = SeparableGaussian.from_width(1, height, width, theta, dtype=torch.float64)._taps
    out = prior.astype(dtype)
    separable_message(
        q.astype(dtype),
        height,
        width,
        taps.numpy().astype(dtype),
        scale.astype(dtype),
        own.astype(dtype),
        label_weight.astype(dtype),
        out,
        accumulate,
        strip,
    )
    return out


# (batch, height, width, labels, theta, strip): theta 2.13 (the paper's, 19 taps: groups of
# 8 + 8 + 2 + 1), 1.0 (9 taps: 8 + 1), 0.7 (7 taps: 2 + 2 + 2 + 1); images smaller than the
# radius, 1-pixel rows and columns; strips that leave a remainder of 1 (41 = 5 * 8 + 1,
# 26 = 5 * 5 + 1) or are wider than the image; strip 0 picks the width itself
CASES = [
    (2, 30, 41, 228, 2.13, 8),
    (2, 7, 13, 1, 2.13, 0),
    (1, 1, 17, 5, 2.13, 3),
    (2, 23, 1, 5, 1.0, 0),
    (1, 25, 26, 3, 1.0, 5),
    (2, 12, 19, 228, 0.7, 0),
]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("accumulate", [False, True])
@pytest.mark.parametrize(("batch", "height", "width", "labels", "theta", "strip"), CASES)
def test_separable_message_equals_the_torch_filter(
    dtype, accumulate, batch, height, width, labels, theta, strip
):
    q, scale, own, label_weight, prior = _inputs(batch, height, width, labels, dtype)
    expected = _expected(
        q, scale, own, label_weight, prior, batch, height, width, theta, accumulate
    )
    got = _run(q, scale, own, label_weight, prior, height, width, theta, accumulate, strip, dtype)
    relative = 1e-12 if dtype == np.float64 else 1e-5
    np.testing.assert_allclose(got, expected, rtol=0, atol=relative * np.abs(expected).max())


def test_separable_message_keeps_the_images_of_a_batch_apart():
    # image 1 all zeros: its message must be exactly zero, and image 0's the same bits as alone
    height, width, labels = 9, 21, 228
    q, scale, own, label_weight, prior = _inputs(2, height, width, labels, np.float32)
    q[height * width :] = 0.0
    both = _run(q, scale, own, label_weight, prior, height, width, 2.13, False, 8, np.float32)
    assert not both[height * width :].any()
    alone = _run(
        *(array[: height * width] for array in (q, scale, own)),
        label_weight,
        prior[: height * width],
        height,
        width,
        2.13,
        False,
        8,
        np.float32,
    )
    assert np.array_equal(both[: height * width], alone)


def test_separable_message_does_not_depend_on_the_thread_count():
    q, scale, own, label_weight, prior = _inputs(2, 20, 37, 228, np.float32)
    outputs = []
    try:
        for threads in (1, 2):
            runtime.set_num_threads(threads)
            runtime.numba_threads()
            outputs.append(
                _run(q, scale, own, label_weight, prior, 20, 37, 2.13, True, 0, np.float32)
            )
    finally:
        runtime.set_num_threads(None)
    assert np.array_equal(outputs[0], outputs[1])
