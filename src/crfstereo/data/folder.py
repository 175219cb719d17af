"""A plain folder of stereo pairs, and the base class every file-backed reader shares.

:class:`PairDataset` holds a list of :class:`PairFiles` (found when the dataset is built; files
are read lazily in ``__getitem__``) and turns each into a :class:`StereoSample`. Subclasses only
find their files and, where the format needs it, override :meth:`PairDataset.load_ground_truth`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from crfstereo.data.sample import StereoSample
from crfstereo.data.splits import select_split
from crfstereo.errors import InputError
from crfstereo.io import image_to_tensor, read_disparity, read_image
from crfstereo.io.calibration import StereoCalibration, read_optional_calibration

__all__ = ["PairFiles", "PairDataset", "StereoFolder", "describe_folder"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class PairFiles:
    """The files of one pair; ``name`` is the pair's name inside its dataset (no prefix).

    ``calibration`` is the pair's calibration file (read by
    :meth:`PairDataset.load_calibration`), ``None`` when the dataset has none. ``problem``
    says why the pair cannot be read (e.g. a right view missing when the dataset was indexed):
    loading it raises :class:`InputError` with that message, so a batch reports the pair at the
    end (:mod:`crfstereo.data.iteration`) instead of refusing the whole dataset.
    """

    name: str
    left: Path
    right: Path
    disparity: Path | None = None
    nonoccluded: Path | None = None
    max_disparity: int | None = None
    calibration: Path | None = None
    problem: str | None = None


def describe_folder(path: Path, *, limit: int = 12) -> str:
    """A short 'found ...' phrase for error messages: sub-folders and files of ``path``."""
    if not path.exists():
        return f"'{path}' does not exist"
    if not path.is_dir():
        return f"'{path}' is a file, not a folder"
    entries = sorted(path.iterdir())
    folders = [entry.name for entry in entries if entry.is_dir()]
    files = [entry.name for entry in entries if not entry.is_dir()]

    def listing(names: list[str]) -> str:
        shown = ", ".join(names[:limit])
        return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")

    if not entries:
        return f"'{path}' is empty"
    parts = []
    if folders:
        parts.append(f"folders: {listing(folders)}")
    if files:
        parts.append(f"files: {listing(files)}")
    return "found " + "; ".join(parts)


def find_with_suffix(folder: Path, stem: str, suffixes: Sequence[str]) -> Path | None:
    """``folder/stem.<suffix>`` for the first suffix that exists (case-insensitive)."""
    for suffix in suffixes:
        for candidate in (folder / f"{stem}{suffix}", folder / f"{stem}{suffix.upper()}"):
            if candidate.is_file():
                return candidate
    return None


def read_ground_truth(
    pair: PairFiles,
    disparity_reader: Callable[[Path], tuple[np.ndarray, np.ndarray]],
    mask_reader: Callable[[Path], np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """``(disparity, valid, nonoccluded or None)`` of ``pair`` (None without ground truth):
    ``disparity_reader(path) -> (disparity, valid)``, ``mask_reader(path) -> nonoccluded``."""
    if pair.disparity is None:
        return None
    disparity, valid = disparity_reader(pair.disparity)
    nonoccluded = None if pair.nonoccluded is None else mask_reader(pair.nonoccluded)
    return disparity, valid, nonoccluded


def _mask_tensor(mask: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(mask, dtype=bool))[None]  # (1, H, W)


class PairDataset(Dataset):
    """Base reader: a list of :class:`PairFiles` -> :class:`StereoSample` items.

    Args:
        pairs: the pairs, in order.
        prefix: dataset prefix of each sample name (``f"{prefix}/{pair.name}"``).
        split: ``"all"`` (default), ``"train"``, ``"val"`` or a path to a split file (one pair name
            per line, see :mod:`crfstereo.data.splits`); ``"train"``/``"val"`` use
            ``split_rule``.
        split_rule: ``(names, seed) -> (train, val)`` for ``"train"``/``"val"``; None = not offered.
        seed: the seed of ``split_rule``.
    """

    dataset_label = "stereo pairs"
    # Which pair of a KITTI calibration file the views are: "color" or "grey".
    calibration_camera = "color"

    def __init__(
        self,
        pairs: Sequence[PairFiles],
        *,
        prefix: str,
        split: str | os.PathLike = "all",
        split_rule=None,
        seed: int = 0,
    ) -> None:
        self.prefix = prefix
        self.all_pairs = list(pairs)
        if self.all_pairs and all(pair.problem is not None for pair in self.all_pairs):
            # Not one pair readable: a wrong layout rather than a bad pair, so say it now.
            raise InputError(self.all_pairs[0].problem)
        selected = select_split(
            [pair.name for pair in self.all_pairs],
            split,
            rule=split_rule,
            seed=seed,
            dataset=self.dataset_label,
        )
        by_name = {pair.name: pair for pair in self.all_pairs}
        self.pairs = [by_name[name] for name in selected]
        self.split = split

    @property
    def names(self) -> list[str]:
        """Pair names (without the dataset prefix), in item order."""
        return [pair.name for pair in self.pairs]

    @property
    def sample_names(self) -> list[str]:
        """The names the samples will carry (``prefix/name``), in item order, without reading
        any file."""
        return [f"{self.prefix}/{pair.name}" for pair in self.pairs]

    @property
    def problems(self) -> dict[str, str]:
        """``{sample name: reason}`` of the selected pairs that cannot be read (a file missing
        when the dataset was indexed); loading one raises :class:`InputError` with the reason.
        Empty when every pair's files were found."""
        return {
            f"{self.prefix}/{pair.name}": pair.problem
            for pair in self.pairs
            if pair.problem is not None
        }

    def __len__(self) -> int:
        return len(self.pairs)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({len(self)} pairs, split={str(self.split)!r})"

    def load_ground_truth(
        self, pair: PairFiles
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """``(disparity, valid, nonoccluded or None)`` as ``(H, W)`` arrays, or None without GT."""
        if pair.disparity is None:
            return None
        disparity, valid = read_disparity(pair.disparity)
        return disparity, valid, None

    def load_calibration(self, pair: PairFiles) -> StereoCalibration | None:
        """The pair's :class:`StereoCalibration` from ``pair.calibration``, or ``None`` when
        it has no file or the file gives no geometry (a Middlebury ``calib.txt`` with only
        ``ndisp``, say)."""
        if pair.calibration is None:
            return None
        return read_optional_calibration(pair.calibration, camera=self.calibration_camera)

    def __getitem__(self, index: int) -> StereoSample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        pair = self.pairs[index]
        if pair.problem is not None:
            raise InputError(pair.problem)
        left = image_to_tensor(read_image(pair.left))
        right = image_to_tensor(read_image(pair.right))
        if left.shape != right.shape:
            raise InputError(
                f"expected left and right images of one size, got {tuple(left.shape[1:])} for "
                f"'{pair.left}' and {tuple(right.shape[1:])} for '{pair.right}'"
            )
        disparity = valid_mask = nonoccluded_mask = None
        ground_truth = self.load_ground_truth(pair)
        if ground_truth is not None:
            disparity_array, valid_array, nonoccluded_array = ground_truth
            if disparity_array.shape != tuple(left.shape[1:]):
                raise InputError(
                    f"expected ground truth of the image size {tuple(left.shape[1:])} in "
                    f"'{pair.disparity}', got {disparity_array.shape}"
                )
            valid_array = valid_array & np.isfinite(disparity_array)
            disparity_array = np.where(valid_array, disparity_array, 0.0).astype(np.float32)
            disparity = torch.from_numpy(disparity_array)[None]  # (1, H, W)
            valid_mask = _mask_tensor(valid_array)
            if nonoccluded_array is not None:
                nonoccluded_mask = _mask_tensor(nonoccluded_array & valid_array)
        return StereoSample(
            left=left,
            right=right,
            disparity=disparity,
            valid_mask=valid_mask,
            nonoccluded_mask=nonoccluded_mask,
            name=f"{self.prefix}/{pair.name}",
            max_disparity=pair.max_disparity,
            calibration=self.load_calibration(pair),
        )


class StereoFolder(PairDataset):
    """A folder of rectified pairs with optional ground truth.

    Expected tree (names matched by stem; images ``.png``/``.jpg``/``.jpeg``/``.ppm``/...)::

        root/
        ├── left/NAME.png          left views
        ├── right/NAME.png         right views, same NAME
        ├── disparity/NAME.pfm     optional, left-referenced: .pfm (non-finite = unknown) or
        │                          .png (16-bit = KITTI ÷256; 8-bit needs disparity_scale)
        └── lr_mask/NAME.png       only with left_right_mask_dir="lr_mask": 8-bit, non-zero =
                                   passes the left-right check (``crfstereo pseudo-label
                                   --lr-mask-tolerance``)

    The Scene Flow sample layout is recognised too (used when ``root/left`` is absent)::

        root/
        ├── images/left/NAME.png
        ├── images/right/NAME.png
        └── disparity/left/NAME.pfm

    Pairs without a disparity file give samples with ``disparity=None``.

    Args:
        root: the folder.
        left_dir, right_dir, disparity_dir: sub-folders, relative to ``root`` (None = the two
            layouts above).
        disparity_scale: divisor for 8-bit PNG ground truth.
        max_disparity: stored in every sample (None = not prescribed).
        split: ``"all"`` or a split file (see :mod:`crfstereo.data.splits`).
        left_right_mask_dir: sub-folder of ``root`` with a left-right check mask per pair,
            yielded as ``StereoSample.left_right_mask``; a pair without its mask cannot be
            read (it is listed in :attr:`PairDataset.problems`). ``None`` (default): no mask.
    """

    dataset_label = "stereo folder"

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        left_dir: str | None = None,
        right_dir: str | None = None,
        disparity_dir: str | None = None,
        disparity_scale: float | None = None,
        max_disparity: int | None = None,
        split: str | os.PathLike = "all",
        left_right_mask_dir: str | None = None,
    ) -> None:
        self.root = Path(root)
        self.disparity_scale = disparity_scale
        self.left_right_masks: dict[str, Path] = {}
        if left_dir is None and right_dir is None and disparity_dir is None:
            if not (self.root / "left").is_dir() and (self.root / "images" / "left").is_dir():
                left_dir, right_dir, disparity_dir = "images/left", "images/right", "disparity/left"
        left_folder = self.root / (left_dir or "left")
        right_folder = self.root / (right_dir or "right")
        disparity_folder = self.root / (disparity_dir or "disparity")
        if not left_folder.is_dir() or not right_folder.is_dir():
            raise InputError(
                f"expected {left_folder} and {right_folder} with NAME.png|jpg images for a stereo "
                f"folder; {describe_folder(self.root)}; fix by pointing --root at the folder "
                "holding left/ and right/ (optionally disparity/)"
            )
        lefts = sorted(
            path
            for path in left_folder.iterdir()
            if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES
        )
        if not lefts:
            raise InputError(
                f"expected images NAME.png|jpg in {left_folder} for a stereo folder; "
                f"{describe_folder(left_folder)}"
            )
        pairs = []
        for left in lefts:
            right = find_with_suffix(right_folder, left.stem, IMAGE_SUFFIXES)
            problem = None
            if right is None:
                right = right_folder / f"{left.stem}{left.suffix}"
                problem = (
                    f"expected a right view {right_folder}/{left.stem}.png|jpg for '{left}', "
                    "found none; fix by adding it or removing the left view"
                )
            disparity = (
                find_with_suffix(disparity_folder, left.stem, (".pfm", ".png"))
                if disparity_folder.is_dir()
                else None
            )
            if left_right_mask_dir is not None and problem is None:
                mask = self.root / left_right_mask_dir / f"{left.stem}.png"
                self.left_right_masks[left.stem] = mask
                if not mask.is_file():
                    problem = (
                        f"expected a left-right mask {mask} for '{left}', found none; fix by "
                        f"running crfstereo pseudo-label --lr-mask-tolerance PX on {self.root}"
                    )
            pairs.append(
                PairFiles(
                    left.stem, left, right, disparity, max_disparity=max_disparity, problem=problem
                )
            )
        super().__init__(pairs, prefix=self.root.name or "folder", split=split)

    def load_ground_truth(self, pair: PairFiles):
        if pair.disparity is None:
            return None
        disparity, valid = read_disparity(pair.disparity, scale=self.disparity_scale)
        return disparity, valid, None

    def __getitem__(self, index: int) -> StereoSample:
        sample = super().__getitem__(index)
        if not self.left_right_masks:
            return sample
        path = self.left_right_masks[self.pairs[index].name]
        mask = read_image(path)[..., 0] > 0  # (H, W)
        if mask.shape != tuple(sample.left.shape[1:]):
            raise InputError(
                f"expected a left-right mask of the image size {tuple(sample.left.shape[1:])} "
                f"in '{path}', got {mask.shape}"
            )
        return dataclasses.replace(sample, left_right_mask=_mask_tensor(mask))
