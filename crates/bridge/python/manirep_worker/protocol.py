"""manirep worker protocol, version 1 (docs/WORKER.md is the specification).

A message is a little-endian u32 header length, a UTF-8 JSON header object, then the bytes of
the arrays the header lists under "arrays" (each {"name", "dtype", "shape"}), concatenated in
that order, C order, little-endian. The same framing serves requests and replies.

This module needs only the standard library; numpy arrays are accepted and produced where
numpy is installed.
"""

import json
import struct

VERSION = 1

# dtype name -> (struct code, item size); bool travels as one byte 0/1.
DTYPES = {
    "bool": ("?", 1),
    "u8": ("B", 1),
    "i8": ("b", 1),
    "u16": ("H", 2),
    "i16": ("h", 2),
    "u32": ("I", 4),
    "i32": ("i", 4),
    "u64": ("Q", 8),
    "i64": ("q", 8),
    "f32": ("f", 4),
    "f64": ("d", 8),
}

_NUMPY_NAMES = {
    "bool": "bool",
    "u8": "uint8",
    "i8": "int8",
    "u16": "uint16",
    "i16": "int16",
    "u32": "uint32",
    "i32": "int32",
    "u64": "uint64",
    "i64": "int64",
    "f32": "float32",
    "f64": "float64",
}
_FROM_NUMPY = {v: k for k, v in _NUMPY_NAMES.items()}

try:
    import numpy as _np
except ImportError:  # the protocol and the toy environment run without numpy
    _np = None


class ProtocolError(Exception):
    pass


def _nbytes(dtype, shape):
    count = 1
    for d in shape:
        count *= d
    return count * DTYPES[dtype][1]


class Array:
    """An n-dimensional array as raw little-endian bytes, usable without numpy."""

    __slots__ = ("dtype", "shape", "data")

    def __init__(self, dtype, shape, data):
        if dtype not in DTYPES:
            raise ProtocolError(f"unknown dtype '{dtype}'")
        if len(data) != _nbytes(dtype, shape):
            raise ProtocolError(f"array of {dtype} {list(shape)} needs {_nbytes(dtype, shape)} bytes, has {len(data)}")
        self.dtype, self.shape, self.data = dtype, tuple(shape), bytes(data)

    @classmethod
    def from_values(cls, dtype, shape, values):
        code = DTYPES[dtype][0]
        return cls(dtype, shape, struct.pack(f"<{len(values)}{code}", *values))

    def values(self):
        code, size = DTYPES[self.dtype]
        return list(struct.unpack(f"<{len(self.data) // size}{code}", self.data))

    def numpy(self):
        arr = _np.frombuffer(self.data, dtype=_np.dtype(_NUMPY_NAMES[self.dtype]).newbyteorder("<"))
        return arr.reshape(self.shape)


def to_array(value):
    """An Array from an Array or a numpy array."""
    if isinstance(value, Array):
        return value
    if _np is not None and isinstance(value, _np.ndarray):
        name = _FROM_NUMPY.get(value.dtype.name)
        if name is None:
            raise ProtocolError(f"numpy dtype {value.dtype} has no protocol dtype")
        little = _np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))
        return Array(name, value.shape, little.tobytes())
    raise ProtocolError(f"cannot send {type(value).__name__} as an array")


def _read_exact(stream, n):
    chunks, left = [], n
    while left:
        chunk = stream.read(left)
        if not chunk:
            raise EOFError
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def read_message(stream):
    """(header dict without "arrays", {name: Array}); EOFError at a clean end of stream."""
    (length,) = struct.unpack("<I", _read_exact(stream, 4))
    header = json.loads(_read_exact(stream, length).decode("utf-8"))
    if not isinstance(header, dict):
        raise ProtocolError("header is not a JSON object")
    arrays = {}
    for spec in header.pop("arrays", []):
        dtype, shape = spec["dtype"], spec["shape"]
        if dtype not in DTYPES:
            raise ProtocolError(f"array '{spec['name']}': unknown dtype '{dtype}'")
        arrays[spec["name"]] = Array(dtype, shape, _read_exact(stream, _nbytes(dtype, shape)))
    return header, arrays


def write_message(stream, header, arrays=None):
    """Writes header (a dict) and arrays ({name: Array or numpy array}) as one message."""
    header = dict(header)
    payload = []
    specs = []
    for name, value in (arrays or {}).items():
        arr = to_array(value)
        specs.append({"name": name, "dtype": arr.dtype, "shape": list(arr.shape)})
        payload.append(arr.data)
    header["arrays"] = specs
    body = json.dumps(header, separators=(",", ":")).encode("utf-8")
    stream.write(struct.pack("<I", len(body)))
    stream.write(body)
    for chunk in payload:
        stream.write(chunk)
    stream.flush()
