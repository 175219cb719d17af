"""Stereo datasets: one :class:`StereoSample` record, readers, splits, crops and a registry.

``crfstereo.data.synthetic`` (procedural pairs) is imported lazily by :func:`build_dataset`
(name ``"synthetic"``) so that this package imports without it.
"""

from crfstereo.data.augmentation import AugmentationConfig, AugmentedStereo
from crfstereo.data.eth3d import ETH3D
from crfstereo.data.flyingthings import FlyingThings3D
from crfstereo.data.folder import PairDataset, PairFiles, StereoFolder
from crfstereo.data.kitti import KITTI2012, KITTI2015
from crfstereo.data.middlebury import Middlebury2014, MiddleburyClassic
from crfstereo.data.mixture import MixtureDataset
from crfstereo.data.registry import DATASETS, build_dataset
from crfstereo.data.sample import StereoSample, collate_samples
from crfstereo.data.splits import (
    flyingthings3d_split,
    kitti_split,
    make_split,
    read_split_file,
    write_split_file,
)
from crfstereo.data.transforms import center_crop, crop, random_crop

__all__ = [
    "DATASETS",
    "AugmentationConfig",
    "AugmentedStereo",
    "ETH3D",
    "FlyingThings3D",
    "KITTI2012",
    "KITTI2015",
    "Middlebury2014",
    "MiddleburyClassic",
    "MixtureDataset",
    "PairDataset",
    "PairFiles",
    "StereoFolder",
    "StereoSample",
    "build_dataset",
    "center_crop",
    "collate_samples",
    "crop",
    "flyingthings3d_split",
    "kitti_split",
    "make_split",
    "random_crop",
    "read_split_file",
    "write_split_file",
]
