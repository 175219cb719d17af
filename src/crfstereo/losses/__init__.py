"""Training losses on the CRF's label distribution: CE, piecewise-linear (PL) and the 3-px
tolerance loss, each with the paper's entropy penalty (``distribution.py``; the fused CE / PL
pass from the logits and its gradient are compiled in ``_numba.py``)."""

from crfstereo.losses.distribution import *  # noqa: F403
from crfstereo.losses.distribution import __all__ as __all__
