"""openpi's msgpack-numpy encoding, as its robot client (``openpi-client`` on PyPI) writes and reads it.

openpi packs an array as a map with byte-string keys, ``{b"__ndarray__": True, b"data": <bytes>,
b"dtype": "<f4", b"shape": [..]}``, and a numpy scalar as ``{b"__npgeneric__": True, b"data": v,
b"dtype": "<f4"}``: not the ``msgpack_numpy`` package's format, which the native act routes speak.
Decoding checks what a frame declares before it builds anything: only numeric and boolean dtypes (no
object, void or unicode arrays), a shape of non-negative sizes whose bytes are exactly the data's, at
most MAX_DIMENSIONS axes; the array is a read-only view of the frame, never a copy.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ARRAY = b"__ndarray__"
GENERIC = b"__npgeneric__"
MAX_DIMENSIONS = 8
DTYPE_KINDS = frozenset("biuf")  # bool, signed and unsigned integers, floats


class OpenpiFrameError(ValueError):
    """A frame that is not openpi's msgpack-numpy, with what is wrong in it."""


def _dtype(value: Any) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str) or len(value) > 16:
        raise OpenpiFrameError("an array's dtype must be a numpy dtype string such as '<f4'")
    try:
        dtype = np.dtype(value)
    except TypeError:
        raise OpenpiFrameError(f"unknown dtype {value!r}") from None
    if dtype.kind not in DTYPE_KINDS:
        raise OpenpiFrameError(f"dtype {value!r} is not numeric or boolean")
    return dtype


def _decode(obj: dict[Any, Any]) -> Any:
    if obj.get(ARRAY) is True:
        dtype = _dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if (
            not isinstance(shape, list | tuple)
            or len(shape) > MAX_DIMENSIONS
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
        ):
            raise OpenpiFrameError(f"an array's shape must be at most {MAX_DIMENSIONS} sizes >= 0")
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * dtype.itemsize:
            raise OpenpiFrameError(f"an array of shape {list(shape)} and dtype {dtype.str} has other bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if obj.get(GENERIC) is True:
        dtype = _dtype(obj.get(b"dtype"))
        value = obj.get(b"data")
        if isinstance(value, bool | int | float) and not isinstance(value, bytes):
            try:
                return dtype.type(value)
            except (OverflowError, ValueError):
                raise OpenpiFrameError(f"{value!r} does not fit dtype {dtype.str}") from None
        raise OpenpiFrameError("a numpy scalar's data must be a number")
    return obj


def unpack(frame: bytes) -> Any:
    """The object an openpi client packed into ``frame``; OpenpiFrameError if it is not one."""
    try:
        return msgpack.unpackb(frame, object_hook=_decode, strict_map_key=False)
    except OpenpiFrameError:
        raise
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as error:
        raise OpenpiFrameError(f"the frame is not msgpack: {str(error)[:120]}") from None


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in DTYPE_KINDS:
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        array = np.ascontiguousarray(obj)
        return {ARRAY: True, b"data": array.tobytes(), b"dtype": array.dtype.str, b"shape": list(array.shape)}
    if isinstance(obj, np.generic):
        return {GENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    """``obj`` in openpi's encoding (arrays and numpy scalars as openpi's maps)."""
    return msgpack.packb(obj, default=_encode)
