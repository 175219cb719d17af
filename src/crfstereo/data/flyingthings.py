"""FlyingThings3D (Scene Flow datasets, Mayer et al. 2016) stereo reader."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from crfstereo.data.folder import PairDataset, PairFiles, describe_folder
from crfstereo.data.splits import flyingthings3d_split
from crfstereo.errors import InputError
from crfstereo.io import read_pfm

__all__ = ["FlyingThings3D", "FLYINGTHINGS3D_MAX_DISPARITY"]

FLYINGTHINGS3D_MAX_DISPARITY = 256
_PASS_FOLDERS = {"clean": "frames_cleanpass", "final": "frames_finalpass"}


class FlyingThings3D(PairDataset):
    """FlyingThings3D stereo pairs with dense ground truth, in the official layout.

    Expected tree::

        root/
        ├── frames_cleanpass/          (passes="clean"; frames_finalpass/ for "final")
        │   └── TRAIN/                 (subset; or TEST/)
        │       └── A/                 (letters A, B, C; missing letters are skipped)
        │           └── 0000/          sequence
        │               ├── left/0006.png
        │               └── right/0006.png
        └── disparity/
            └── TRAIN/A/0000/left/0006.pfm   left-referenced, positive, float32 PFM

    Args:
        root: the folder holding ``frames_*pass`` and ``disparity``.
        passes: ``"clean"`` or ``"final"`` rendering.
        subset: ``"TRAIN"`` or ``"TEST"``.
        letters: sub-sets to include.
        split: ``"all"`` (default), ``"train"`` / ``"val"`` (the paper's: 100 validation pairs,
            seeded, see :mod:`crfstereo.data.splits`) or a split-file path.
        seed: seed of the train/val split.
        max_disparity: stored in each sample (256 by default).

    Pairs are named ``TRAIN/A/0000/0006``; samples ``flyingthings3d/TRAIN/A/0000/0006``. Pairs
    whose disparity file is missing are an error (the official archives are complete).
    """

    dataset_label = "FlyingThings3D"

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        passes: str = "clean",
        subset: str = "TRAIN",
        letters: Sequence[str] = ("A", "B", "C"),
        split: str | os.PathLike = "all",
        seed: int = 0,
        max_disparity: int | None = FLYINGTHINGS3D_MAX_DISPARITY,
    ) -> None:
        if passes not in _PASS_FOLDERS:
            raise InputError(
                f"expected passes 'clean' or 'final' for FlyingThings3D, got {passes!r}"
            )
        if subset not in ("TRAIN", "TEST"):
            raise InputError(
                f"expected subset 'TRAIN' or 'TEST' for FlyingThings3D, got {subset!r}"
            )
        self.root = Path(root)
        frames = self.root / _PASS_FOLDERS[passes] / subset
        disparities = self.root / "disparity" / subset
        if not frames.is_dir() or not disparities.is_dir():
            raise InputError(
                f"expected {frames} and {disparities} for FlyingThings3D ({passes} pass); "
                f"{describe_folder(self.root)}; fix by pointing --root at the folder holding "
                f"{_PASS_FOLDERS[passes]}/ and disparity/"
            )
        pairs = []
        for letter in letters:
            for sequence in sorted(path for path in (frames / letter).glob("*") if path.is_dir()):
                for left in sorted((sequence / "left").glob("*.png")):
                    right = sequence / "right" / left.name
                    if not right.is_file():
                        continue  # a left frame without its right view is no pair
                    name = f"{subset}/{letter}/{sequence.name}/{left.stem}"
                    disparity = disparities / letter / sequence.name / "left" / f"{left.stem}.pfm"
                    if not disparity.is_file():
                        raise InputError(
                            f"expected ground truth {disparity} for FlyingThings3D pair {name}, "
                            "found none; fix by unpacking the disparity archive into the root"
                        )
                    pairs.append(PairFiles(name, left, right, disparity, None, max_disparity))
        if not pairs:
            raise InputError(
                f"expected {frames}/{{{','.join(letters)}}}/NNNN/{{left,right}}/FFFF.png for "
                f"FlyingThings3D; {describe_folder(frames)}"
            )
        super().__init__(
            pairs, prefix="flyingthings3d", split=split, split_rule=flyingthings3d_split, seed=seed
        )

    def load_ground_truth(self, pair: PairFiles):
        disparity = read_pfm(pair.disparity)
        if disparity.ndim != 2:
            raise InputError(f"expected a 1-channel PFM disparity in '{pair.disparity}'")
        valid = np.isfinite(disparity)
        return np.where(valid, disparity, 0.0).astype(np.float32), valid, None
