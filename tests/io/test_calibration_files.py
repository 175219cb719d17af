"""Stereo calibration readers: Middlebury / ETH3D calib.txt, KITTI cam-to-cam and per-frame."""

from __future__ import annotations

import pytest

from crfstereo.errors import InputError
from crfstereo.io import (
    StereoCalibration,
    check_calibration,
    read_calibration_file,
    read_kitti_calibration,
    read_middlebury_calibration,
)

MIDDLEBURY = """cam0=[1000.5 0 300.25; 0 1000.5 250.75; 0 0 1]
cam1=[1000.5 0 330.25; 0 1000.5 250.75; 0 0 1]
doffs=30
baseline=200.5
width=640
height=480
ndisp=70
isint=0
"""

# Rectified projections K [I | t]: P[0, 3] = -f * x of the camera (metres) in camera 0's frame.
FOCAL, CX, CY = 700.0, 600.5, 180.25
LEFT_X, RIGHT_X = -0.06, 0.48  # colour cameras 2 and 3, 0.54 m apart
GREY_RIGHT_X = 0.5


def _row(focal, cx, cy, x):
    return f"{focal} 0 {cx} {-focal * x} 0 {focal} {cy} 0 0 0 1 0"


CAM_TO_CAM = f"""calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_00: 1.242000e+03 3.750000e+02
P_rect_00: {_row(FOCAL, CX, CY, 0.0)}
S_rect_01: 1.242000e+03 3.750000e+02
P_rect_01: {_row(FOCAL, CX, CY, GREY_RIGHT_X)}
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: {_row(FOCAL, CX, CY, LEFT_X)}
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: {_row(FOCAL, CX, CY, RIGHT_X)}
"""

PER_FRAME = f"""P0: {_row(FOCAL, CX, CY, 0.0)}
P1: {_row(FOCAL, CX, CY, GREY_RIGHT_X)}
P2: {_row(FOCAL, CX, CY, LEFT_X)}
P3: {_row(FOCAL, CX, CY, RIGHT_X)}
R0_rect: 1 0 0 0 1 0 0 0 1
"""


def _write(tmp_path, text, name="calib.txt"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_middlebury_calib_txt(tmp_path):
    calibration = read_middlebury_calibration(_write(tmp_path, MIDDLEBURY))
    assert calibration == StereoCalibration(
        focal_length=1000.5,
        baseline=0.2005,
        cx=300.25,
        cy=250.75,
        doffs=30.0,
        width=640,
        height=480,
        focal_length_y=1000.5,
    )


def test_middlebury_without_doffs_takes_it_from_cam1_and_size_is_optional(tmp_path):
    text = "\n".join(
        line for line in MIDDLEBURY.splitlines() if not line.startswith(("doffs", "width"))
    )
    calibration = read_middlebury_calibration(_write(tmp_path, text))
    assert calibration.doffs == pytest.approx(30.0)
    assert calibration.width is None and calibration.height == 480


def test_eth3d_calib_txt_reads_like_middlebury(tmp_path):
    text = (
        "cam0=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
        "cam1=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
        "doffs=0\nbaseline=60.0397\nwidth=942\nheight=489\nndisp=64\nisint=0\nvmin=0\nvmax=39\n"
    )
    calibration = read_calibration_file(_write(tmp_path, text))
    assert calibration.baseline == pytest.approx(0.0600397)
    assert (calibration.focal_length, calibration.doffs) == (541.764, 0.0)
    assert (calibration.width, calibration.height) == (942, 489)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("baseline=10\n", r"expected a line 'cam0=\[f 0 cx; 0 f cy; 0 0 1\]'.*got None"),
        ("cam0=[1 0 2; 0 1 3]\nbaseline=10\n", r"nine numbers.*got '\[1 0 2; 0 1 3\]'"),
        ("cam0=[1 0 2; 0 1 3; 0 0 x]\nbaseline=10\n", r"nine numbers"),
        ("cam0=[1 0 2; 0 1 3; 0 0 1]\n", r"expected a line 'baseline=<millimetres>'"),
        ("cam0=[1 0 2; 0 1 3; 0 0 1]\nbaseline=ten\n", r"number for 'baseline'.*'ten'"),
        ("cam0=[1 0 2; 0 1 3; 0 0 1]\nbaseline=0\n", r"positive finite baseline"),
        ("cam0=[1 0 2; 0 1 3; 0 0 1]\nbaseline=5\nwidth=6.5\n", r"integer width.*'6.5'"),
    ],
)
def test_middlebury_bad_files_say_what_is_wrong(tmp_path, text, message):
    with pytest.raises(InputError, match=message):
        read_middlebury_calibration(_write(tmp_path, text))


