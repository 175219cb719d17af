"""Calibration of a rectified stereo pair: focal length, baseline, principal point, ``doffs``.

What :mod:`crfstereo.depth` needs to turn a disparity map into metres,
``Z = focal_length * baseline / (d + doffs)``, and pixels into points of the left camera. Read
from the files the datasets ship:

=====================================  ======================================================
file                                   read
=====================================  ======================================================
Middlebury 2014 / ETH3D ``calib.txt``  ``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``doffs`` (px),
                                       ``baseline`` (mm), ``width``, ``height``
KITTI ``calib_cam_to_cam.txt``         ``P_rect_02`` / ``P_rect_03`` (colour) or ``P_rect_00`` /
(raw, 2015 ``calib_cam_to_cam/``)      ``P_rect_01`` (grey); ``S_rect_02`` (or ``_00``) = size
KITTI per-frame ``calib/NAME.txt``     ``P2`` / ``P3`` (colour) or ``P0`` / ``P1`` (grey)
(2012 ``calib/``, odometry)
=====================================  ======================================================

KITTI's rectified projections are ``P_i = K [I | t_i]`` with ``P_i[0, 3] = -f b_i`` (``b_i``
the camera's x position, metres, in the rectified frame of camera 0), so the pair's baseline is
``(P_left[0, 3] - P_right[0, 3]) / f`` and ``doffs = P_right[0, 2] - P_left[0, 2]`` (0 in
KITTI). Disparity conventions: ``docs/conventions.md``.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from crfstereo.errors import InputError

__all__ = [
    "StereoCalibration",
    "check_calibration",
    "read_calibration_file",
    "read_kitti_calibration",
    "read_middlebury_calibration",
    "read_optional_calibration",
]


@dataclass(frozen=True)
class StereoCalibration:
    """The rectified pair's geometry, for depth ``Z = focal_length * baseline / (d + doffs)``.

    Attributes:
        focal_length: horizontal focal length ``f`` in pixels (of the left, rectified view).
        baseline: distance between the two optical centres ``B``, in metres.
        cx, cy: principal point of the left view in pixels (column, row of the pixel centres,
            0-based); ``None``: the image centre ``((W - 1) / 2, (H - 1) / 2)``, filled in by
            :func:`check_calibration`.
        doffs: ``cx_right - cx_left`` in pixels (Middlebury's ``doffs``; 0 when both views share
            their principal point, as in KITTI and ETH3D).
        width, height: the image size the calibration belongs to, or ``None`` when the file
            does not say.
        focal_length_y: vertical focal length in pixels; ``None``: ``focal_length`` (square
            pixels, as in every format read here).
    """

    focal_length: float
    baseline: float
    cx: float | None = None
    cy: float | None = None
    doffs: float = 0.0
    width: int | None = None
    height: int | None = None
    focal_length_y: float | None = None

    def __post_init__(self) -> None:
        for name in ("focal_length", "baseline"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(
                    f"expected a positive finite {name.replace('_', ' ')} in a stereo "
                    f"calibration, got {value}; fix the calibration (focal length in pixels, "
                    "baseline in metres)"
                )
        if self.focal_length_y is not None and not (
            math.isfinite(self.focal_length_y) and self.focal_length_y > 0
        ):
            raise InputError(
                f"expected a positive finite vertical focal length, got {self.focal_length_y}"
            )
        for name in ("cx", "cy", "doffs"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise InputError(f"expected a finite {name} in a stereo calibration, got {value}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise InputError(f"expected a positive image {name} in a calibration, got {value}")

    @property
    def vertical_focal_length(self) -> float:
        """``focal_length_y``, or ``focal_length`` when the file gives one focal length."""
        return self.focal_length if self.focal_length_y is None else self.focal_length_y


def check_calibration(
    calibration: StereoCalibration, height: int, width: int, *, source: str = "the calibration"
) -> StereoCalibration:
    """``calibration`` for an ``height x width`` pair: its size checked, ``cx``/``cy`` filled.

    Args:
        calibration: as read.
        height, width: the pair's image size.
        source: what to name in the error (e.g. the file).

    Returns:
        The calibration with ``width``/``height`` set to the pair's and ``cx``/``cy`` the image
        centre where they were ``None``.

    Raises:
        InputError: the calibration states another image size.
    """
    stated = (calibration.width, calibration.height)
    if (stated[0] is not None and stated[0] != width) or (
        stated[1] is not None and stated[1] != height
    ):
        said = f"{stated[0] or '?'}x{stated[1] or '?'}"
        raise InputError(
            f"{source} is for {said} (W x H) images but the pair is {width}x{height}; fix by "
            "giving the calibration of these images (a resized pair needs f, cx, cy and doffs "
            "scaled by the same factor)"
        )
    return replace(
        calibration,
        width=width,
        height=height,
        cx=(width - 1) / 2 if calibration.cx is None else calibration.cx,
        cy=(height - 1) / 2 if calibration.cy is None else calibration.cy,
    )


def _read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise InputError(f"cannot read {what} '{path}': no such file")
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError as error:
        raise InputError(f"cannot read {what} '{path}': {error.strerror}") from error


def _entries(text: str, separator: str) -> dict[str, str]:
    entries = {}
    for line in text.splitlines():
        if separator in line:
            key, value = line.split(separator, 1)
            entries[key.strip()] = value.strip()
    return entries


def _number(entries: dict[str, str], key: str, path: Path, unit: str) -> float:
    if key not in entries:
        raise InputError(
            f"expected a line '{key}=<{unit}>' in the calibration file '{path}', found keys "
            f"{', '.join(sorted(entries)) or 'none'}"
        )
    try:
        return float(entries[key])
    except ValueError:
        raise InputError(
            f"expected a number for '{key}' ({unit}) in the calibration file '{path}', got "
            f"{entries[key]!r}"
        ) from None


_MATRIX = re.compile(r"^\[(.*)\]$")


def _numbers(text: str) -> list[float]:
    """The white-space separated numbers of ``text``; none when one of them is not a number."""
    try:
        return [float(token) for token in text.split()]
    except ValueError:
        return []


def _camera_matrix(entries: dict[str, str], key: str, path: Path) -> np.ndarray:
    text = entries.get(key)
    match = _MATRIX.match(text) if text is not None else None
    values = _numbers(match.group(1).replace(";", " ")) if match is not None else []
    if len(values) != 9:
        raise InputError(
            f"expected a line '{key}=[f 0 cx; 0 f cy; 0 0 1]' (nine numbers) in the calibration "
            f"file '{path}', got {text!r}"
        )
    return np.array(values, dtype=np.float64).reshape(3, 3)


def read_middlebury_calibration(path: str | os.PathLike) -> StereoCalibration:
    """Read a Middlebury 2014 / MiddEval3 or ETH3D two-view ``calib.txt``.

    Example file (Middlebury keeps ``baseline`` in millimetres)::

        cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]
        cam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]
        doffs=32.778
        baseline=193.001
        width=741
        height=497
        ndisp=70

    ``width`` / ``height`` are optional. ``doffs`` defaults to ``cam1``'s ``cx`` minus
    ``cam0``'s when the line is missing (both are optional, then 0).

    Raises:
        InputError: a missing file, or a missing / unparsable ``cam0`` or ``baseline``.
    """
    path = Path(path)
    entries = _entries(_read_text(path, "calibration file"), "=")
    left = _camera_matrix(entries, "cam0", path)
    baseline_mm = _number(entries, "baseline", path, "millimetres")
    if "doffs" in entries:
        doffs = _number(entries, "doffs", path, "pixels")
    elif "cam1" in entries:
        doffs = float(_camera_matrix(entries, "cam1", path)[0, 2] - left[0, 2])
    else:
        doffs = 0.0
    size = {}
    for key in ("width", "height"):
        if key in entries:
            value = _number(entries, key, path, "pixels")
            if value != int(value):
                raise InputError(
                    f"expected an integer {key} in the calibration file '{path}', got "
                    f"{entries[key]!r}"
                )
            size[key] = int(value)
    try:
        return StereoCalibration(
            focal_length=float(left[0, 0]),
            baseline=baseline_mm / 1000.0,
            cx=float(left[0, 2]),
            cy=float(left[1, 2]),
            doffs=doffs,
            focal_length_y=float(left[1, 1]),
            **size,
        )
    except InputError as error:
        raise InputError(f"in the calibration file '{path}': {error}") from None


# (left key, right key, size key) of each KITTI layout and camera pair, in lookup order.
_KITTI_KEYS = {
    "color": (("P_rect_02", "P_rect_03", "S_rect_02"), ("P2", "P3", None)),
    "grey": (("P_rect_00", "P_rect_01", "S_rect_00"), ("P0", "P1", None)),
}


def _projection(entries: dict[str, str], key: str, path: Path) -> np.ndarray:
    values = _numbers(entries[key])
    if len(values) != 12:
        raise InputError(
            f"expected twelve numbers (a 3 x 4 projection matrix) after '{key}:' in the KITTI "
            f"calibration file '{path}', got {entries[key]!r}"
        )
    return np.array(values, dtype=np.float64).reshape(3, 4)


def read_kitti_calibration(path: str | os.PathLike, *, camera: str = "color") -> StereoCalibration:
    """Read a KITTI stereo calibration: ``calib_cam_to_cam.txt`` or a per-frame ``calib/*.txt``.

    Lines are ``KEY: v1 v2 ...``; the rectified projections of the left and right view give the
    calibration (see the module docstring): ``P_rect_02`` / ``P_rect_03`` (or ``P2`` / ``P3``)
    for the colour pair, ``P_rect_00`` / ``P_rect_01`` (``P0`` / ``P1``) for the grey pair. The
    image size comes from ``S_rect_02`` (``S_rect_00``) when the file has it.

    Args:
        path: the file.
        camera: ``"color"`` (``image_2``/``image_3``, ``colored_0``/``colored_1``) or
            ``"grey"`` (``image_0``/``image_1``).

    Raises:
        InputError: a missing file, a file without the projections of ``camera``'s pair, or a
            projection that is not twelve numbers.
    """
    if camera not in _KITTI_KEYS:
        raise InputError(
            f"expected camera 'color' or 'grey' for a KITTI calibration, got {camera!r}"
        )
    path = Path(path)
    entries = _entries(_read_text(path, "KITTI calibration file"), ":")
    keys = next(
        (keys for keys in _KITTI_KEYS[camera] if keys[0] in entries and keys[1] in entries), None
    )
    if keys is None:
        wanted = " or ".join(f"{left}/{right}" for left, right, _ in _KITTI_KEYS[camera])
        raise InputError(
            f"expected the {camera} pair's projections {wanted} in the KITTI calibration file "
            f"'{path}', found keys {', '.join(sorted(entries)) or 'none'}"
        )
    left_key, right_key, size_key = keys
    left = _projection(entries, left_key, path)
    right = _projection(entries, right_key, path)
    focal_length = float(left[0, 0])
    if not focal_length > 0:
        raise InputError(
            f"expected a positive focal length P[0, 0] in '{left_key}' of '{path}', got "
            f"{focal_length}"
        )
    width = height = None
    if size_key is not None and size_key in entries:
        try:
            width_value, height_value = (float(token) for token in entries[size_key].split())
        except ValueError:
            raise InputError(
                f"expected 'width height' after '{size_key}:' in '{path}', got "
                f"{entries[size_key]!r}"
            ) from None
        width, height = int(round(width_value)), int(round(height_value))
    try:
        return StereoCalibration(
            focal_length=focal_length,
            baseline=float(left[0, 3] - right[0, 3]) / focal_length,
            cx=float(left[0, 2]),
            cy=float(left[1, 2]),
            doffs=float(right[0, 2] - left[0, 2]),
            width=width,
            height=height,
            focal_length_y=float(left[1, 1]),
        )
    except InputError as error:
        raise InputError(f"in the KITTI calibration file '{path}': {error}") from None


def read_calibration_file(path: str | os.PathLike, *, camera: str = "color") -> StereoCalibration:
    """Read a calibration file of any supported format, told apart by its content.

    ``cam0=`` lines: :func:`read_middlebury_calibration` (Middlebury, ETH3D); ``P_rect_0N:`` or
    ``PN:`` lines: :func:`read_kitti_calibration` with ``camera``.

    Raises:
        InputError: a missing file, or one in none of these formats.
    """
    path = Path(path)
    text = _read_text(path, "calibration file")
    if re.search(r"^\s*cam0\s*=", text, flags=re.MULTILINE):
        return read_middlebury_calibration(path)
    if re.search(r"^\s*(P_rect_0\d|P\d)\s*:", text, flags=re.MULTILINE):
        return read_kitti_calibration(path, camera=camera)
    raise InputError(
        f"cannot read '{path}' as a stereo calibration: expected Middlebury / ETH3D lines "
        "'cam0=[f 0 cx; 0 f cy; 0 0 1]' and 'baseline=MM', or KITTI lines 'P_rect_02: ...' / "
        "'P2: ...'; for plain values use --focal PX --baseline M"
    )


def read_optional_calibration(
    path: str | os.PathLike, *, camera: str = "color"
) -> StereoCalibration | None:
    """:func:`read_calibration_file`, or ``None`` when the file holds no stereo geometry.

    For dataset files that carry other entries too: a Middlebury / ETH3D ``calib.txt`` without
    both ``cam0`` and ``baseline`` lines (e.g. only ``ndisp``), or a KITTI file without the
    projections of ``camera``'s pair, gives ``None``; geometry lines that are there but broken
    still raise.

    Raises:
        InputError: a missing file, or geometry lines that cannot be parsed.
    """
    path = Path(path)
    text = _read_text(path, "calibration file")
    if re.search(r"^\s*cam0\s*=", text, flags=re.MULTILINE):
        return read_middlebury_calibration(path) if "baseline" in _entries(text, "=") else None
    if camera not in _KITTI_KEYS:
        raise InputError(
            f"expected camera 'color' or 'grey' for a KITTI calibration, got {camera!r}"
        )
    entries = _entries(text, ":")
    if any(left in entries and right in entries for left, right, _ in _KITTI_KEYS[camera]):
        return read_kitti_calibration(path, camera=camera)
    return None
