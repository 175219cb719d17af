"""Training losses: on the CRF's label distribution, CE, piecewise-linear (PL) and the 3-px
tolerance loss, each with the paper's entropy penalty (``distribution.py``; the fused CE / PL
pass from the logits and its gradient are compiled in ``_numba.py``); and the self-supervised
photometric loss (SSIM + L1 of the left view rebuilt from the right, ``photometric.py``)."""

from crfstereo.losses.distribution import *  # noqa: F403
from crfstereo.losses.distribution import __all__ as _distribution_all
from crfstereo.losses.photometric import *  # noqa: F403
from crfstereo.losses.photometric import __all__ as _photometric_all

__all__ = [*_distribution_all, *_photometric_all]
