"""Middlebury stereo readers: 2014 / MiddEval3 layout, and the 2001 / 2003 / 2005 / 2006 sets."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from crfstereo.data.folder import (
    IMAGE_SUFFIXES,
    PairDataset,
    PairFiles,
    describe_folder,
    read_ground_truth,
)
from crfstereo.errors import InputError
from crfstereo.io import read_image, read_middlebury_disparity

__all__ = ["Middlebury2014", "MiddleburyClassic", "read_calibration", "CLASSIC_LAYOUTS"]


def read_calibration(path: str | os.PathLike) -> dict[str, str]:
    """``key=value`` lines of a Middlebury ``calib.txt`` as strings (``ndisp``, ``doffs``, ...)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as error:
        raise InputError(f"cannot read calibration file '{path}': {error}") from error
    entries = {}
    for line in text.splitlines():
        if "=" in line:
            key, value = line.split("=", 1)
            entries[key.strip()] = value.strip()
    return entries


def calibrated_ndisp(path: Path, dataset: str = "Middlebury") -> int:
    """The ``ndisp`` line of a Middlebury / ETH3D ``calib.txt`` (``dataset`` names it in errors)."""
    entries = read_calibration(path)
    try:
        return int(entries["ndisp"])
    except (KeyError, ValueError) as error:
        raise InputError(
            f"expected a line 'ndisp=<integer>' in {dataset} calibration '{path}', got "
            f"{entries.get('ndisp', 'none')!r}"
        ) from error


def read_nonoccluded_mask(path: Path) -> np.ndarray:
    """The non-occluded pixels of a Middlebury 2014 / ETH3D ``mask0nocc.png``: the white ones."""
    return np.round(read_image(path)[:, :, 0] * 255.0) == 255


def _is_2014_scene(folder: Path) -> bool:
    return (folder / "im0.png").is_file() and (folder / "im1.png").is_file()


class Middlebury2014(PairDataset):
    """Middlebury 2014 / MiddEval3 scenes (dense PFM ground truth, ``calib.txt``).

    Expected tree (``root`` is the folder of scenes, or its parent)::

        root/                        e.g. MiddEval3/ (parent) ...
        └── trainingQ/               ... or trainingQ/ itself (also trainingH, trainingF, testQ..)
            └── Motorcycle/
                ├── im0.png          left view
                ├── im1.png          right view
                ├── disp0GT.pfm      left GT, inf = unknown (optional: test scenes have none)
                ├── mask0nocc.png    255 = non-occluded, 128 = occluded, 0 = unknown (optional)
                └── calib.txt        ndisp=... -> sample.max_disparity; cam0, doffs, baseline
                                     -> sample.calibration (optional)

    When ``root`` holds no scene but sub-folders ``{subset}{F,H,Q}``, the one named by
    ``resolution`` is used; without ``resolution`` the first present of Q, H, F (the smallest).
    ``self.scene_root`` says which folder was read.

    Args:
        root: scene folder parent or grand-parent, as above.
        resolution: ``"F"``, ``"H"`` or ``"Q"`` (only used when ``root`` is the parent).
        subset: ``"training"``, ``"test"`` or ``"additional"`` (only used when ``root`` is the
            parent).
        split: ``"all"`` or a split file (scene names); Middlebury has no train/val split.
        max_disparity: overrides ``calib.txt``'s ``ndisp`` when given.

    Samples are named ``middlebury2014/<scene folder>/<scene>``, e.g.
    ``middlebury2014/trainingQ/Motorcycle``; pair names (in split files) are the scene names.
    """

    dataset_label = "Middlebury 2014"

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        resolution: str | None = None,
        subset: str = "training",
        split: str | os.PathLike = "all",
        max_disparity: int | None = None,
    ) -> None:
        self.root = Path(root)
        if resolution is not None and resolution not in ("F", "H", "Q"):
            raise InputError(
                f"expected resolution 'F', 'H' or 'Q' for Middlebury 2014, got {resolution!r}"
            )
        if not self.root.is_dir():
            raise InputError(
                f"expected a Middlebury 2014 folder at {self.root}; {describe_folder(self.root)}"
            )
        if _is_2014_scene(self.root):
            scene_root, scenes = self.root.parent, [self.root]
        else:
            scenes = sorted(p for p in self.root.iterdir() if p.is_dir() and _is_2014_scene(p))
            scene_root = self.root
            if not scenes:
                order = [resolution] if resolution else ["Q", "H", "F"]
                for letter in order:
                    candidate = self.root / f"{subset}{letter}"
                    found = (
                        sorted(p for p in candidate.iterdir() if p.is_dir() and _is_2014_scene(p))
                        if candidate.is_dir()
                        else []
                    )
                    if found:
                        scene_root, scenes = candidate, found
                        break
        if not scenes:
            wanted = f"{subset}{resolution or '{Q,H,F}'}"
            raise InputError(
                f"expected scene folders with im0.png and im1.png in {self.root} or in "
                f"{self.root}/{wanted} for Middlebury 2014; {describe_folder(self.root)}"
            )
        self.scene_root = scene_root
        pairs = []
        for scene in scenes:
            calib = scene / "calib.txt"
            ndisp = calibrated_ndisp(calib) if calib.is_file() else None
            gt = scene / "disp0GT.pfm"
            mask = scene / "mask0nocc.png"
            pairs.append(
                PairFiles(
                    scene.name,
                    scene / "im0.png",
                    scene / "im1.png",
                    gt if gt.is_file() else None,
                    mask if mask.is_file() else None,
                    max_disparity if max_disparity is not None else ndisp,
                    calibration=calib if calib.is_file() else None,
                )
            )
        super().__init__(pairs, prefix=f"middlebury2014/{scene_root.name}", split=split)

    def __repr__(self) -> str:
        return f"Middlebury2014({len(self)} scenes from '{self.scene_root}')"

    def load_ground_truth(self, pair: PairFiles):
        return read_ground_truth(pair, read_middlebury_disparity, read_nonoccluded_mask)