@pytest.mark.parametrize("text", [CAM_TO_CAM, PER_FRAME])
def test_kitti_colour_pair(tmp_path, text):
    calibration = read_kitti_calibration(_write(tmp_path, text))
    assert calibration.focal_length == FOCAL
    assert calibration.baseline == pytest.approx(RIGHT_X - LEFT_X)
    assert (calibration.cx, calibration.cy, calibration.doffs) == (CX, CY, 0.0)


def test_kitti_grey_pair_and_sizes(tmp_path):
    cam_to_cam = read_kitti_calibration(_write(tmp_path, CAM_TO_CAM), camera="grey")
    assert cam_to_cam.baseline == pytest.approx(GREY_RIGHT_X)
    assert (cam_to_cam.width, cam_to_cam.height) == (1242, 375)
    per_frame = read_kitti_calibration(_write(tmp_path, PER_FRAME, "000000.txt"), camera="grey")
    assert per_frame.baseline == pytest.approx(GREY_RIGHT_X)
    assert per_frame.width is None and per_frame.height is None


def test_kitti_real_numbers_give_the_rig_baseline(tmp_path):
    # KITTI 2015 training/calib_cam_to_cam/000000.txt, P_rect_02 and P_rect_03 (public values)
    text = (
        "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 "
        "7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 "
        "2.745884e-03\n"
        "P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 "
        "7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 "
        "2.729905e-03\n"
    )
    calibration = read_calibration_file(_write(tmp_path, text))
    assert calibration.baseline == pytest.approx(0.5327, abs=1e-4)  # KITTI's ~0.54 m rig
    assert calibration.cx == pytest.approx(609.5593)


@pytest.mark.parametrize(
    ("text", "camera", "message"),
    [
        (
            "P2: 1 0 0 0 0 1 0 0 0 0 1 0\n",
            "color",
            r"color pair's projections P_rect_02/P_rect_03 or P2/P3 .*found keys P2$",
        ),
        (PER_FRAME, "infrared", r"expected camera 'color' or 'grey'"),
        ("P2: 1 0 0\nP3: 1 0 0 0 0 1 0 0 0 0 1 0\n", "color", r"twelve numbers .* after 'P2:'"),
        ("P2: 0 0 0 0 0 1 0 0 0 0 1 0\nP3: 0 0 0 0 0 1 0 0 0 0 1 0\n", "color", "positive focal"),
        ("P2: 1 0 0 0 0 1 0 0 0 0 1 0\nP3: 1 0 0 0 0 1 0 0 0 0 1 0\n", "color", "baseline"),
    ],
)
def test_kitti_bad_files_say_what_is_wrong(tmp_path, text, camera, message):
    with pytest.raises(InputError, match=message):
        read_kitti_calibration(_write(tmp_path, text), camera=camera)


def test_format_is_told_by_content_and_unknown_files_are_refused(tmp_path):
    assert read_calibration_file(_write(tmp_path, MIDDLEBURY, "a.txt")).doffs == 30.0
    assert read_calibration_file(_write(tmp_path, PER_FRAME, "b.txt")).doffs == 0.0
    with pytest.raises(InputError, match=r"cannot read .*c.txt' as a stereo calibration"):
        read_calibration_file(_write(tmp_path, "focal 700\n", "c.txt"))
    with pytest.raises(InputError, match=r"cannot read calibration file .*missing.txt': no such"):
        read_calibration_file(tmp_path / "missing.txt")


def test_check_calibration_fills_the_centre_and_refuses_another_size():
    plain = StereoCalibration(focal_length=500.0, baseline=0.1)
    checked = check_calibration(plain, 40, 61)
    assert (checked.cx, checked.cy, checked.width, checked.height) == (30.0, 19.5, 61, 40)
    sized = StereoCalibration(focal_length=500.0, baseline=0.1, cx=1.0, cy=2.0, width=64)
    assert check_calibration(sized, 40, 64).cx == 1.0
    with pytest.raises(InputError, match=r"calib.txt is for 64x\? \(W x H\).*pair is 65x40"):
        check_calibration(sized, 40, 65, source="calib.txt")


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"focal_length": -1.0, "baseline": 0.1}, "positive finite focal length"),
        ({"focal_length": 1.0, "baseline": float("inf")}, "positive finite baseline"),
        ({"focal_length": 1.0, "baseline": 0.1, "cx": float("nan")}, "finite cx"),
        ({"focal_length": 1.0, "baseline": 0.1, "height": 0}, "positive image height"),
    ],
)
def test_impossible_values_are_refused(options, message):
    with pytest.raises(InputError, match=message):
        StereoCalibration(**options)
