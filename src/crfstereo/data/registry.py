"""Dataset names -> reader constructors, for the CLI and configs.

Example:
    >>> from crfstereo.data import build_dataset
    >>> dataset = build_dataset("kitti2015", "/data/kitti2015", split="val")  # doctest: +SKIP
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from functools import partial

from torch.utils.data import Dataset

from crfstereo.data.eth3d import ETH3D
from crfstereo.data.flyingthings import FlyingThings3D
from crfstereo.data.folder import StereoFolder
from crfstereo.data.kitti import KITTI2012, KITTI2015
from crfstereo.data.middlebury import Middlebury2014, MiddleburyClassic
from crfstereo.errors import InputError

__all__ = ["DATASETS", "build_dataset"]


# What `--dataset synthetic` gives without options: a small, fixed validation set.
SYNTHETIC_DEFAULTS = {"num_samples": 8, "height": 256, "width": 512, "max_disparity": 64, "seed": 0}


def _synthetic(root: str | os.PathLike | None = None, **options) -> Dataset:
    """``crfstereo.data.synthetic.SyntheticStereo`` with :data:`SYNTHETIC_DEFAULTS` for the
    options not given; ``root`` is ignored; ``split`` is ignored (every seed is its own set)."""
    from crfstereo.data.synthetic import SyntheticStereo  # lazy: optional module

    options.pop("split", None)
    return SyntheticStereo(**{**SYNTHETIC_DEFAULTS, **options})


DATASETS: dict[str, Callable[..., Dataset]] = {
    "kitti2015": KITTI2015,
    "kitti2012": KITTI2012,
    "flyingthings3d": FlyingThings3D,
    "middlebury2014": Middlebury2014,
    "middlebury2001": partial(MiddleburyClassic, year=2001),
    "middlebury2003": partial(MiddleburyClassic, year=2003),
    "middlebury2005": partial(MiddleburyClassic, year=2005),
    "middlebury2006": partial(MiddleburyClassic, year=2006),
    "eth3d": ETH3D,
    "folder": StereoFolder,
    "synthetic": _synthetic,
}


def _accepted_options(constructor: Callable[..., Dataset]) -> list[str] | None:
    """Keyword options a constructor takes, or None when it takes any (``**options``)."""
    if constructor is _synthetic:
        return None
    target = constructor.func if isinstance(constructor, partial) else constructor
    fixed = set(constructor.keywords) if isinstance(constructor, partial) else set()
    parameters = inspect.signature(target).parameters
    return [
        name
        for name, parameter in parameters.items()
        if parameter.kind == parameter.KEYWORD_ONLY and name not in fixed
    ]


def build_dataset(name: str, root: str | os.PathLike | None, **options) -> Dataset:
    """Build the dataset registered as ``name`` at ``root`` with reader ``options``.

    Args:
        name: one of :data:`DATASETS` (``kitti2015``, ``middlebury2003``, ``folder``, ...).
        root: the dataset folder (ignored by ``synthetic``).
        options: keyword options of the reader (``split=``, ``passes=``, ``scale=``, ...).

    Raises:
        InputError: unknown name, unknown option, or a root with the wrong layout.
    """
    key = name.lower()
    if key not in DATASETS:
        raise InputError(f"unknown dataset {name!r}; expected one of: {', '.join(DATASETS)}")
    constructor = DATASETS[key]
    accepted = _accepted_options(constructor)
    if accepted is not None:
        unknown = sorted(set(options) - set(accepted))
        if unknown:
            raise InputError(
                f"unknown option(s) {', '.join(unknown)} for dataset {key!r}; expected some of: "
                f"{', '.join(accepted)}"
            )
    if key == "synthetic":
        return constructor(root, **options)
    if root is None:
        raise InputError(f"dataset {key!r} needs a root folder; fix by passing --root DIR")
    return constructor(root, **options)
