"""Torch7 reader on tiny files written here (ASCII and binary) and on the original network."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from crfstereo.cost.torch7 import LuaFunction, TorchObject, load_torch7, parse_torch7
from crfstereo.errors import InputError


class _Writer:
    """Minimal Torch7 writer for the tests (the grammar of the module docstring)."""

    def __init__(self, binary: bool) -> None:
        self.binary = binary
        self.parts: list[bytes] = []
        self.next_index = 1

    def int(self, value: int) -> None:
        self.parts.append(struct.pack("<i", value) if self.binary else b"%d\n" % value)

    def longs(self, values: list[int]) -> None:
        if self.binary:
            self.parts.append(struct.pack(f"<{len(values)}q", *values))
        elif values:
            self.parts.append(" ".join(str(v) for v in values).encode() + b"\n")

    def double(self, value: float) -> None:
        self.parts.append(struct.pack("<d", value) if self.binary else repr(value).encode() + b"\n")

    def raw(self, data: bytes) -> None:
        self.int(len(data))
        self.parts.append(data if self.binary else data + b"\n")

    def index(self) -> int:
        self.next_index += 1
        return self.next_index - 1

    def torch_header(self, class_name: str, index: int | None = None) -> None:
        self.int(4)
        self.int(self.index() if index is None else index)
        self.raw(b"V 1")
        self.raw(class_name.encode())

    def float_tensor(self, array: np.ndarray) -> None:
        self.torch_header("torch.FloatTensor")
        self.int(array.ndim)
        self.longs(list(array.shape))
        self.longs([s // array.itemsize for s in array.strides])
        self.longs([1])
        self.torch_header("torch.FloatStorage")
        self.longs([array.size])
        if self.binary:
            self.parts.append(array.astype("<f4").tobytes())
        else:
            self.parts.append(" ".join(repr(float(v)) for v in array.ravel()).encode() + b"\n")

    def data(self) -> bytes:
        return b"".join(self.parts)


def _tiny_file(binary: bool) -> bytes:
    """{1: nn.Linear-like object {weight=tensor, name="x", flag=true, n=nil}, 2: same object,
    3: 2.5, 4: a function}."""
    writer = _Writer(binary)
    writer.int(3)  # table
    writer.int(writer.index())
    writer.int(4)
    writer.int(1)
    writer.double(1)
    object_index = writer.index()
    writer.torch_header("nn.Tiny", index=object_index)
    writer.int(3)
    writer.int(writer.index())
    writer.int(3)
    writer.int(2)
    writer.raw(b"weight")
    writer.float_tensor(np.arange(6, dtype=np.float32).reshape(2, 3))
    writer.int(2)
    writer.raw(b"name")
    writer.int(2)
    writer.raw(b"x\ny")  # raw bytes may hold newlines
    writer.int(2)
    writer.raw(b"flag")
    writer.int(5)
    writer.int(1)
    writer.int(1)
    writer.double(2)
    writer.int(4)  # reference to the object already read
    writer.int(object_index)
    writer.int(1)
    writer.double(3)
    writer.int(1)
    writer.double(2.5)
    writer.int(1)
    writer.double(4)
    writer.int(8)  # function: index, bytecode, upvalues table
    writer.int(writer.index())
    writer.raw(b"\x1bLJ\n\x00bytecode")
    writer.int(3)
    writer.int(writer.index())
    writer.int(0)
    return writer.data()


@pytest.mark.parametrize("binary", [False, True])
def test_tiny_file_round_trip(binary, tmp_path):
    path = tmp_path / "tiny.t7"
    path.write_bytes(_tiny_file(binary))
    content = load_torch7(path)  # mode guessed from the first bytes
    assert isinstance(content, dict) and sorted(content) == [1, 2, 3, 4]
    tiny = content[1]
    assert isinstance(tiny, TorchObject) and tiny.class_name == "nn.Tiny" and tiny.version == 1
    np.testing.assert_array_equal(tiny["weight"], np.arange(6, dtype=np.float32).reshape(2, 3))
    assert tiny["weight"].dtype == np.float32
    assert tiny["name"] == "x\ny"
    assert tiny["flag"] is True
    assert content[2] is tiny  # references resolve to the same object
    assert content[3] == 2.5
    assert isinstance(content[4], LuaFunction) and content[4].bytecode.startswith(b"\x1bLJ")


def test_strided_tensor_view():
    writer = _Writer(binary=False)
    array = np.arange(12, dtype=np.float32).reshape(3, 4)
    writer.torch_header("torch.FloatTensor")
    writer.int(2)
    writer.longs([4, 3])  # the transpose: sizes (4, 3), strides (1, 4)
    writer.longs([1, 4])
    writer.longs([1])
    writer.torch_header("torch.FloatStorage")
    writer.longs([12])
    writer.parts.append(" ".join(str(float(v)) for v in array.ravel()).encode() + b"\n")
    np.testing.assert_array_equal(parse_torch7(writer.data(), binary=False), array.T)


def test_truncated_and_garbage_files(tmp_path):
    data = _tiny_file(binary=False)
    with pytest.raises(InputError, match="end of the file"):
        parse_torch7(data[: len(data) // 2], binary=False, name="cut.t7")
    with pytest.raises(InputError, match="unknown type code 9"):
        parse_torch7(b"9\n", binary=False)
    with pytest.raises(InputError, match="readable Torch7 file"):
        load_torch7(tmp_path / "missing.t7")


@pytest.mark.shared_data
def test_original_mccnn_file(shared_data):
    content = load_torch7(shared_data / "weights/mccnn-original/net_kitti_fast_-a_train_all.t7")
    network, options = content[1], content[2]
    classes = [network["modules"][key].class_name for key in sorted(network["modules"])]
    assert classes.count("cudnn.SpatialConvolution") == 4
    assert classes[-2:] == ["nn.Normalize2", "nn.StereoJoin"]
    first = network["modules"][1]
    assert first["weight"].shape == (64, 1, 3, 3) and first["bias"].shape == (64,)
    # The KITTI 2012 column of DESIGN.md section 4.
    assert options["pi1"] == 4 and options["pi2"] == 55.72 and options["l1"] == 4
    assert options["sgm_q1"] == 3 and options["sgm_q2"] == 2.5 and options["alpha1"] == 1.5
    assert options["tau_so"] == 0.02 and options["blur_sigma"] == 7.74 and options["blur_t"] == 5
