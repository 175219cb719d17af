"""KITTI 2015 and KITTI 2012 stereo readers.

Only frames ``*_10`` have ground truth (``*_11`` are the following frames, used for scene flow),
so only those form pairs. Disparity PNGs are 16-bit, ``d = value / 256``, 0 = no GT
(:func:`crfstereo.io.read_kitti_disparity`).
"""

from __future__ import annotations

import os
from pathlib import Path

from crfstereo.data.folder import PairDataset, PairFiles, describe_folder, read_ground_truth
from crfstereo.data.splits import kitti_split
from crfstereo.errors import InputError
from crfstereo.io import read_kitti_disparity

__all__ = ["KITTI2015", "KITTI2012", "KITTI_MAX_DISPARITY", "CALIBRATION_FOLDERS"]

KITTI_MAX_DISPARITY = 228  # the paper's number of disparity labels on KITTI
# Where the benchmarks' calibration archives unpack, beside the images: KITTI 2015's
# data_scene_flow_calib (calib_cam_to_cam/000000.txt, P_rect_02 ...), KITTI 2012's
# data_stereo_flow_calib (calib/000000.txt, P0 ... P3).
CALIBRATION_FOLDERS = ("calib_cam_to_cam", "calib")


def _subset_folder(root: Path, subset: str, marker: str, dataset: str) -> Path:
    """``root/subset`` (or ``root`` itself when it already is that folder)."""
    if subset not in ("training", "testing"):
        raise InputError(f"expected subset 'training' or 'testing' for {dataset}, got {subset!r}")
    if (root / subset / marker).is_dir():
        return root / subset
    if root.name == subset and (root / marker).is_dir():
        return root
    raise InputError(
        f"expected {root}/{subset}/{marker} with *_10.png for {dataset}; "
        f"{describe_folder(root)}; fix by pointing --root at the folder that holds '{subset}'"
    )


def _valid_pixels(path: Path):
    return read_kitti_disparity(path)[1]


class _KITTI(PairDataset):
    dataset_label = "KITTI"
    occ_folder = ""
    noc_folder = ""

    def _build(
        self,
        root: str | os.PathLike,
        *,
        left_folder: str,
        right_folder: str,
        subset: str,
        occlusion: str,
        split: str | os.PathLike,
        seed: int,
        max_disparity: int | None,
        prefix: str,
    ) -> None:
        if occlusion not in ("occ", "noc"):
            raise InputError(
                f"expected occlusion 'occ' (all pixels) or 'noc' (non-occluded only) for "
                f"{self.dataset_label}, got {occlusion!r}"
            )
        self.root = Path(root)
        self.occlusion = occlusion
        folder = _subset_folder(self.root, subset, left_folder, self.dataset_label)
        self.folder = folder
        lefts = sorted((folder / left_folder).glob("*_10.png"))
        if not lefts:
            raise InputError(
                f"expected {folder / left_folder} with *_10.png for {self.dataset_label}; "
                f"{describe_folder(folder / left_folder)}"
            )
        with_ground_truth = subset == "training"
        occ = folder / self.occ_folder
        noc = folder / self.noc_folder
        if with_ground_truth and not occ.is_dir() and not noc.is_dir():
            raise InputError(
                f"expected ground truth {occ} with *_10.png for {self.dataset_label}; "
                f"{describe_folder(folder)}; fix by unpacking the disparity archive there, or pass "
                "subset='testing' for pairs without ground truth"
            )
        if with_ground_truth and occlusion == "noc" and not noc.is_dir():
            raise InputError(
                f"expected {noc} for {self.dataset_label} with occlusion='noc'; "
                f"{describe_folder(folder)}; fix by passing occlusion='occ'"
            )
        calibration_folder = next(
            (folder / name for name in CALIBRATION_FOLDERS if (folder / name).is_dir()), None
        )
        pairs = []
        for left in lefts:
            # A missing file is that pair's problem, raised when it is loaded, so a batch
            # (predict --dataset, evaluate, table) reports it at the end and goes on.
            problem = None
            right = folder / right_folder / left.name
            if not right.is_file():
                problem = (
                    f"expected the right view {right} for {self.dataset_label} pair {left.stem}, "
                    "found none"
                )
            disparity = nonoccluded = None
            if with_ground_truth:
                disparity = (occ if occlusion == "occ" else noc) / left.name
                if not disparity.is_file():
                    problem = problem or (
                        f"expected ground truth {disparity} for {self.dataset_label} pair "
                        f"{left.stem}, found none"
                    )
                if (noc / left.name).is_file():
                    nonoccluded = noc / left.name
            calibration = None
            if calibration_folder is not None:
                calibration = calibration_folder / f"{left.stem.rsplit('_', 1)[0]}.txt"
                calibration = calibration if calibration.is_file() else None
            pairs.append(
                PairFiles(
                    left.stem,
                    left,
                    right,
                    disparity,
                    nonoccluded,
                    max_disparity,
                    calibration=calibration,
                    problem=problem,
                )
            )
        super().__init__(pairs, prefix=prefix, split=split, split_rule=kitti_split, seed=seed)

    def load_ground_truth(self, pair: PairFiles):
        # the non-occluded pixels: those with a disparity in disp_noc
        return read_ground_truth(pair, read_kitti_disparity, _valid_pixels)


