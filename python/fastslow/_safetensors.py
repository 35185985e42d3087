"""A small safetensors reader and streaming writer on numpy (no extra
package): the converter reads Hugging Face shards with it and writes the
engine's checkpoint files. bf16 is carried as raw uint16 bits."""

from __future__ import annotations

import json
import os
import struct
from typing import Dict, Iterable, List, Optional, Tuple

import numpy as np

# safetensors dtype -> numpy storage dtype (bf16: its bits)
STORAGE = {
    "F64": np.float64,
    "F32": np.float32,
    "F16": np.float16,
    "BF16": np.uint16,
    "I64": np.int64,
    "I32": np.int32,
    "I16": np.int16,
    "I8": np.int8,
    "U8": np.uint8,
    "BOOL": np.bool_,
}
MAX_HEADER = 100 * 1024 * 1024


class SafetensorsError(ValueError):
    pass


class TensorInfo:
    __slots__ = ("name", "dtype", "shape", "start", "end", "path")

    def __init__(self, name, dtype, shape, start, end, path):
        self.name, self.dtype, self.shape = name, dtype, tuple(shape)
        self.start, self.end, self.path = start, end, path

    @property
    def numel(self) -> int:
        n = 1
        for d in self.shape:
            n *= d
        return n


class SafetensorsFile:
    """One file, memory-mapped; ``get(name)`` gives a read-only numpy view
    (bf16 as uint16 bits, see ``to_float32``)."""

    def __init__(self, path: str):
        self.path = path
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise SafetensorsError(f"{path}: too short for a safetensors header")
            (n,) = struct.unpack("<Q", head)
            if n > MAX_HEADER or 8 + n > size:
                raise SafetensorsError(f"{path}: header length {n} is not plausible")
            try:
                header = json.loads(f.read(n))
            except ValueError as e:
                raise SafetensorsError(f"{path}: header is not JSON ({e})") from None
        self.metadata: Dict[str, str] = header.pop("__metadata__", None) or {}
        self.data_start = 8 + n
        self.tensors: Dict[str, TensorInfo] = {}
        for name, t in header.items():
            try:
                dtype, shape, (start, end) = t["dtype"], t["shape"], t["data_offsets"]
            except (KeyError, TypeError, ValueError):
                raise SafetensorsError(f"{path}: tensor `{name}`: bad header entry") from None
            if dtype not in STORAGE:
                raise SafetensorsError(f"{path}: tensor `{name}`: dtype {dtype} not supported")
            info = TensorInfo(name, dtype, shape, start, end, path)
            want = info.numel * np.dtype(STORAGE[dtype]).itemsize
            if end - start != want or self.data_start + end > size:
                raise SafetensorsError(
                    f"{path}: tensor `{name}`: {end - start} bytes for shape {shape} {dtype}"
                )
            self.tensors[name] = info
        self._map = np.memmap(path, dtype=np.uint8, mode="r") if size else None

    def get(self, name: str) -> np.ndarray:
        t = self.tensors[name]
        raw = self._map[self.data_start + t.start : self.data_start + t.end]
        return raw.view(STORAGE[t.dtype]).reshape(t.shape)


def to_float32(array: np.ndarray, dtype: str) -> np.ndarray:
    """Values of a stored tensor as float32 (bf16 bits widened exactly)."""
    if dtype == "BF16":
        return (array.astype(np.uint32) << 16).view(np.float32)
    return array.astype(np.float32)


def from_float32(values: np.ndarray, dtype: str) -> np.ndarray:
    """float32 values stored as ``dtype`` (F32, F16 or BF16, round to nearest even)."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    if dtype == "F32":
        return values
    if dtype == "F16":
        return values.astype(np.float16)
    if dtype == "BF16":
        bits = values.view(np.uint32).astype(np.uint64)
        rounded = (bits + 0x7FFF + ((bits >> 16) & 1)) >> 16
        nan = np.isnan(values)
        out = rounded.astype(np.uint16)
        out[nan] = 0x7FC0
        return out
    raise ValueError(f"unsupported output dtype {dtype}")


class Writer:
    """Streams tensors into ``path`` in the order of ``entries`` ((name,
    dtype, shape) triples): the header first, then ``write`` each tensor's
    array in that order. The file appears under its name on ``close`` (a
    temporary file is renamed into place)."""

    def __init__(
        self,
        path: str,
        entries: Iterable[Tuple[str, str, Tuple[int, ...]]],
        metadata: Optional[Dict[str, str]] = None,
    ):
        self.path = path
        self.entries: List[Tuple[str, str, Tuple[int, ...], int]] = []
        header: Dict[str, object] = {}
        if metadata:
            header["__metadata__"] = {k: metadata[k] for k in sorted(metadata)}
        offset = 0
        for name, dtype, shape in entries:
            n = 1
            for d in shape:
                n *= int(d)
            nbytes = n * np.dtype(STORAGE[dtype]).itemsize
            header[name] = {
                "dtype": dtype,
                "shape": [int(d) for d in shape],
                "data_offsets": [offset, offset + nbytes],
            }
            self.entries.append((name, dtype, tuple(int(d) for d in shape), nbytes))
            offset += nbytes
        text = json.dumps(header, separators=(",", ":")).encode()
        text += b" " * (-len(text) % 8)
        self.tmp = path + ".tmp"
        self.f = open(self.tmp, "wb")
        self.f.write(struct.pack("<Q", len(text)))
        self.f.write(text)
        self.next = 0
        self.total_bytes = offset

    def write(self, name: str, array: np.ndarray) -> None:
        want_name, dtype, shape, nbytes = self.entries[self.next]
        if name != want_name:
            raise ValueError(f"{self.path}: expected tensor `{want_name}` next, got `{name}`")
        array = np.ascontiguousarray(array)
        if array.dtype != np.dtype(STORAGE[dtype]) or tuple(array.shape) != shape:
            raise ValueError(
                f"{self.path}: tensor `{name}`: {array.dtype} {array.shape}, "
                f"expected {dtype} {shape}"
            )
        assert array.nbytes == nbytes
        self.f.write(array.tobytes(order="C") if array.nbytes < (1 << 24) else memoryview(array))
        self.next += 1

    def close(self) -> None:
        if self.next != len(self.entries):
            self.abort()
            raise ValueError(f"{self.path}: {len(self.entries) - self.next} tensors not written")
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        if not self.f.closed:
            self.f.close()
        if os.path.exists(self.tmp):
            os.remove(self.tmp)


def write_file(path, tensors: Dict[str, Tuple[str, np.ndarray]], metadata=None) -> None:
    """Writes ``{name: (dtype, array)}`` (arrays already in their storage dtype), names sorted."""
    names = sorted(tensors)
    w = Writer(path, [(n, tensors[n][0], tensors[n][1].shape) for n in names], metadata)
    try:
        for n in names:
            w.write(n, tensors[n][1])
    except BaseException:
        w.abort()
        raise
    w.close()
