"""Small real test images for the CRF tests (skimage's embedded Middlebury motorcycle)."""

from __future__ import annotations

import numpy as np
import pytest
import torch


def motorcycle_crop(top: int, left: int, height: int, width: int, dtype=torch.float64):
    """``(1, 3, height, width)`` crop of skimage's stereo_motorcycle left image in [0, 1]."""
    import skimage.data

    image = skimage.data.stereo_motorcycle()[0][top : top + height, left : left + width]
    return torch.tensor(np.ascontiguousarray(image) / 255.0, dtype=dtype).permute(2, 0, 1)[None]


@pytest.fixture(scope="session")
def crop():
    """``crop(top, left, height, width)``: a real RGB crop, see :func:`motorcycle_crop`."""
    return motorcycle_crop


@pytest.fixture(autouse=True)
def _single_thread():
    """The CRF tests use tiny inputs: one thread (torch and the Numba kernels) avoids
    oversubscription on busy CPUs."""
    from crfstereo import runtime

    threads = torch.get_num_threads()
    runtime.set_num_threads(1)
    yield
    runtime.set_num_threads(None)
    torch.set_num_threads(threads)
