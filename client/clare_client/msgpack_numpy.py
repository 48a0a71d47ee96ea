"""msgpack with numpy arrays (the openpi wire format): an array is a map with ``__ndarray__``, its raw
bytes, dtype string and shape, so images travel as bytes and decode without copies."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

# Only plain numeric dtypes cross the wire; object arrays could smuggle pickles.
_ALLOWED_KINDS = frozenset("biuf")


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ALLOWED_KINDS:
            raise TypeError(f"cannot send arrays of dtype {obj.dtype}")
        array = np.ascontiguousarray(obj)
        return {"__ndarray__": True, "data": array.tobytes(), "dtype": array.dtype.str, "shape": array.shape}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot msgpack-encode {type(obj).__name__}")


def _decode(obj: dict[Any, Any]) -> Any:
    if obj.get("__ndarray__") is not True:
        return obj
    dtype = np.dtype(obj["dtype"])
    if dtype.kind not in _ALLOWED_KINDS:
        raise ValueError(f"arrays of dtype {dtype} are not accepted")
    shape = tuple(int(n) for n in obj["shape"])
    return np.frombuffer(obj["data"], dtype=dtype).reshape(shape)


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """Decode a body; malformed data raises ValueError (msgpack's own errors included)."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except (msgpack.UnpackException, ValueError, TypeError, KeyError) as error:
        raise ValueError(f"not a valid msgpack-numpy body: {error}") from error
