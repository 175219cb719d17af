"""Library entry points behind ``crfstereo predict`` (one pair, or a whole dataset).

Images go in as files or arrays; a left-referenced disparity map (``docs/conventions.md``) comes
out. :func:`predict_dataset` writes one map per pair of a dataset: resumable (pairs already
written are skipped), atomic (a map appears under its name only once complete), tolerant of bad
pairs (reported at the end) and sharded over processes (``--shard I/N`` or ``torchrun``'s
``RANK``/``WORLD_SIZE``). The CLI only parses arguments and calls these functions.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from crfstereo.depth import write_depth_and_points
from crfstereo.errors import InputError
from crfstereo.io.calibration import StereoCalibration, check_calibration
from crfstereo.pipeline import StereoPipeline, build_pipeline, check_pair, minimum_image_size
from crfstereo.runtime.devices import resolve_device
from crfstereo.runtime.sharding import Shard, parse_shard, resolve_shard, shard_from_environment

__all__ = [
    "BatchReport",
    "DEPTH_FORMATS",
    "OUTPUT_FORMATS",
    "PredictConfig",
    "Shard",
    "array_to_batch",
    "output_path",
    "parse_shard",
    "predict_dataset",
    "predict_disparity",
    "predict_files",
    "product_path",
    "resolve_shard",
    "shard_from_environment",
    "write_atomically",
]

# Labels when neither the user nor the dataset gives a number.
DEFAULT_MAX_DISPARITY = 128


@dataclass(frozen=True)
class PredictConfig:
    """What ``crfstereo predict`` runs.

    Attributes:
        pipeline: pipeline name (``crfstereo.pipeline.PIPELINES``).
        max_disparity: number of disparity labels ``D`` (disparities ``0 … D-1``); ``None``:
            each pair's own (the dataset's, e.g. KITTI 228), else 128.
        weights: MC-CNN weights name or path; ``None`` = the pipeline's default.
        preset: SGM / post-processing parameter set; ``None`` = the pipeline's default.
        post: MC-CNN post-processing on (default) or off.
        device: ``"auto"`` (CUDA when available, else CPU; also ``None``), ``"cpu"``,
            ``"cuda"``, ``"cuda:N"``, ``"mps"`` (:func:`crfstereo.runtime.devices.resolve_device`).
    """

    pipeline: str = "sgm"
    max_disparity: int | None = None
    weights: str | None = None
    preset: str | None = None
    post: bool = True
    device: str | None = "auto"


def array_to_batch(image: np.ndarray) -> torch.Tensor:
    """``(H, W)``, ``(H, W, 1)`` or ``(H, W, 3)`` array (uint8, uint16 or float in ``[0, 1]``)
    -> ``(1, 3, H, W)`` float32 tensor in ``[0, 1]``."""
    array = np.asarray(image)
    if array.dtype == np.uint8:
        array = array.astype(np.float32) / 255.0
    elif array.dtype == np.uint16:
        array = array.astype(np.float32) / 65535.0
    else:
        array = array.astype(np.float32)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4):
        raise InputError(f"expected an image array (H, W[, 1|3|4]), got shape {image.shape}")
    array = array[..., :3]
    if array.shape[2] == 1:
        array = np.repeat(array, 3, axis=2)
    return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))[None]


def _device(name: str | torch.device | None) -> torch.device:
    return resolve_device(name)


@torch.inference_mode()
def predict_disparity(
    pipeline: StereoPipeline,
    left: torch.Tensor,
    right: torch.Tensor,
    max_disparity: int,
    *,
    device: str | None = None,
) -> torch.Tensor:
    """Run ``pipeline`` on a batch and return ``(B, 1, H, W)`` disparity on the CPU.

    Raises:
        InputError: bad shapes or ``max_disparity`` (see :func:`crfstereo.pipeline.check_pair`),
            or a pipeline that produced non-finite disparities.
    """
    check_pair(
        left,
        right,
        max_disparity,
        minimum=minimum_image_size(pipeline, max_disparity),
        pipeline=getattr(pipeline, "name", None),
    )
    target = _device(device)
    pipeline = pipeline.to(target)
    disparity = pipeline(left.to(target), right.to(target), max_disparity).float().cpu()
    if not torch.isfinite(disparity).all():
        # A pipeline bug, not a user error: refuse to write a NaN map silently.
        raise RuntimeError(f"pipeline {pipeline.name!r} produced non-finite disparities")
    return disparity


def _read_calibration_option(calibration: StereoCalibration | str | Path | None):
    """``(calibration, how to name it in errors)`` of a calibration object or file."""
    if calibration is None or isinstance(calibration, StereoCalibration):
        return calibration, "the calibration"
    from crfstereo.io import read_calibration_file

    return read_calibration_file(calibration), f"calibration '{calibration}'"


def _check_product_paths(depth_path, point_cloud_path, calibration) -> None:
    from crfstereo.io import DEPTH_SUFFIXES

    if depth_path is not None and Path(depth_path).suffix.lower() not in DEPTH_SUFFIXES:
        raise InputError(
            f"expected a depth path ending in .pfm (float metres, inf = none) or .png (16-bit "
            f"millimetres, 0 = none), got '{depth_path}'"
        )
    if point_cloud_path is not None and Path(point_cloud_path).suffix.lower() != ".ply":
        raise InputError(f"expected a point cloud path ending in .ply, got '{point_cloud_path}'")
    if (depth_path is not None or point_cloud_path is not None) and calibration is None:
        raise InputError(
            "depth and point clouds need the pair's calibration; fix by --calib calib.txt "
            "(Middlebury / ETH3D calib.txt, KITTI calib_cam_to_cam.txt or calib/NNNNNN.txt) or "
            "--focal PX --baseline M"
        )


def predict_files(
    left_path: str | Path,
    right_path: str | Path,
    output_path: str | Path,
    *,
    config: PredictConfig,
    color_path: str | Path | None = None,
    calibration: StereoCalibration | str | Path | None = None,
    depth_path: str | Path | None = None,
    point_cloud_path: str | Path | None = None,
) -> np.ndarray:
    """Read a pair, run the configured pipeline, write the disparity (and a colour PNG, the
    depth map and the point cloud).

    Args:
        left_path, right_path: the rectified pair.
        output_path: the disparity map, ``.pfm`` (float32) or ``.png`` (KITTI 16-bit).
        config: what to run.
        color_path: a colour-mapped PNG of the disparity, if given.
        calibration: a :class:`crfstereo.io.StereoCalibration` or a calibration file
            (:func:`crfstereo.io.read_calibration_file`); needed for the next two.
        depth_path: depth in metres, ``.pfm`` (float, ``inf`` = none) or ``.png`` (16-bit
            millimetres, 0 = none): :func:`crfstereo.depth.disparity_to_depth` of the map.
        point_cloud_path: a ``.ply`` point cloud of the left camera, coloured by the left
            image (:func:`crfstereo.depth.disparity_to_points`).

    Returns:
        The ``(H, W)`` float32 disparity that was written.

    Raises:
        InputError: bad paths or options, unreadable images or calibration, a calibration of
            another image size, depth or a point cloud without a calibration.
    """
    from crfstereo.io import read_image, write_disparity

    output_path = Path(output_path)
    if output_path.is_dir():
        raise InputError(
            f"--output '{output_path}' is a folder; expected a file name such as "
            f"'{output_path / 'disparity.pfm'}' (for a whole dataset use --dataset with "
            "--output-dir)"
        )
    if output_path.suffix.lower() not in (".pfm", ".png"):
        raise InputError(f"expected an output path ending in .pfm or .png, got '{output_path}'")
    if color_path is not None and Path(color_path).suffix.lower() != ".png":
        raise InputError(f"expected a colour map path ending in .png, got '{color_path}'")
    _check_product_paths(depth_path, point_cloud_path, calibration)
    calibration, calibration_name = _read_calibration_option(calibration)
    _device(config.device)  # an unusable --device fails before the network is loaded
    # Build first: an unknown pipeline or weights name fails before any file is read.
    pipeline = build_pipeline(
        config.pipeline, weights=config.weights, preset=config.preset, post=config.post
    )
    left_image = read_image(left_path)
    left = array_to_batch(left_image)
    right = array_to_batch(read_image(right_path))
    if left.shape != right.shape:
        raise InputError(
            f"left '{left_path}' is {tuple(left.shape[-2:])} (H, W) but right '{right_path}' is "
            f"{tuple(right.shape[-2:])}; a rectified pair has one size"
        )
    if calibration is not None:
        calibration = check_calibration(
            calibration, left.shape[-2], left.shape[-1], source=calibration_name
        )
    labels = config.max_disparity or DEFAULT_MAX_DISPARITY
    if config.max_disparity is None and left.shape[-1] <= labels:
        raise InputError(
            f"the default of {labels} disparity labels needs images wider than {labels} pixels, "
            f"got width {left.shape[-1]}; fix by --max-disparity D with D < {left.shape[-1]} "
            "(the largest disparity you expect, plus one)"
        )
    disparity = predict_disparity(pipeline, left, right, labels, device=config.device)[0, 0].numpy()
    output_path.parent.mkdir(parents=True, exist_ok=True)
    write_disparity(output_path, disparity)
    if color_path is not None:
        from crfstereo.visualize import colorize_disparity, save_png

        save_png(color_path, colorize_disparity(disparity, max_disparity=labels))
    if calibration is not None:
        write_depth_and_points(
            disparity,
            calibration,
            image=left_image,
            depth_path=depth_path,
            point_cloud_path=point_cloud_path,
        )
    return disparity


# --- a whole dataset ------------------------------------------------------------------------

OUTPUT_FORMATS = ("auto", "kitti", "pfm")
KITTI_PREFIXES = ("kitti2012/", "kitti2015/")
# A KITTI 16-bit PNG stores d * 256 in 16 bits: disparities up to 255.996 px.
KITTI_MAX_LABELS = 256
# A GPU out of memory on one large pair is that pair's failure (torch < 2.5: the CUDA class).
_OUT_OF_MEMORY = getattr(torch, "OutOfMemoryError", torch.cuda.OutOfMemoryError)


def _is_kitti(names: Sequence[str]) -> bool:
    return bool(names) and all(name.startswith(KITTI_PREFIXES) for name in names)


def output_path(output_dir: str | Path, name: str, output_format: str) -> Path:
    """Where the map of sample ``name`` goes.

    ``"kitti"``: ``OUT/disp_0/000000_10.png`` (KITTI's submission layout, 2012 and 2015 alike);
    ``"pfm"``: ``OUT/NAME.pfm`` with ``/`` in the name as ``_`` (e.g.
    ``flyingthings3d_TRAIN_A_0000_0006.pfm``), which ``crfstereo evaluate`` finds.
    """
    if output_format == "kitti":
        return Path(output_dir) / "disp_0" / f"{name.rsplit('/', 1)[-1]}.png"
    if output_format == "pfm":
        return Path(output_dir) / f"{name.replace('/', '_')}.pfm"
    raise InputError(f"expected an output format 'kitti' or 'pfm', got {output_format!r}")


DEPTH_FORMATS = ("pfm", "png")
# The folders of the depth maps and point clouds of a batch, by output format.
PRODUCT_FOLDERS = {"kitti": {"depth": "depth_0", "point_cloud": "cloud_0"}}
PRODUCT_FOLDERS["pfm"] = {"depth": "depth", "point_cloud": "cloud"}


def product_path(output_dir: str | Path, name: str, output_format: str, product: str) -> Path:
    """Where the depth map or point cloud of sample ``name`` goes, beside its disparity map.

    ``product``: ``"depth.pfm"``, ``"depth.png"`` or ``"point_cloud.ply"``. KITTI's layout:
    ``OUT/depth_0/000000_10.png``, ``OUT/cloud_0/000000_10.ply``; PFM: ``OUT/depth/NAME.pfm``,
    ``OUT/cloud/NAME.ply`` (``/`` in the name as ``_``), so the folder of maps holds maps only.
    """
    kind, suffix = product.split(".")
    disparity_path = output_path(output_dir, name, output_format)
    return (
        Path(output_dir) / PRODUCT_FOLDERS[output_format][kind] / f"{disparity_path.stem}.{suffix}"
    )


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}."


def write_atomically(path: str | Path, disparity: np.ndarray) -> None:
    """Write a disparity map (:func:`crfstereo.io.write_disparity`, format from the suffix) to
    a temporary name in the same folder, then rename it to ``path``: readers, and a rerun after
    a kill, see either no file or the complete one. The temporary file is removed on any
    failure, an interrupt included."""
    from crfstereo.io import write_disparity
    from crfstereo.io._atomic import atomic_target

    with atomic_target(path) as temporary:  # named f"{_temporary_prefix(path)}{pid}.tmp..."
        write_disparity(temporary, disparity)


def _remove_stale_temporaries(path: Path) -> None:
    """Temporary files of ``path`` left by a killed run (only this pair's, so other shards'
    writes in the same folder are untouched)."""
    for stale in path.parent.glob(f"{_temporary_prefix(path)}*.tmp{path.suffix}"):
        stale.unlink(missing_ok=True)


@dataclass
class BatchReport:
    """What :func:`predict_dataset` did on its shard.

    Attributes:
        shard: the shard that ran.
        total: pairs in the shard.
        written: names of the pairs written now, with ``seconds`` per pair (read, predict,
            write).
        skipped: names whose map already existed.
        failed: the pairs that could not be read or predicted, with the reason.
        output_dir, output_format: where and how the maps were written.
        device: the device that ran the pipeline.
    """

    shard: Shard
    total: int
    output_dir: Path
    output_format: str
    device: str
    written: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    failed: list = field(default_factory=list)  # list[PairFailure]
    elapsed: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed

    def summary(self) -> str:
        """One line: counts, shard, time, where."""
        shard = f" (shard {self.shard})" if self.shard.count > 1 else ""
        return (
            f"{len(self.written)} written, {len(self.skipped)} already there, "
            f"{len(self.failed)} failed of {_plural(self.total, 'pair')}{shard} in "
            f"{self.elapsed:.1f} s on {self.device} -> {self.output_dir}/"
        )


def _resolve_format(output_format: str, names: Sequence[str]) -> str:
    if output_format not in OUTPUT_FORMATS:
        raise InputError(f"expected --format {', '.join(OUTPUT_FORMATS)}, got {output_format!r}")
    if output_format == "auto":
        return "kitti" if _is_kitti(names) else "pfm"
    if output_format == "kitti" and not _is_kitti(names):
        example = names[0] if names else "none"
        raise InputError(
            "--format kitti writes KITTI's submission layout disp_0/NAME_10.png and needs the "
            f"kitti2012 or kitti2015 dataset, got pairs named like {example!r}; fix by --format "
            "pfm"
        )
    return output_format


def predict_dataset(
    dataset,
    output_dir: str | Path,
    *,
    config: PredictConfig,
    output_format: str = "auto",
    shard: Shard | None = None,
    progress: bool = True,
    environ: Mapping[str, str] | None = None,
    depth_format: str | None = None,
    point_cloud: bool = False,
) -> BatchReport:
    """Write one disparity map per pair of ``dataset`` (this process's shard of it).

    Pairs whose map already exists are skipped, so a rerun after a kill continues where it
    stopped; maps are written by :func:`write_atomically`; a pair that cannot be read or is
    refused by the pipeline (too small, ...) is recorded in the report's ``failed`` and the run
    goes on.

    Args:
        dataset: any crfstereo dataset (e.g. ``build_dataset("kitti2015", root)``).
        output_dir: the folder the maps go to (created).
        config: pipeline, weights, labels (``None``: each pair's own), device. Under torchrun a
            CUDA device without an index is ``cuda:LOCAL_RANK``.
        output_format: ``"kitti"`` (16-bit PNG, ``disp_0/000000_10.png``; KITTI datasets only),
            ``"pfm"`` (float32), or ``"auto"``: KITTI's layout for KITTI, PFM otherwise. See
            :func:`output_path`.
        shard: which share of the name-sorted pairs to run; ``None``: torchrun's
            ``RANK``/``WORLD_SIZE`` from ``environ``, else all.
        progress: show a progress bar (stderr).
        environ: the environment to read torchrun's variables from (default ``os.environ``).
        depth_format: also write each pair's depth map, ``"pfm"`` (float metres) or
            ``"png"`` (16-bit millimetres), at :func:`product_path`; ``None``: none.
        point_cloud: also write each pair's PLY point cloud at :func:`product_path`.
            Both need the samples' calibration (Middlebury 2014, ETH3D, KITTI with its
            calibration folder); a pair without one, or whose calibration is for another image
            size, is a failed pair. The depth and cloud are written before the map, so a pair
            counts as done when all its files are there; a rerun that adds them to maps already
            written computes them from those maps (KITTI PNGs: to 1/256 px).

    Returns:
        :class:`BatchReport`.

    Raises:
        InputError: problems with the whole run (unknown pipeline, device, format, shard; an
            empty dataset); never for a single bad pair.
    """
    from tqdm.auto import tqdm

    from crfstereo.data.iteration import PAIR_ERRORS, PairFailure, describe_error, load_sample
    from crfstereo.data.iteration import sample_names as names_of

    started = time.perf_counter()
    shard, local_rank = resolve_shard(shard, environ)
    names = names_of(dataset)
    if not names:
        raise InputError("the dataset has no pairs to predict; check --root and --split")
    repeated = sorted(name for name, count in Counter(names).items() if count > 1)
    if repeated:
        raise InputError(
            f"expected one pair per name, got several named {', '.join(repeated[:3])} (e.g. "
            "left/NAME.png and left/NAME.jpg); their maps would overwrite each other, fix by "
            "renaming or removing one"
        )
    output_format = _resolve_format(output_format, names)
    if depth_format is not None and depth_format not in DEPTH_FORMATS:
        raise InputError(
            f"expected a depth format {' or '.join(DEPTH_FORMATS)} (float metres or 16-bit "
            f"millimetres), got {depth_format!r}"
        )
    products = ([f"depth.{depth_format}"] if depth_format else []) + (
        ["point_cloud.ply"] if point_cloud else []
    )
    if (
        output_format == "kitti"
        and config.max_disparity is not None
        and config.max_disparity > KITTI_MAX_LABELS
    ):
        raise InputError(
            f"KITTI 16-bit PNGs store disparities below 256 px, got --max-disparity "
            f"{config.max_disparity}; fix by --max-disparity {KITTI_MAX_LABELS} or --format pfm"
        )
    device = resolve_device(config.device, local_rank=local_rank)
    output_dir = _output_folder(output_dir)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # tensors made without an index land on this GPU too
    pipeline = build_pipeline(
        config.pipeline, weights=config.weights, preset=config.preset, post=config.post
    ).to(device)
    index_of = {name: index for index, name in enumerate(names)}
    mine = shard.select(names)
    report = BatchReport(
        shard=shard,
        total=len(mine),
        output_dir=output_dir,
        output_format=output_format,
        device=str(device),
    )
    description = f"predict {shard}" if shard.count > 1 else "predict"
    bar = tqdm(mine, desc=description, unit="pair", disable=not progress, dynamic_ncols=True)
    for name in bar:
        bar.set_postfix_str(name, refresh=False)
        path = output_path(output_dir, name, output_format)
        extras = {
            product: product_path(output_dir, name, output_format, product) for product in products
        }
        missing = {product: extra for product, extra in extras.items() if not extra.is_file()}
        if path.is_file() and not missing:
            report.skipped.append(name)
            continue
        pair_started = time.perf_counter()
        sample, failure = load_sample(dataset, index_of[name], name)
        if failure is None:
            try:
                calibration = _sample_calibration(sample) if missing else None
                if path.is_file():  # the map is there, a depth map or cloud is not
                    from crfstereo.io import read_disparity

                    disparity = read_disparity(path)[0]
                else:
                    labels = config.max_disparity or sample.max_disparity or DEFAULT_MAX_DISPARITY
                    disparity = predict_disparity(
                        pipeline, sample.left[None], sample.right[None], labels, device=device
                    )[0, 0].numpy()
                for extra in missing.values():
                    extra.parent.mkdir(parents=True, exist_ok=True)
                    _remove_stale_temporaries(extra)
                if missing:
                    write_depth_and_points(
                        disparity,
                        calibration,
                        image=sample.left.permute(1, 2, 0).numpy(),  # (3, H, W) -> (H, W, 3)
                        depth_path=next(
                            (extra for key, extra in missing.items() if key.startswith("depth")),
                            None,
                        ),
                        point_cloud_path=missing.get("point_cloud.ply"),
                    )
                if not path.is_file():
                    path.parent.mkdir(parents=True, exist_ok=True)
                    _remove_stale_temporaries(path)
                    write_atomically(path, disparity)
            except PAIR_ERRORS as error:
                failure = PairFailure(name, describe_error(error))
            except _OUT_OF_MEMORY as error:
                failure = PairFailure(name, f"out of memory on {device}: {describe_error(error)}")
                if device.type == "cuda":
                    torch.cuda.empty_cache()
        if failure is not None:
            report.failed.append(failure)
            continue
        report.written.append(name)
        report.seconds[name] = time.perf_counter() - pair_started
    bar.close()
    report.elapsed = time.perf_counter() - started
    return report


def _sample_calibration(sample) -> StereoCalibration:
    """The sample's calibration checked against its size; a pair without one fails."""
    if sample.calibration is None:
        raise InputError(
            f"no calibration for {sample.name}, needed for depth and point clouds; the "
            "Middlebury 2014 and ETH3D readers take it from calib.txt, KITTI from "
            "calib_cam_to_cam/ (2015) or calib/ (2012) beside the images"
        )
    _, height, width = sample.left.shape
    return check_calibration(
        sample.calibration, height, width, source=f"the calibration of {sample.name}"
    )


def _output_folder(path: str | Path) -> Path:
    """``path`` as a folder, created when missing; a file there is a user error."""
    path = Path(path)
    blocker = next((part for part in (path, *path.parents) if part.is_file()), None)
    if blocker is not None:
        raise InputError(
            f"expected an output folder at '{path}', but '{blocker}' is a file; fix by choosing "
            "another --output-dir (missing folders are created)"
        )
    path.mkdir(parents=True, exist_ok=True)
    return path


def _plural(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"
