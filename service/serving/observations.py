"""Turn an act request body (JSON or msgpack-numpy) into the policy batch format, checking every
feature against the policy's schema so a bad observation is a 422 that names the problem, never a
torch error deep inside the model."""

from __future__ import annotations

import base64
import binascii
import io
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image, PngImagePlugin, UnidentifiedImageError
from pydantic import ValidationError

from clare.data.schema import STATE, TASK, FeatureSchema
from clare_client import msgpack_numpy
from service.core.errors import ApiError
from service.schemas.act import ActRequest

JSON = "application/json"
MSGPACK = "application/msgpack"
MSGPACK_TYPES = frozenset({MSGPACK, "application/x-msgpack", "application/vnd.msgpack"})
FLOAT32_MAX = float(np.finfo(np.float32).max)

# An observation's image metadata is never read: a PNG whose text chunks inflate past these is refused
# (PIL raises ValueError) instead of growing the process by PIL's defaults of 1 MiB a chunk, 64 MiB in all.
PngImagePlugin.MAX_TEXT_CHUNK = 64 << 10
PngImagePlugin.MAX_TEXT_MEMORY = 256 << 10


@dataclass
class Observation:
    state: np.ndarray  # (S,) float32
    task: str
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (H, W, 3) uint8
    version: int | None = None
    seed: int | None = None
    ignored: list[str] = field(default_factory=list)  # features sent that the policy does not use

    def batch(self, schema: FeatureSchema) -> dict[str, Any]:
        """A batch of one, as ``predict_action_chunk`` takes it."""
        import torch  # here, not at import: the API answers /healthz before torch is loaded

        batch: dict[str, Any] = {STATE: torch.from_numpy(self.state[None]), TASK: [self.task]}
        for cam, image in self.images.items():
            # msgpack arrays are read-only views of the body; torch wants memory it may own.
            writable = image if image.flags.writeable and image.flags.c_contiguous else image.copy()
            batch[schema.image_key(cam)] = torch.from_numpy(writable[None])
        return batch


def _invalid(code: str, message: str) -> ApiError:
    return ApiError(422, code, message)


def media_type(content_type: str | None) -> str:
    kind = (content_type or JSON).split(";")[0].strip().lower()
    if kind in MSGPACK_TYPES:
        return MSGPACK
    if kind == JSON:
        return JSON
    raise ApiError(415, "unsupported_media_type", f"send {JSON} or {MSGPACK}, not {kind!r}")


def decode(body: bytes, content_type: str | None, schema: FeatureSchema) -> Observation:
    kind = media_type(content_type)
    if kind == MSGPACK:
        try:
            raw = msgpack_numpy.unpackb(body)
        except ValueError as error:
            raise _invalid("malformed_body", str(error)) from error
    else:
        try:
            raw = json.loads(body)
        except (ValueError, RecursionError) as error:  # JSONDecodeError, UnicodeDecodeError, digit limits
            raise _invalid("malformed_body", f"body is not valid JSON: {_reason(error)}") from error
    if not isinstance(raw, dict):
        raise _invalid("malformed_body", "the body must be an object with 'observation' and 'task'")
    arrays = raw.get("observation")
    if not all(isinstance(key, str) for key in raw) or (
        isinstance(arrays, dict) and not all(isinstance(key, str) for key in arrays)
    ):
        raise _invalid("validation_error", "every key of the body and of observation must be a string")
    try:
        # Validate everything except the arrays with the HTTP model; arrays are checked below.
        meta = ActRequest.model_validate({**raw, "observation": {}})
    except (ValidationError, RecursionError) as error:
        if isinstance(error, RecursionError):
            raise _invalid("validation_error", "the body is nested too deeply") from error
        where = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in error.errors()[:5])
        raise _invalid("validation_error", where) from error
    if not isinstance(arrays, dict):
        raise _invalid("validation_error", "observation must be an object of features")
    return observation_from(arrays, meta.task, schema, meta.version, meta.seed, meta.strict)


def observation_from(
    arrays: dict[str, Any],
    task: str,
    schema: FeatureSchema,
    version: int | None = None,
    seed: int | None = None,
    strict: bool = False,
) -> Observation:
    """An observation of the policy's features ``arrays`` (batch names to arrays, lists or image
    bytes), checked against its schema; features it does not use are left out and listed in
    ``ignored``, or refused with ``strict``."""
    used = set(schema.state_key_names) | {schema.image_key(cam) for cam in schema.camera_names}
    ignored = sorted(set(arrays) - used)
    if ignored and strict:
        raise _invalid(
            "unknown_feature", f"features not in the policy's schema: {ignored}; it takes {sorted(used)}"
        )
    return Observation(
        state=_state(arrays, schema),
        task=task,
        images=_images(arrays, schema),
        version=version,
        seed=seed,
        ignored=ignored,
    )


