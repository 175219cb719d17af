"""ETH3D low-res two-view stereo reader (Schöps et al. 2017), Middlebury-style files."""

from __future__ import annotations

import os
from pathlib import Path

from crfstereo.data.folder import PairDataset, PairFiles, describe_folder, read_ground_truth
from crfstereo.data.middlebury import calibrated_ndisp, read_nonoccluded_mask
from crfstereo.errors import InputError
from crfstereo.io import read_middlebury_disparity

__all__ = ["ETH3D", "ETH3D_SUBSETS"]

ETH3D_SUBSETS = ("training", "test")


def _is_scene(folder: Path) -> bool:
    return folder.is_dir() and (folder / "im0.png").is_file()


def _ndisp(calib: Path) -> int:
    if not calib.is_file():
        raise InputError(
            f"expected the calibration file {calib} (with a line 'ndisp=<integer>') for ETH3D "
            f"scene {calib.parent.name}; {describe_folder(calib.parent)}; it comes with the "
            "two_view_<subset> archive"
        )
    return calibrated_ndisp(calib, "ETH3D")


class ETH3D(PairDataset):
    """ETH3D two-view scenes: grey ``im0.png`` / ``im1.png``, PFM ground truth, ``calib.txt``.

    Expected tree (``root`` is the folder holding ``two_view_<subset>``, or that folder itself)::

        root/
        ├── two_view_training/
        │   └── delivery_area_1l/        one folder per scene
        │       ├── im0.png              left view
        │       ├── im1.png              right view
        │       ├── calib.txt            ndisp=... -> sample.max_disparity (required);
        │       │                        cam0, baseline -> sample.calibration
        │       ├── disp0GT.pfm          left GT, inf = unknown (required for training)
        │       └── mask0nocc.png        255 = non-occluded, 128 = occluded, 0 = no GT
        │                                (optional)
        ├── two_view_training_gt/        the GT archive unpacked beside the images instead:
        │   └── delivery_area_1l/        disp0GT.pfm, mask0nocc.png (read when the scene
        │                                folder has no disp0GT.pfm)
        └── two_view_test/               subset="test": no ground truth
            └── ...

    Ground truth follows ETH3D: ``inf`` disparities are unknown (``valid_mask`` False), and the
    non-occluded mask is True where ``mask0nocc.png`` is 255 (128 marks occluded pixels).

    Args:
        root: as above.
        subset: ``"training"`` (ground truth required) or ``"test"`` (none read).
        split: ``"all"`` or a split file (scene names); ETH3D has no train/val split.
        max_disparity: overrides ``calib.txt``'s ``ndisp`` when given.

    Samples are named ``eth3d/<scene>``, e.g. ``eth3d/delivery_area_1l``. Score them with
    :func:`crfstereo.metrics.eth3d_metrics` (bad 0.5 / 1 / 2 / 4 px and average error, over all
    and over non-occluded pixels) besides the package's own metrics.
    """

    dataset_label = "ETH3D"
    eth3d_metrics = True  # evaluate / table add ETH3D's own metrics for this dataset

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        subset: str = "training",
        split: str | os.PathLike = "all",
        max_disparity: int | None = None,
    ) -> None:
        if subset not in ETH3D_SUBSETS:
            raise InputError(f"expected subset 'training' or 'test' for ETH3D, got {subset!r}")
        self.root = Path(root)
        self.subset = subset
        if not self.root.is_dir():
            raise InputError(
                f"expected an ETH3D folder at {self.root}; {describe_folder(self.root)}"
            )
        folder_name = f"two_view_{subset}"
        scene_root = self.root / folder_name if (self.root / folder_name).is_dir() else self.root
        scenes = sorted(p for p in scene_root.iterdir() if _is_scene(p))
        if not scenes:
            raise InputError(
                f"expected scene folders with im0.png, im1.png and calib.txt in "
                f"{self.root}/{folder_name} (or in {self.root} itself) for ETH3D; "
                f"{describe_folder(self.root)}"
            )
        self.scene_root = scene_root
        gt_root = scene_root.parent / f"{folder_name}_gt"
        pairs = []
        for scene in scenes:
            right = scene / "im1.png"
            problem = None
            if not right.is_file():  # reported when the pair is loaded, so a batch goes on
                problem = (
                    f"expected the right view {right} for ETH3D scene {scene.name}; "
                    f"{describe_folder(scene)}"
                )
            calib = scene / "calib.txt"
            if calib.is_file():
                ndisp = _ndisp(calib)
            else:
                ndisp = None
                problem = problem or (
                    f"expected the calibration file {calib} (with a line 'ndisp=<integer>') for "
                    f"ETH3D scene {scene.name}; {describe_folder(scene)}; it comes with the "
                    "two_view_<subset> archive"
                )
            gt = mask = None
            if subset == "training":
                gt_folder = scene if (scene / "disp0GT.pfm").is_file() else gt_root / scene.name
                gt = gt_folder / "disp0GT.pfm"
                if not gt.is_file():
                    problem = problem or (
                        f"expected ground truth disp0GT.pfm in {scene} or {gt_root / scene.name} "
                        f"for ETH3D training scene {scene.name}; {describe_folder(scene)}; "
                        "unpack two_view_training_gt there, or read the scenes with "
                        "subset='test' to go without ground truth"
                    )
                mask = gt_folder / "mask0nocc.png"
                mask = mask if mask.is_file() else None
            pairs.append(
                PairFiles(
                    scene.name,
                    scene / "im0.png",
                    right,
                    gt,
                    mask,
                    max_disparity if max_disparity is not None else ndisp,
                    calibration=scene / "calib.txt",
                    problem=problem,
                )
            )
        super().__init__(pairs, prefix="eth3d", split=split)

    def __repr__(self) -> str:
        return f"ETH3D({len(self)} {self.subset} scenes from '{self.scene_root}')"

    def load_ground_truth(self, pair: PairFiles):
        # read_middlebury_disparity: inf -> not valid
        return read_ground_truth(pair, read_middlebury_disparity, read_nonoccluded_mask)
