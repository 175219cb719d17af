"""Images: 8/16-bit, grey/RGB/RGBA/palette to (H, W, C) float32 in [0, 1]; tensor conversion."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from crfstereo.errors import InputError
from crfstereo.io import image_to_tensor, read_image


def test_8_bit_rgb_divided_by_255(tmp_path):
    pixels = np.random.default_rng(0).integers(0, 256, size=(4, 5, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(tmp_path / "a.png")
    result = read_image(tmp_path / "a.png")
    assert result.dtype == np.float32 and result.shape == (4, 5, 3)
    np.testing.assert_allclose(result, pixels / 255.0, rtol=0, atol=1e-7)


def test_rgba_drops_alpha(tmp_path):
    pixels = np.random.default_rng(1).integers(0, 256, size=(3, 4, 4), dtype=np.uint8)
    Image.fromarray(pixels, mode="RGBA").save(tmp_path / "a.png")
    np.testing.assert_allclose(read_image(tmp_path / "a.png"), pixels[..., :3] / 255.0, atol=1e-7)


def test_grey_8_and_16_bit(tmp_path):
    grey = np.array([[0, 128, 255]], np.uint8)
    Image.fromarray(grey).save(tmp_path / "g8.png")
    result = read_image(tmp_path / "g8.png")
    assert result.shape == (1, 3, 1)
    np.testing.assert_allclose(result[..., 0], grey / 255.0, atol=1e-7)
    grey16 = np.array([[0, 1000, 65535]], np.uint16)
    Image.fromarray(grey16).save(tmp_path / "g16.png")
    result = read_image(tmp_path / "g16.png")
    assert result.shape == (1, 3, 1)
    np.testing.assert_allclose(result[..., 0], grey16 / 65535.0, atol=1e-7)


def test_palette_converted_to_rgb(tmp_path):
    image = Image.new("P", (2, 1))
    image.putpalette([10, 20, 30, 200, 100, 50] + [0] * 762)
    image.putdata([0, 1])
    image.save(tmp_path / "p.png")
    result = read_image(tmp_path / "p.png")
    np.testing.assert_allclose(result * 255, [[[10, 20, 30], [200, 100, 50]]], atol=1e-4)


def test_unreadable_files(tmp_path):
    (tmp_path / "x.png").write_text("not an image")
    with pytest.raises(InputError, match=r"cannot read '.*x.png' as an image: "):
        read_image(tmp_path / "x.png")
    with pytest.raises(InputError, match="cannot read '.*missing.png' as an image: no such file"):
        read_image(tmp_path / "missing.png")
    with pytest.raises(InputError, match="as an image: it is a directory"):
        read_image(tmp_path)
    Image.fromarray(np.zeros((2, 2), np.float32)).save(tmp_path / "f.tif")
    with pytest.raises(InputError, match="unsupported pixel mode 'F'"):
        read_image(tmp_path / "f.tif")


def test_image_to_tensor_layout_and_grey_repeat():
    rgb = np.random.default_rng(2).random((4, 5, 3)).astype(np.float32)
    tensor = image_to_tensor(rgb)
    assert tensor.shape == (3, 4, 5) and tensor.dtype == torch.float32
    torch.testing.assert_close(tensor[1], torch.from_numpy(rgb[:, :, 1]))
    grey = rgb[:, :, :1]
    for array in (grey, grey[:, :, 0]):
        tensor = image_to_tensor(array)
        assert tensor.shape == (3, 4, 5)
        for channel in range(3):
            torch.testing.assert_close(tensor[channel], torch.from_numpy(grey[:, :, 0]))
    with pytest.raises(InputError, match=r"got shape \(4, 5, 4\)"):
        image_to_tensor(np.zeros((4, 5, 4)))


def _png_16_bit(samples: np.ndarray, color_type: int) -> bytes:
    """Encode (H, W, C) uint16 as a PNG, row y filtered with filter type y % 5."""
    height, width, channels = samples.shape
    raw = samples.astype(">u2").view(np.uint8).reshape(height, -1).astype(np.int64)
    bpp = 2 * channels
    rows = []
    for y in range(height):
        row = raw[y]
        up = raw[y - 1] if y else np.zeros_like(row)
        left = np.concatenate([np.zeros(bpp, np.int64), row[:-bpp]])
        upper_left = np.concatenate([np.zeros(bpp, np.int64), up[:-bpp]])
        estimate = left + up - upper_left
        paeth = np.where(
            (np.abs(estimate - left) <= np.abs(estimate - up))
            & (np.abs(estimate - left) <= np.abs(estimate - upper_left)),
            left,
            np.where(np.abs(estimate - up) <= np.abs(estimate - upper_left), up, upper_left),
        )
        predictor = [0 * row, left, up, (left + up) // 2, paeth][y % 5]
        rows.append(bytes([y % 5]) + ((row - predictor) % 256).astype(np.uint8).tobytes())

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", width, height, 16, color_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"".join(rows)))
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(("color_type", "channels", "kept"), [(2, 3, 3), (6, 4, 3), (4, 2, 1)])
def test_16_bit_colour_png_is_read_at_full_precision(tmp_path, color_type, channels, kept):
    samples = np.random.default_rng(3).integers(0, 65536, (10, 7, channels)).astype(np.uint16)
    samples[5:, :4] = 40000  # smooth block: predictors matter
    (tmp_path / "c16.png").write_bytes(_png_16_bit(samples, color_type))
    result = read_image(tmp_path / "c16.png")
    assert result.shape == (10, 7, kept) and result.dtype == np.float32
    np.testing.assert_array_equal(np.round(result * 65535).astype(np.uint16), samples[..., :kept])


def test_16_bit_colour_png_matches_opencv(tmp_path):
    cv2 = pytest.importorskip("cv2")
    samples = np.random.default_rng(4).integers(0, 65536, (20, 30, 3)).astype(np.uint16)
    samples[:, :15] = np.linspace(0, 60000, 15).astype(np.uint16)[None, :, None]
    cv2.imwrite(str(tmp_path / "cv.png"), samples[:, :, ::-1])  # OpenCV stores BGR
    result = read_image(tmp_path / "cv.png")
    np.testing.assert_array_equal(np.round(result * 65535).astype(np.uint16), samples)


def test_corrupt_16_bit_png(tmp_path):
    data = _png_16_bit(np.zeros((2, 2, 3), np.uint16), 2)
    (tmp_path / "bad.png").write_bytes(data[:60])
    with pytest.raises(InputError, match="cannot read '.*bad.png' as an image"):
        read_image(tmp_path / "bad.png")
