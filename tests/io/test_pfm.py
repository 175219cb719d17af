"""PFM: exact round trips in both byte orders and channel counts, header layout, bad files."""

from __future__ import annotations

import numpy as np
import pytest

from crfstereo.errors import InputError
from crfstereo.io import read_pfm, write_pfm


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3), (1, 1)])
def test_round_trip_is_exact(tmp_path, little_endian, shape):
    array = np.random.default_rng(0).normal(size=shape).astype(np.float32) * 100
    array.flat[0] = np.inf
    path = tmp_path / "a.pfm"
    write_pfm(path, array, little_endian=little_endian)
    result = read_pfm(path)
    assert result.dtype == np.float32
    assert result.shape == shape
    np.testing.assert_array_equal(result, array)


def test_single_channel_last_axis_is_squeezed(tmp_path):
    array = np.arange(6, dtype=np.float32).reshape(2, 3, 1)
    write_pfm(tmp_path / "a.pfm", array)
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), array[:, :, 0])


def test_header_and_rows_are_stored_bottom_to_top(tmp_path):
    array = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)  # row 0 = top
    write_pfm(tmp_path / "a.pfm", array, little_endian=True)
    data = (tmp_path / "a.pfm").read_bytes()
    header = b"Pf\n3 2\n-1.0\n"
    assert data.startswith(header)
    stored = np.frombuffer(data[len(header) :], dtype="<f4")
    np.testing.assert_array_equal(stored, [4, 5, 6, 1, 2, 3])
    write_pfm(tmp_path / "b.pfm", array, little_endian=False)
    data = (tmp_path / "b.pfm").read_bytes()
    assert data.startswith(b"Pf\n3 2\n1.0\n")
    np.testing.assert_array_equal(np.frombuffer(data[11:], dtype=">f4"), [4, 5, 6, 1, 2, 3])


def test_reads_hand_built_big_endian_color_file_with_odd_whitespace(tmp_path):
    # RGB pixels: bottom row stored first; header with trailing spaces, as some writers emit.
    top = [[1, 2, 3], [4, 5, 6]]
    bottom = [[7, 8, 9], [10, 11, 12]]
    body = np.array([bottom, top], dtype=">f4").tobytes()
    (tmp_path / "c.pfm").write_bytes(b"PF \n2 2 \n2.5 \n" + body)
    np.testing.assert_array_equal(read_pfm(tmp_path / "c.pfm"), np.array([top, bottom]))


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"P6\n2 2\n255\n" + bytes(12), "expected a PFM header 'Pf' or 'PF'"),
        (b"Pf\n2 x\n-1.0\n" + bytes(16), "integer width and height"),
        (b"Pf\n2 2\n0\n" + bytes(16), "non-zero finite PFM scale"),
        (b"Pf\n2 2\n-1.0\n" + bytes(15), "truncated"),
        (b"Pf\n0 2\n-1.0\n", "positive PFM size"),
        (b"Pf\n2 2\n-1.0\nXX" + bytes(16), "unexpected bytes"),
        (b"", "expected a PFM header"),
    ],
)
def test_malformed_files_name_the_file_and_the_problem(tmp_path, content, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message) as error:
        read_pfm(path)
    assert "bad.pfm" in str(error.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="cannot read PFM file .*missing.pfm"):
        read_pfm(tmp_path / "missing.pfm")


def test_write_rejects_bad_shapes(tmp_path):
    with pytest.raises(InputError, match=r"\(H, W\) or \(H, W, 3\).*got shape \(1, 2, 3, 4\)"):
        write_pfm(tmp_path / "a.pfm", np.zeros((1, 2, 3, 4)))
    with pytest.raises(InputError, match="got shape"):
        write_pfm(tmp_path / "a.pfm", np.zeros((2, 3, 2)))
