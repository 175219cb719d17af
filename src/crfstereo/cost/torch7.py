"""Reader for Torch7's serialisation format (``torch.save`` of Lua Torch), ASCII and binary mode.

The original MC-CNN networks are stored by Lua Torch. Its format is a recursive stream of
objects, each introduced by a type code:

====  ==========  ======================================================================
code  type        payload
====  ==========  ======================================================================
0     nil         nothing
1     number      one double
2     string      length, then the raw bytes
3     table       reference index, number of pairs, then ``key, value`` objects
4     torch       reference index, version string (``"V 1"``), class name, then the
                  class's own payload (tensors, storages) or a table of fields (modules)
5     boolean     one int (1 = true)
6, 8  function    reference index, length, raw bytecode, then a table of upvalues
7     function    (legacy) length, raw bytecode, then a table of upvalues
====  ==========  ======================================================================

A reference index that was already read stands for the same object again (shared tensors,
cycles). In ASCII mode numbers are whitespace-separated decimal tokens and raw bytes (strings,
char storages, function bytecode) follow their length after one newline; in binary mode ints
are 4 bytes, longs 8 bytes and doubles 8 bytes, little-endian.

Tensors come back as NumPy arrays (a view built from the storage, its 1-based offset, sizes and
strides; CUDA tensors as their CPU counterparts), storages as 1-D arrays, Lua tables as
``dict`` and other Torch classes (``nn.SpatialConvolution`` ...) as :class:`TorchObject`.
Lua functions are kept as their raw bytecode (:class:`LuaFunction`), never executed.

Example:
    >>> from crfstereo.cost.torch7 import load_torch7
    >>> network = load_torch7("net_kitti_fast_-a_train_all.t7")  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crfstereo.errors import InputError

__all__ = ["LuaFunction", "TorchObject", "load_torch7", "parse_torch7"]

_NIL, _NUMBER, _STRING, _TABLE, _TORCH, _BOOLEAN = 0, 1, 2, 3, 4, 5
_FUNCTION, _LEGACY_RECUR_FUNCTION, _RECUR_FUNCTION = 6, 7, 8

# Storage element types: (NumPy dtype, raw-bytes storage in ASCII mode).
_STORAGE_TYPES: dict[str, tuple[str, bool]] = {
    "Double": ("<f8", False),
    "Float": ("<f4", False),
    "Half": ("<f2", False),
    "Long": ("<i8", False),
    "Int": ("<i4", False),
    "Short": ("<i2", False),
    "Char": ("i1", True),
    "Byte": ("u1", True),
}


@dataclass
class TorchObject:
    """An instance of a Torch class that is not a tensor or storage (``nn.*``, ``cudnn.*``).

    Attributes:
        class_name: the Lua class name, e.g. ``"nn.SpatialConvolution"``.
        fields: the object's fields (its Lua table).
        version: the serialisation version (``1`` for ``"V 1"``, ``0`` for legacy files).
    """

    class_name: str
    fields: dict[Any, Any] = field(default_factory=dict)
    version: int = 0

    def __getitem__(self, key: Any) -> Any:
        return self.fields[key]

    def get(self, key: Any, default: Any = None) -> Any:
        return self.fields.get(key, default)


@dataclass
class LuaFunction:
    """A serialised Lua function: its bytecode and upvalues (never executed)."""

    bytecode: bytes
    upvalues: Any = None


def _storage_kind(class_name: str) -> str | None:
    """``"torch.CudaStorage"`` -> ``"Float"``, ``"torch.DoubleTensor"`` -> ``"Double"``."""
    name = class_name.split(".")[-1]
    for suffix in ("Storage", "Tensor"):
        if name.endswith(suffix):
            kind = name[: -len(suffix)]
            if kind.startswith("Cuda"):
                kind = kind[len("Cuda") :] or "Float"
            return kind if kind in _STORAGE_TYPES else None
    return None


class _Stream:
    """Tokeniser over the raw bytes, ASCII or binary."""

    def __init__(self, data: bytes, *, binary: bool, name: str) -> None:
        self.data = data
        self.position = 0
        self.binary = binary
        self.name = name

    def _fail(self, what: str) -> InputError:
        return InputError(
            f"expected a Torch7 {'binary' if self.binary else 'ASCII'} file, got {what} at byte "
            f"{self.position} of '{self.name}'; fix by checking that the file is a complete "
            "torch.save output"
        )

    def _token(self) -> bytes:
        data, position = self.data, self.position
        length = len(data)
        while position < length and data[position] in b" \t\r\n":
            position += 1
        end = position
        while end < length and data[end] not in b" \t\r\n":
            end += 1
        if end == position:
            self.position = position
            raise self._fail("the end of the file")
        self.position = end
        return data[position:end]

    def _end_of_record(self) -> None:
        # Torch's ASCII writer ends every write call with one newline ("auto-spacing").
        if self.position < len(self.data) and self.data[self.position] == 0x0A:
            self.position += 1

    def read_integers(self, count: int, *, size: int = 4) -> list[int]:
        if self.binary:
            return [int(v) for v in self._binary_array(count, "<i8" if size == 8 else "<i4")]
        try:
            values = [int(self._token()) for _ in range(count)]
        except ValueError as error:
            raise self._fail(f"a non-integer token ({error})") from None
        self._end_of_record()
        return values

    def read_int(self) -> int:
        return self.read_integers(1)[0]

    def read_long(self) -> int:
        return self.read_integers(1, size=8)[0]

    def read_double(self) -> float:
        if self.binary:
            return float(self._binary_array(1, "<f8")[0])
        token = self._token()
        try:
            value = float(token)
        except ValueError:
            raise self._fail(f"a non-numeric token {token[:20]!r}") from None
        self._end_of_record()
        return value

    def read_bytes(self, count: int) -> bytes:
        if count < 0 or self.position + count > len(self.data):
            raise self._fail(f"a length of {count} bytes past the end of the file")
        chunk = self.data[self.position : self.position + count]
        self.position += count
        if not self.binary:
            self._end_of_record()
        return chunk

    def _binary_array(self, count: int, dtype: str) -> np.ndarray:
        itemsize = np.dtype(dtype).itemsize
        end = self.position + count * itemsize
        if end > len(self.data):
            raise self._fail(f"{count} values of {itemsize} bytes past the end of the file")
        array = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.position)
        self.position = end
        return array

    def read_array(self, count: int, dtype: str, *, raw: bool) -> np.ndarray:
        if self.binary or raw:
            if self.binary:
                return self._binary_array(count, dtype).copy()
            return np.frombuffer(self.read_bytes(count), dtype=dtype).copy()
        if count == 0:
            return np.zeros(0, dtype=dtype)
        end = self.data.find(b"\n", self.position)
        while True:
            line = self.data[self.position : end if end >= 0 else len(self.data)]
            values = np.array(line.split(), dtype=np.float64)
            if values.size >= count or end < 0:
                break
            # An array may span several lines in some writers: extend the window.
            end = self.data.find(b"\n", end + 1)
        if values.size != count:
            raise self._fail(f"{values.size} numbers where the storage needs {count}")
        self.position = end if end >= 0 else len(self.data)
        self._end_of_record()
        return values.astype(dtype)


class _Reader:
    def __init__(self, stream: _Stream) -> None:
        self.stream = stream
        self.objects: dict[int, Any] = {}

    def read_object(self) -> Any:
        stream = self.stream
        type_code = stream.read_int()
        if type_code == _NIL:
            return None
        if type_code == _NUMBER:
            return stream.read_double()
        if type_code == _BOOLEAN:
            return stream.read_int() == 1
        if type_code == _STRING:
            return stream.read_bytes(stream.read_int()).decode("latin-1")
        if type_code in (_FUNCTION, _RECUR_FUNCTION, _LEGACY_RECUR_FUNCTION):
            index = None if type_code == _LEGACY_RECUR_FUNCTION else stream.read_int()
            if index is not None and index in self.objects:
                return self.objects[index]
            function = LuaFunction(stream.read_bytes(stream.read_int()))
            if index is not None:
                self.objects[index] = function
            function.upvalues = self.read_object()
            return function
        if type_code == _TABLE:
            index = stream.read_int()
            if index in self.objects:
                return self.objects[index]
            table: dict[Any, Any] = {}
            self.objects[index] = table
            for _ in range(stream.read_int()):
                key = self.read_object()
                table[_hashable(key)] = self.read_object()
            return table
        if type_code == _TORCH:
            index = stream.read_int()
            if index in self.objects:
                return self.objects[index]
            version_string = stream.read_bytes(stream.read_int()).decode("latin-1")
            if version_string.startswith("V "):
                version = int(version_string[2:])
                class_name = stream.read_bytes(stream.read_int()).decode("latin-1")
            else:
                version, class_name = 0, version_string
            kind = _storage_kind(class_name)
            if kind is not None and class_name.endswith("Storage"):
                dtype, raw = _STORAGE_TYPES[kind]
                result = stream.read_array(stream.read_long(), dtype, raw=raw)
                self.objects[index] = result
                return result
            if kind is not None and class_name.endswith("Tensor"):
                return self._read_tensor(index)
            instance = TorchObject(class_name, version=version)
            self.objects[index] = instance
            fields = self.read_object()
            instance.fields = fields if isinstance(fields, dict) else {"__value__": fields}
            return instance
        raise stream._fail(f"an unknown type code {type_code}")

    def _read_tensor(self, index: int) -> np.ndarray:
        stream = self.stream
        num_dimensions = stream.read_int()
        sizes = stream.read_integers(num_dimensions, size=8) if num_dimensions else []
        strides = stream.read_integers(num_dimensions, size=8) if num_dimensions else []
        offset = stream.read_long() - 1  # Lua offsets are 1-based
        storage = self.read_object()
        if storage is None or num_dimensions == 0:
            array = np.zeros((0,), dtype=np.float32 if storage is None else storage.dtype)
        else:
            needed = offset + sum((s - 1) * t for s, t in zip(sizes, strides, strict=True)) + 1
            if any(s == 0 for s in sizes):
                needed = 0
            if needed > storage.size or offset < 0:
                raise stream._fail(
                    f"a tensor of size {sizes} and strides {strides} past its storage of "
                    f"{storage.size} elements"
                )
            itemsize = storage.dtype.itemsize
            array = np.lib.stride_tricks.as_strided(
                storage[offset:],
                shape=tuple(sizes),
                strides=tuple(t * itemsize for t in strides),
            ).copy()
        self.objects[index] = array
        return array


def _hashable(key: Any) -> Any:
    if isinstance(key, float) and key.is_integer():
        return int(key)
    if isinstance(key, (dict, list, np.ndarray, TorchObject, LuaFunction)):
        return id(key)
    return key


def _looks_binary(data: bytes) -> bool:
    # An ASCII file starts with a decimal type code followed by a newline.
    head = data[:2]
    return not (len(head) == 2 and head[:1].isdigit() and head[1:2] in (b"\n", b"\r"))


def parse_torch7(data: bytes, *, binary: bool | None = None, name: str = "<bytes>") -> Any:
    """Parse one serialised Torch7 object.

    Args:
        data: the file's bytes.
        binary: ``True`` for binary mode, ``False`` for ASCII; ``None`` guesses from the first
            bytes (an ASCII file starts with a decimal type code and a newline).
        name: the file name used in error messages.

    Returns:
        The object: ``dict`` for tables, ``np.ndarray`` for tensors and storages, ``float``,
        ``str``, ``bool``, ``None``, :class:`TorchObject` or :class:`LuaFunction`.

    Raises:
        InputError: if the bytes are not a complete Torch7 stream.
    """
    if binary is None:
        binary = _looks_binary(data)
    return _Reader(_Stream(data, binary=binary, name=name)).read_object()


def load_torch7(path: str | Path, *, binary: bool | None = None) -> Any:
    """Read a file written by Lua Torch's ``torch.save`` (see :func:`parse_torch7`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputError(
            f"expected a readable Torch7 file at '{path}', got {error.strerror}; fix the path"
        ) from None
    return parse_torch7(data, binary=binary, name=str(path))
