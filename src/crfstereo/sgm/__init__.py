"""Semi-Global Matching on any cost volume: MC-CNN's 4-direction variant with image-adaptive
penalties and the classical 8-direction variant with constant penalties.

See ``docs/sgm.md`` for the recursion, the penalty rules and the measured agreement with the
original MC-CNN program and CNES libsgm; ``docs/conventions.md`` for layouts and masks.
"""

from crfstereo.sgm.semi_global_matching import *  # noqa: F403
from crfstereo.sgm.semi_global_matching import __all__ as __all__