def _reason(error: BaseException) -> str:
    """A parser's complaint, short: RecursionError says nothing useful, digit limits say too much."""
    if isinstance(error, RecursionError):
        return "nested too deeply"
    return str(error)[:200]


def _state(arrays: dict[str, Any], schema: FeatureSchema) -> np.ndarray:
    """The state vector: each of the policy's state keys, checked, concatenated in its order."""
    state = f"the policy's state is {schema.describe_state()} values"
    missing = [key for key, _ in schema.state_keys if key not in arrays]
    if missing:
        raise _invalid("missing_feature", f"observation is missing {missing[0]!r}: {state}")
    try:
        parts = [_vector(arrays, key, dim) for key, dim in schema.state_keys]
    except ApiError as error:
        if error.code != "bad_shape" or schema.default_state:
            raise
        raise _invalid("bad_shape", f"{error.message}: {state}") from None
    return np.concatenate(parts).astype(np.float32)


def _vector(arrays: dict[str, Any], key: str, dim: int) -> np.ndarray:
    if key not in arrays:
        raise _invalid("missing_feature", f"observation is missing {key!r}")
    value = arrays[key]
    if isinstance(value, np.ndarray):
        if value.dtype.kind != "f":
            raise _invalid("bad_dtype", f"{key} must be floating point, got dtype {value.dtype}")
        state = value
    else:
        if not isinstance(value, list) or not all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in _flat(value)
        ):
            raise _invalid("bad_dtype", f"{key} must be a list of numbers")
        try:
            state = np.asarray(value, dtype=np.float64)
        except OverflowError as error:  # an integer beyond float64
            raise _invalid("out_of_range", f"{key} holds a number beyond float32") from error
        except ValueError as error:  # ragged, or nested past numpy's dimension limit
            raise _invalid("bad_shape", f"{key} must be a flat list of {dim} numbers") from error
    if state.shape != (dim,):
        raise _invalid("bad_shape", f"{key} has shape {state.shape}, expected ({dim},)")
    if not np.isfinite(state).all():
        raise _invalid("non_finite", f"{key} contains NaN or inf")
    if np.abs(state).max(initial=0.0) > FLOAT32_MAX:  # finite here, inf for the float32 model
        raise _invalid("out_of_range", f"{key} holds a value beyond float32's range (±{FLOAT32_MAX:.3g})")
    return state


def _flat(value: list[Any]) -> list[Any]:
    out: list[Any] = []
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, list):
            stack.extend(item)
        else:
            out.append(item)
    return out


def _images(arrays: dict[str, Any], schema: FeatureSchema) -> dict[str, np.ndarray]:
    images = {}
    for cam in schema.camera_names:
        key = schema.image_key(cam)
        if key not in arrays:
            raise _invalid("missing_feature", f"observation is missing camera {key!r}")
        height, width = schema.cameras[cam]
        images[cam] = _image(key, arrays[key], height, width)
    return images


def _image(key: str, value: Any, height: int, width: int) -> np.ndarray:
    expected = (height, width, 3)
    if isinstance(value, str):
        try:
            value = base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as error:
            raise _invalid("bad_image", f"{key} is not valid base64: {error}") from error
    if isinstance(value, bytes | bytearray):
        return _decode_image(key, bytes(value), height, width)
    if isinstance(value, list):
        items = _flat(value)
        if not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 255 for x in items):
            raise _invalid("bad_dtype", f"{key} as nested lists must hold integers 0..255")
        try:
            value = np.asarray(value, dtype=np.uint8) if items else np.zeros((0,), np.uint8)
        except ValueError as error:  # ragged, or nested past numpy's dimension limit
            raise _invalid("bad_shape", f"{key} must be {height} x {width} x 3 nested lists") from error
    elif isinstance(value, np.ndarray):
        if value.dtype != np.uint8:
            raise _invalid("bad_dtype", f"{key} must be uint8, got dtype {value.dtype}")
    else:
        raise _invalid("bad_image", f"{key} must be a base64 PNG/JPEG, image bytes or an array")
    if value.shape != expected:
        raise _invalid("bad_shape", f"{key} has shape {value.shape}, expected {expected}")
    return value


def _decode_image(key: str, data: bytes, height: int, width: int) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data), formats=("PNG", "JPEG")) as image:
            # Check the header's size before decoding any pixels: no decompression bombs.
            if image.size != (width, height):
                raise _invalid(
                    "bad_shape", f"{key} is {image.size[0]}x{image.size[1]}, expected {width}x{height} (WxH)"
                )
            if image.format not in ("PNG", "JPEG"):
                raise _invalid("bad_image", f"{key} is {image.format}; send PNG or JPEG")
            return np.asarray(image.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError, SyntaxError, ValueError) as error:
        # ValueError: PIL's refusal of metadata chunks that inflate past the limits above.
        raise _invalid("bad_image", f"{key} could not be decoded as PNG or JPEG: {_reason(error)}") from error