# year -> (left names, right names, GT names, scale at the distributed size, max disparity there)
CLASSIC_LAYOUTS: dict[int, tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...], float, int]] = {
    2001: (
        ("left", "im2", "im0"),
        ("right", "im6", "im1"),
        ("ground", "disp2", "groundtruth"),
        8,
        32,
    ),
    2003: (("im2",), ("im6",), ("disp2",), 4, 64),
    2005: (("view1",), ("view5",), ("disp1",), 3, 96),
    2006: (("view1",), ("view5",), ("disp1",), 3, 96),
}


class MiddleburyClassic(PairDataset):
    """Middlebury 2001, 2003, 2005 and 2006 scenes (8-bit PNG ground truth with a scale).

    Expected tree (``root`` is the folder of scenes, or one scene folder)::

        root/
        └── cones/                 one folder per scene
            ├── im2.png            left   (2001: left.png or im2; 2005/2006: view1.png)
            ├── im6.png            right  (2001: right.png or im6; 2005/2006: view5.png)
            └── disp2.png          left GT, value / scale, 0 = unknown (2001: ground.png or
                                   disp2; 2005/2006: disp1.png); optional

    ==== ============================= =============== =====================
    year sizes                          default scale   default max_disparity
    ==== ============================= =============== =====================
    2001 as distributed                 8               32
    2003 quarter                        4               64
    2005 third (half ÷2, full ÷1)       3               96
    2006 third (half ÷2, full ÷1)       3               96
    ==== ============================= =============== =====================

    Args:
        root: folder of scene folders, or one scene folder.
        year: 2001, 2003, 2005 or 2006.
        scale: GT divisor, overriding the default (e.g. 2 for 2005 half size, 1 for full size).
        max_disparity: stored in each sample; default = the table's value times
            ``default scale / scale`` (so 192 for 2005 half size), rounded up.
        split: ``"all"`` or a split file (scene names).

    Images may be ``.png``, ``.ppm`` or ``.pgm``. Samples are named ``middlebury2003/cones``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        year: int,
        scale: float | None = None,
        max_disparity: int | None = None,
        split: str | os.PathLike = "all",
    ) -> None:
        if year not in CLASSIC_LAYOUTS:
            raise InputError(
                f"expected a Middlebury year in {sorted(CLASSIC_LAYOUTS)}, got {year!r}; "
                "use Middlebury2014 for 2014 / MiddEval3"
            )
        left_names, right_names, gt_names, default_scale, default_max = CLASSIC_LAYOUTS[year]
        if scale is not None and not scale > 0:
            raise InputError(f"expected a positive GT scale for Middlebury {year}, got {scale}")
        self.year = year
        self.scale = float(scale if scale is not None else default_scale)
        if max_disparity is None:
            max_disparity = math.ceil(default_max * default_scale / self.scale)
        self.max_disparity = max_disparity
        self.dataset_label = f"Middlebury {year}"
        self.root = Path(root)

        def first(folder: Path, stems: tuple[str, ...]) -> Path | None:
            for stem in stems:
                for suffix in IMAGE_SUFFIXES:
                    if (folder / f"{stem}{suffix}").is_file():
                        return folder / f"{stem}{suffix}"
            return None

        if not self.root.is_dir():
            raise InputError(
                f"expected a Middlebury {year} folder at {self.root}; {describe_folder(self.root)}"
            )
        scenes = (
            [self.root]
            if first(self.root, left_names)
            else sorted(
                path for path in self.root.iterdir() if path.is_dir() and first(path, left_names)
            )
        )
        if not scenes:
            raise InputError(
                f"expected scene folders with {left_names[0]}.png (left), {right_names[0]}.png "
                f"(right) and optional {gt_names[0]}.png in {self.root} for Middlebury {year}; "
                f"{describe_folder(self.root)}"
            )
        pairs = []
        for scene in scenes:
            left = first(scene, left_names)
            right = first(scene, right_names)
            problem = None
            if right is None:  # reported when the pair is loaded, so a batch goes on
                right = scene / f"{right_names[0]}.png"
                problem = (
                    f"expected a right view {right} for Middlebury {year} scene {scene.name}; "
                    f"{describe_folder(scene)}"
                )
            gt = first(scene, gt_names)
            pairs.append(
                PairFiles(scene.name, left, right, gt, None, max_disparity, problem=problem)
            )
        super().__init__(pairs, prefix=f"middlebury{year}", split=split)

    def load_ground_truth(self, pair: PairFiles):
        if pair.disparity is None:
            return None
        disparity, valid = read_middlebury_disparity(pair.disparity, scale=self.scale)
        return disparity, valid, None