class KITTI2015(_KITTI):
    """KITTI 2015 stereo (200 training pairs with sparse LiDAR ground truth).

    Expected tree::

        root/
        └── training/                  (or testing/, without disp_*)
            ├── image_2/000000_10.png  left views (000000_11.png etc. are ignored)
            ├── image_3/000000_10.png  right views
            ├── disp_occ_0/000000_10.png   GT, all pixels (16-bit, value / 256, 0 = none)
            ├── disp_noc_0/000000_10.png   GT, non-occluded pixels (optional)
            └── calib_cam_to_cam/000000.txt   P_rect_02/03 -> sample.calibration (optional,
                                              data_scene_flow_calib.zip)

    Args:
        root: the folder holding ``training`` (or the ``training`` folder itself).
        split: ``"all"`` (default), ``"train"`` / ``"val"`` (the paper's: 40 of the 200 pairs
            for validation, see :mod:`crfstereo.data.splits`) or a split-file path.
        occlusion: ``"occ"``: ground truth = ``disp_occ_0`` (all pixels); ``"noc"``:
            ``disp_noc_0``. ``nonoccluded_mask`` comes from ``disp_noc_0`` when present.
        subset: ``"training"`` or ``"testing"`` (no ground truth).
        seed: seed of the train/val split.
        max_disparity: stored in each sample (the paper's 228 by default).

    Samples are named ``kitti2015/000000_10``.
    """

    dataset_label = "KITTI 2015"
    occ_folder = "disp_occ_0"
    noc_folder = "disp_noc_0"

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        split: str | os.PathLike = "all",
        occlusion: str = "occ",
        subset: str = "training",
        seed: int = 0,
        max_disparity: int | None = KITTI_MAX_DISPARITY,
    ) -> None:
        self._build(
            root,
            left_folder="image_2",
            right_folder="image_3",
            subset=subset,
            occlusion=occlusion,
            split=split,
            seed=seed,
            max_disparity=max_disparity,
            prefix="kitti2015",
        )


class KITTI2012(_KITTI):
    """KITTI 2012 stereo (194 training pairs with sparse ground truth).

    Expected tree::

        root/
        └── training/                    (or testing/, without disp_*)
            ├── colored_0/000000_10.png  left views, colour (or image_0/: grey)
            ├── colored_1/000000_10.png  right views, colour (or image_1/: grey)
            ├── disp_occ/000000_10.png   GT, all pixels (16-bit, value / 256, 0 = none)
            ├── disp_noc/000000_10.png   GT, non-occluded pixels (optional)
            └── calib/000000.txt         P2/P3 (colour), P0/P1 (grey) -> sample.calibration
                                         (optional, data_stereo_flow_calib.zip)

    Args:
        root: the folder holding ``training`` (or the ``training`` folder itself).
        color: True = ``colored_0/1``, False = grey ``image_0/1`` (repeated to 3 channels),
            None (default) = colour when present, else grey.
        split, occlusion, subset, seed, max_disparity: as for :class:`KITTI2015` (the same
            seeded rule draws 39 of 194 pairs for validation).

    Samples are named ``kitti2012/000000_10``.
    """

    dataset_label = "KITTI 2012"
    occ_folder = "disp_occ"
    noc_folder = "disp_noc"

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        split: str | os.PathLike = "all",
        occlusion: str = "occ",
        subset: str = "training",
        color: bool | None = None,
        seed: int = 0,
        max_disparity: int | None = KITTI_MAX_DISPARITY,
    ) -> None:
        root_path = Path(root)
        if color is None:
            candidates = [root_path / subset, root_path]
            color = any((candidate / "colored_0").is_dir() for candidate in candidates) or not any(
                (candidate / "image_0").is_dir() for candidate in candidates
            )
        left_folder, right_folder = ("colored_0", "colored_1") if color else ("image_0", "image_1")
        self.color = color
        self.calibration_camera = "color" if color else "grey"
        self._build(
            root,
            left_folder=left_folder,
            right_folder=right_folder,
            subset=subset,
            occlusion=occlusion,
            split=split,
            seed=seed,
            max_disparity=max_disparity,
            prefix="kitti2012",
        )
