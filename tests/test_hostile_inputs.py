"""Hostile and careless input, class by class, sent to every decoder and validator of the API: act
(JSON and msgpack bodies, images), uploads (LeRobot ``meta/*.json``, HDF5 attributes and declared
shapes), policy creation and import overrides, path and body ids, auth and HTTP.

Each case names the exact status and error code it must get; every answer must be the stable error
body, hold no NaN and no server path, and leave no file and no registry row behind."""

from __future__ import annotations

import base64
import io
import json
import re
import tarfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from PIL import Image, PngImagePlugin
from sqlalchemy import create_engine, func, inspect, select, table

from clare_client import msgpack_numpy
from tests.test_service_support import (
    CAMERA_SCHEMA,
    STATE_SCHEMA,
    TINY,
    Api,
    api_fixture,  # noqa: F401  (fixture)
    episodes,
    hdf5_file,
    lerobot_archive,
)

POLICY = "cam"
STATE = [0.1, -0.2, 0.3, 0.0]
ACT = f"/v1/policies/{POLICY}/act"
# A state-only policy too: its model, given finite values near float32's limit, overflows to NaN.
STATE_POLICY = "arm"
STATE_ACT = f"/v1/policies/{STATE_POLICY}/act"
BIG = 2**64  # one past every 64-bit integer
MSGPACK = {"Content-Type": "application/msgpack"}
# Tables a failed request must not have written to (keys and sessions are the fixture's own).
WATCHED_TABLES = ("policies", "datasets", "stages", "jobs", "adapters", "discriminators", "evaluations")
SERVER_PATH = re.compile(r"/(tmp|work|home|root|usr|opt|var|etc|proc)/")


@dataclass(frozen=True)
class Case:
    name: str
    send: Callable[[Api, Path], Any]
    status: int
    code: str

    def __str__(self) -> str:
        return self.name


# ------------------------------------------------------------------------------------------ builders


def _image() -> np.ndarray:
    return np.zeros((8, 8, 3), np.uint8)


def _png(size: tuple[int, int] = (8, 8), text: dict[str, str] | None = None, itxt: bool = False) -> bytes:
    info = PngImagePlugin.PngInfo()
    for key, value in (text or {}).items():
        if itxt:
            info.add_itxt(key, value, zip=True)
        else:
            info.add_text(key, value, zip=True)
    out = io.BytesIO()
    Image.new("RGB", size).save(out, format="PNG", pnginfo=info)
    return out.getvalue()


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width`` x ``height`` and which holds no pixels at all."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IEND", b"")


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _obs(state: Any = None, image: Any = None) -> dict[str, Any]:
    return {
        "observation.state": STATE if state is None else state,
        "observation.images.front": _image().tolist() if image is None else image,
    }


def _json(body: Any) -> Callable[[Api, Path], Any]:
    return lambda api, _: api.request("POST", ACT, role="robot", json=body)


def _raw(text: str | bytes, content_type: str = "application/json") -> Callable[[Api, Path], Any]:
    data = text.encode() if isinstance(text, str) else text
    return lambda api, _: api.request(
        "POST", ACT, role="robot", content=data, headers={"Content-Type": content_type}
    )


def _msgpack(body: Any) -> Callable[[Api, Path], Any]:
    return _raw(msgpack_numpy.packb(body), "application/msgpack")


def _mp_obs(state: Any = None) -> dict[str, Any]:
    return {
        "observation.state": np.asarray(STATE, np.float32) if state is None else state,
        "observation.images.front": _image(),
    }


def _array(dtype: str, shape: list[int], data: bytes) -> dict[str, Any]:
    return {"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape}


def _nested(depth: int, leaf: Any = 1.0) -> Any:
    value = leaf
    for _ in range(depth):
        value = [value]
    return value


def _get(path: str, role: str = "admin") -> Callable[[Api, Path], Any]:
    return lambda api, _: api.request("GET", path, role=role)


def _post(path: str, body: Any, role: str = "admin") -> Callable[[Api, Path], Any]:
    return lambda api, _: api.request("POST", path, role=role, json=body)


def _create(**changes: Any) -> Callable[[Api, Path], Any]:
    """Create a policy named ``new`` with the tiny overrides changed by ``changes``."""
    overrides = {**TINY, **changes.pop("overrides", {})}
    body = {
        "name": "new",
        "feature_schema": CAMERA_SCHEMA.to_dict(),
        "preset": "tiny",
        "overrides": overrides,
    }
    return _post("/v1/policies", {**body, **changes})


def _upload(build: Callable[[Path], Path], role: str = "operator") -> Callable[[Api, Path], Any]:
    def send(api: Api, tmp: Path) -> Any:
        path = build(tmp)
        return api.upload(POLICY, path, role=role)

    return send


def _lerobot_with_info(change: Callable[[dict[str, Any]], Any] | str) -> Callable[[Path], Path]:
    """A LeRobot archive whose meta/info.json is changed (a callable edits the parsed object; a string
    replaces the whole file)."""

    def build(tmp: Path) -> Path:
        archive = lerobot_archive(episodes(CAMERA_SCHEMA), tmp, suffix=".tar")
        info_path = tmp / "lerobot" / "meta" / "info.json"
        if isinstance(change, str):
            info_path.write_text(change)
        else:
            info = json.loads(info_path.read_text())
            change(info)
            info_path.write_text(json.dumps(info))
        archive.unlink()
        with tarfile.open(archive, "w") as out:
            out.add(tmp / "lerobot", arcname="lerobot")
        return archive

    return build


def _hdf5_with(edit: Callable[[h5py.File], None]) -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        path = hdf5_file(episodes(CAMERA_SCHEMA), tmp)
        with h5py.File(path, "r+") as file:
            edit(file)
        return path

    return build


def _set_attr(where: str, key: str, value: Any) -> Callable[[h5py.File], None]:
    def edit(file: h5py.File) -> None:
        file[where].attrs[key] = value

    return edit


def _declare_floats(count: int) -> Callable[[Path], Path]:
    """A few KiB of HDF5 whose chunked, never written actions declare ``count`` float32 values."""

    def build(tmp: Path) -> Path:
        path = tmp / "bomb.hdf5"
        with h5py.File(path, "w") as file:
            demo = file.create_group("data/demo_0")
            demo.attrs["language_instruction"] = "push"
            demo.create_dataset("actions", shape=(count // 2, 2), dtype="f4", chunks=(4096, 2))
            demo.create_dataset("obs/state", shape=(count // 4, 4), dtype="f4", chunks=(4096, 4))
        assert path.stat().st_size < 64 << 10
        return path

    return build


def _import(file: tuple[str, bytes], **fields: str) -> Callable[[Api, Path], Any]:
    data = {"name": "imported", **fields}
    return lambda api, _: api.request("POST", "/v1/policies/import", data=data, files={"file": file})


def _tar(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w") as archive:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    return out.getvalue()


def _checkpoint_config(config: dict[str, Any]) -> bytes:
    return _tar({"config.json": json.dumps({"format_version": 1, "config": config}).encode()})


DEEP = "[" * 100_000 + "]" * 100_000
DEEP_OBJECT = '{"a":' * 100_000 + "1" + "}" * 100_000
LONG_DIGITS = "9" * 5000
STATE_JSON = json.dumps(STATE)
IMAGE_JSON = json.dumps(_image().tolist())


def _act_text(state: str = STATE_JSON, task: str = '"push"', extra: str = "") -> str:
    return (
        f'{{"observation": {{"observation.state": {state}, "observation.images.front": {IMAGE_JSON}}}, '
        f'"task": {task}{extra}}}'
    )


# --------------------------------------------------------------------------------------------- cases

ACT_JSON = [
    Case("json-int-beyond-float", _raw(_act_text(f"[1{'0' * 400}, 0, 0, 0]")), 422, "out_of_range"),
    Case(
        "json-int-beyond-64-bits-in-seed",
        _json({"observation": _obs(), "task": "t", "seed": BIG}),
        422,
        "validation_error",
    ),
    Case(
        "json-huge-seed", _json({"observation": _obs(), "task": "t", "seed": 10**40}), 422, "validation_error"
    ),
    Case(
        "json-negative-seed", _json({"observation": _obs(), "task": "t", "seed": -1}), 422, "validation_error"
    ),
    Case(
        "json-version-beyond-db",
        _json({"observation": _obs(), "task": "t", "version": 2**31}),
        422,
        "validation_error",
    ),
    Case(
        "json-version-beyond-64-bits",
        _json({"observation": _obs(), "task": "t", "version": BIG}),
        422,
        "validation_error",
    ),
    Case("json-long-digit-string", _raw(_act_text(f"[{LONG_DIGITS}, 0, 0, 0]")), 422, "malformed_body"),
    Case("json-long-digit-seed", _raw(_act_text(extra=f', "seed": {LONG_DIGITS}')), 422, "malformed_body"),
    Case("json-deep-array", _raw(_act_text(DEEP)), 422, "malformed_body"),
    Case("json-deep-object", _raw(_act_text(task=DEEP_OBJECT)), 422, "malformed_body"),
    Case("json-nested-past-numpy", _json({"observation": _obs(_nested(100)), "task": "t"}), 422, "bad_shape"),
    Case(
        "json-nested-object-in-state",
        _json({"observation": _obs({"a": {"b": [1]}}), "task": "t"}),
        422,
        "bad_dtype",
    ),
    Case(
        "json-ragged-state", _json({"observation": _obs([[1.0, 2.0], [3.0]]), "task": "t"}), 422, "bad_shape"
    ),
    Case(
        "json-ragged-image",
        _json({"observation": _obs(image=[[[0, 0, 0]] * 8] * 7 + [[[0, 0]] * 8]), "task": "t"}),
        422,
        "bad_shape",
    ),
    Case(
        "json-float32-overflow",
        _json({"observation": _obs([1e300, 0, 0, 0]), "task": "t"}),
        422,
        "out_of_range",
    ),
    Case(
        "json-float32-overflow-small",
        _json({"observation": _obs([3.5e38, 0, 0, 0]), "task": "t"}),
        422,
        "out_of_range",
    ),
    Case(
        "json-output-overflows",
        lambda api, _: api.request(
            "POST",
            STATE_ACT,
            role="robot",
            json={"observation": {"observation.state": [3e38, -3e38, 3e38, 0]}, "task": "t"},
        ),
        422,
        "non_finite_actions",
    ),
    Case("json-nan", _raw(_act_text("[NaN, 0, 0, 0]")), 422, "non_finite"),
    Case("json-infinity", _raw(_act_text("[Infinity, 0, 0, 0]")), 422, "non_finite"),
    Case("json-top-level-array", _raw("[1, 2]"), 422, "malformed_body"),
    Case("json-not-utf8", _raw(b'{"task": "\xff\xfe"}'), 422, "malformed_body"),
    Case("json-observation-list", _json({"observation": [1, 2], "task": "t"}), 422, "validation_error"),
    Case("json-empty-task", _json({"observation": _obs(), "task": ""}), 422, "validation_error"),
    Case("json-task-too-long", _json({"observation": _obs(), "task": "x" * 5000}), 422, "validation_error"),
    Case(
        "json-unknown-feature-strict",
        _json({"observation": {**_obs(), "observation.x": [1]}, "task": "t", "strict": True}),
        422,
        "unknown_feature",
    ),
    Case(
        "png-ztxt-bomb",
        _json({"observation": _obs(image=_b64(_png(text={"c": "a" * (2 << 20)}))), "task": "t"}),
        422,
        "bad_image",
    ),
    Case(
        "png-itxt-bomb",
        _json({"observation": _obs(image=_b64(_png(text={"c": "a" * (2 << 20)}, itxt=True))), "task": "t"}),
        422,
        "bad_image",
    ),
    Case(
        "png-many-text-chunks",
        _json(
            {
                "observation": _obs(image=_b64(_png(text={f"k{i}": "a" * (60 << 10) for i in range(8)}))),
                "task": "t",
            }
        ),
        422,
        "bad_image",
    ),
    Case(
        "png-declares-huge-size",
        _json({"observation": _obs(image=_b64(_png_header_only(100_000, 100_000))), "task": "t"}),
        422,
        "bad_image",
    ),
    Case(
        "image-bad-base64", _json({"observation": _obs(image="not base64!"), "task": "t"}), 422, "bad_image"
    ),
    Case(
        "image-gif",
        _json({"observation": _obs(image=_b64(b"GIF89a" + b"\0" * 20)), "task": "t"}),
        422,
        "bad_image",
    ),
    Case(
        "image-values-beyond-64-bits",
        _json({"observation": _obs(image=[[[BIG, 0, 0]] * 8] * 8), "task": "t"}),
        422,
        "bad_dtype",
    ),
    Case("act-text-plain", _raw("hello", "text/plain"), 415, "unsupported_media_type"),
]

ACT_MSGPACK = [
    Case(
        "msgpack-mixed-keys-observation",
        _msgpack({"observation": {**_mp_obs(), 1: b"x"}, "task": "t"}),
        422,
        "validation_error",
    ),
    Case(
        "msgpack-mixed-keys-top",
        _msgpack({"observation": _mp_obs(), "task": "t", 7: 1}),
        422,
        "validation_error",
    ),
    Case(
        "msgpack-float32-overflow",
        _msgpack({"observation": _mp_obs(np.asarray([1e300, 0, 0, 0])), "task": "t"}),
        422,
        "out_of_range",
    ),
    Case(
        "msgpack-output-overflows",
        lambda api, _: api.request(
            "POST",
            STATE_ACT,
            role="robot",
            content=msgpack_numpy.packb(
                {
                    "observation": {"observation.state": np.asarray([3e38, -3e38, 3e38, 0], np.float32)},
                    "task": "t",
                }
            ),
            headers=MSGPACK,
        ),
        422,
        "non_finite_actions",
    ),
    Case(
        "msgpack-nan",
        _msgpack({"observation": _mp_obs(np.asarray([np.nan, 0, 0, 0], np.float32)), "task": "t"}),
        422,
        "non_finite",
    ),
    Case(
        "msgpack-seed-uint64",
        _msgpack({"observation": _mp_obs(), "task": "t", "seed": 2**64 - 1}),
        422,
        "validation_error",
    ),
    Case(
        "msgpack-version-beyond-db",
        _msgpack({"observation": _mp_obs(), "task": "t", "version": 2**40}),
        422,
        "validation_error",
    ),
    Case(
        "msgpack-object-dtype",
        _msgpack({"observation": _mp_obs(_array("|O", [4], b"\0" * 32)), "task": "t"}),
        422,
        "malformed_body",
    ),
    Case(
        "msgpack-bogus-dtype",
        _msgpack({"observation": _mp_obs(_array("zz", [4], b"\0" * 16)), "task": "t"}),
        422,
        "malformed_body",
    ),
    Case(
        "msgpack-shape-data-mismatch",
        _msgpack({"observation": _mp_obs(_array("<f4", [5], b"\0" * 16)), "task": "t"}),
        422,
        "malformed_body",
    ),
    Case(
        "msgpack-shape-beyond-64-bits",
        _msgpack({"observation": _mp_obs(_array("<f4", [2**63, 2**63], b"\0" * 16)), "task": "t"}),
        422,
        "malformed_body",
    ),
    Case(
        "msgpack-array-missing-data",
        _msgpack({"observation": _mp_obs({"__ndarray__": True, "dtype": "<f4", "shape": [4]}), "task": "t"}),
        422,
        "malformed_body",
    ),
    Case(
        "msgpack-state-2d",
        _msgpack({"observation": _mp_obs(np.zeros((4, 1), np.float32)), "task": "t"}),
        422,
        "bad_shape",
    ),
    Case(
        "msgpack-int-state",
        _msgpack({"observation": _mp_obs(np.zeros(4, np.int32)), "task": "t"}),
        422,
        "bad_dtype",
    ),
    Case(
        "msgpack-deep-nesting",
        _raw(b"\x91" * 100_000 + b"\x00", "application/msgpack"),
        422,
        "malformed_body",
    ),
    Case("msgpack-garbage", _raw(b"\xc1\xc1\xc1", "application/msgpack"), 422, "malformed_body"),
    Case("msgpack-top-level-int", _raw(b"\x05", "application/msgpack"), 422, "malformed_body"),
    Case(
        "msgpack-ragged-list-state",
        _msgpack({"observation": _mp_obs([[1.0], [2.0, 3.0]]), "task": "t"}),
        422,
        "bad_shape",
    ),
]

REGISTRY = [
    Case(
        "path-dataset-id-beyond-64-bits",
        _get(f"/v1/policies/{POLICY}/datasets/{10**20}"),
        422,
        "validation_error",
    ),
    Case(
        "path-dataset-id-beyond-db", _get(f"/v1/policies/{POLICY}/datasets/{2**31}"), 422, "validation_error"
    ),
    Case("path-dataset-id-negative", _get(f"/v1/policies/{POLICY}/datasets/-1"), 404, "unknown_dataset"),
    Case(
        "path-dataset-id-long-digits",
        _get(f"/v1/policies/{POLICY}/datasets/{LONG_DIGITS}"),
        422,
        "validation_error",
    ),
    Case("path-stage-beyond-db", _get(f"/v1/policies/{POLICY}/stages/{2**40}"), 422, "validation_error"),
    Case(
        "path-stage-cancel-beyond-db",
        _post(f"/v1/policies/{POLICY}/stages/{2**40}/cancel", None),
        422,
        "validation_error",
    ),
    Case(
        "path-evaluation-job-beyond-db",
        _get(f"/v1/policies/{POLICY}/evaluations/jobs/{2**40}"),
        422,
        "validation_error",
    ),
    Case("path-pretraining-job-beyond-db", _get(f"/v1/pretraining/{2**40}"), 422, "validation_error"),
    Case(
        "path-export-version-beyond-db",
        _get(f"/v1/policies/{POLICY}/versions/{2**40}/export"),
        422,
        "validation_error",
    ),
    Case(
        "path-key-id-beyond-db",
        lambda api, _: api.request("DELETE", f"/v1/keys/{2**40}"),
        422,
        "validation_error",
    ),
    Case(
        "body-stage-dataset-id-beyond-64-bits",
        _post(f"/v1/policies/{POLICY}/stages", {"dataset_id": BIG}),
        422,
        "validation_error",
    ),
    Case(
        "body-stage-dataset-id-missing",
        _post(f"/v1/policies/{POLICY}/stages", {"dataset_id": 2**31 - 1}),
        404,
        "unknown_dataset",
    ),
    Case(
        "body-evaluation-version-beyond-db",
        _post(f"/v1/policies/{POLICY}/evaluations", {"version": 2**40}),
        422,
        "validation_error",
    ),
    Case(
        "body-evaluation-seed-beyond-64-bits",
        _post(f"/v1/policies/{POLICY}/evaluations", {"seed": BIG}),
        422,
        "validation_error",
    ),
    Case("create-negative-mlp-ratio", _create(overrides={"mlp_ratio": -1.0}), 422, "invalid_policy_config"),
    Case("create-negative-dropout", _create(overrides={"dropout": -0.5}), 422, "invalid_policy_config"),
    Case("create-empty-cnn-channels", _create(overrides={"cnn_channels": []}), 422, "invalid_policy_config"),
    Case(
        "create-nested-cnn-channels", _create(overrides={"cnn_channels": [[8]]}), 422, "invalid_policy_config"
    ),
    Case("create-negative-text-dim", _create(overrides={"text_dim": -4}), 422, "invalid_policy_config"),
    Case("create-huge-dim", _create(overrides={"dim": 10**30}), 422, "invalid_policy_config"),
    Case(
        "create-huge-chunk-size",
        _create(overrides={"chunk_size": 2**40, "n_action_steps": 1}),
        422,
        "invalid_policy_config",
    ),
    Case(
        "create-too-many-parameters",
        _create(overrides={"dim": 4096, "num_layers": 48, "num_heads": 64}),
        422,
        "invalid_policy_config",
    ),
    Case(
        "create-absurd-camera",
        _create(feature_schema={"state_dim": 4, "action_dim": 2, "cameras": {"front": [100_000, 100_000]}}),
        422,
        "invalid_policy_config",
    ),
    Case(
        "create-server-path",
        _create(overrides={"vision_encoder": "pretrained", "vision_backbone_path": "/etc"}),
        422,
        "invalid_policy_config",
    ),
    Case("create-seed-beyond-64-bits", _create(seed=BIG), 422, "validation_error"),
    Case(
        "create-state-dim-beyond-64-bits",
        _create(feature_schema={"state_dim": BIG, "action_dim": 2}),
        422,
        "validation_error",
    ),
    Case(
        "create-clare-negative-width",
        _create(clare_overrides={"adapter_width": -3}),
        422,
        "invalid_policy_config",
    ),
    Case(
        "create-clare-empty-hidden",
        _create(clare_overrides={"discriminator_hidden": []}),
        422,
        "invalid_policy_config",
    ),
    Case(
        "create-clare-string-gamma", _create(clare_overrides={"gamma": "high"}), 422, "invalid_policy_config"
    ),
    Case(
        "create-deep-body",
        lambda api, _: api.request(
            "POST", "/v1/policies", content=DEEP, headers={"Content-Type": "application/json"}
        ),
        400,
        "bad_request",
    ),
]

IMPORT = [
    Case(
        "import-overrides-deep",
        _import(("c.tar", _tar({})), clare_overrides=DEEP_OBJECT),
        422,
        "validation_error",
    ),
    Case(
        "import-overrides-long-digits",
        _import(("c.tar", _tar({})), clare_overrides=f'{{"a": {LONG_DIGITS}}}'),
        422,
        "validation_error",
    ),
    Case(
        "import-overrides-not-object",
        _import(("c.tar", _tar({})), clare_overrides="[1]"),
        422,
        "validation_error",
    ),
    Case(
        "import-server-path-in-checkpoint",
        _import(
            ("c.tar", _checkpoint_config({"vision_encoder": "pretrained", "vision_backbone_path": "/etc"}))
        ),
        422,
        "invalid_policy_config",
    ),
    Case(
        "import-absurd-camera-in-checkpoint",
        _import(
            (
                "c.tar",
                _checkpoint_config(
                    {"schema": {"state_dim": 4, "action_dim": 2, "cameras": {"c": [10**6, 10**6]}}}
                ),
            )
        ),
        422,
        "invalid_policy_config",
    ),
    Case(
        "import-deep-config",
        _import(("c.tar", _tar({"config.json": DEEP.encode()}))),
        422,
        "invalid_policy_config",
    ),
    Case("import-not-an-archive", _import(("c.txt", b"hello")), 415, "unsupported_format"),
]


def _lerobot_with_episodes(count: int) -> Callable[[Path], Path]:
    """A LeRobot archive whose meta/episodes parquet declares ``count`` episodes (a constant column,
    a few KiB on disk)."""

    def build(tmp: Path) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        archive = lerobot_archive(episodes(CAMERA_SCHEMA), tmp, suffix=".tar")
        meta = next((tmp / "lerobot" / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        column = pa.repeat(pa.scalar(0, pa.int64()), count)
        pq.write_table(pa.table({"episode_index": column, "length": column}), meta, compression="zstd")
        archive.unlink()
        with tarfile.open(archive, "w") as out:
            out.add(tmp / "lerobot", arcname="lerobot")
        return archive

    return build


UPLOADS = [
    Case(
        "lerobot-fps-beyond-64-bits",
        _upload(_lerobot_with_info(lambda i: i.update(fps=10**30))),
        422,
        "corrupt_file",
    ),
    Case(
        "lerobot-long-digits", _upload(_lerobot_with_info(f'{{"fps": {LONG_DIGITS}}}')), 422, "corrupt_file"
    ),
    Case("lerobot-deep-info", _upload(_lerobot_with_info(DEEP)), 422, "corrupt_file"),
    Case(
        "lerobot-ragged-shape",
        _upload(_lerobot_with_info(lambda i: i["features"]["observation.state"].update(shape=[[1], [2, 3]]))),
        422,
        "schema_mismatch",
    ),
    Case(
        "lerobot-shape-beyond-64-bits",
        _upload(_lerobot_with_info(lambda i: i["features"]["observation.state"].update(shape=[BIG]))),
        422,
        "schema_mismatch",
    ),
    Case(
        "lerobot-absurd-camera",
        _upload(
            _lerobot_with_info(
                lambda i: i["features"]["observation.images.front"].update(shape=[100_000, 100_000, 3])
            )
        ),
        422,
        "schema_mismatch",
    ),
    Case(
        "lerobot-total-episodes-beyond-64-bits",
        _upload(_lerobot_with_info(lambda i: i.update(total_episodes=BIG))),
        422,
        "corrupt_file",
    ),
    Case("lerobot-declares-2m-episodes", _upload(_lerobot_with_episodes(2_000_000)), 413, "too_large"),
    Case(
        "hdf5-num-samples-string",
        _upload(_hdf5_with(_set_attr("data/demo_0", "num_samples", "many"))),
        422,
        "corrupt_file",
    ),
    Case(
        "hdf5-num-samples-array",
        _upload(_hdf5_with(_set_attr("data/demo_0", "num_samples", [1, 2]))),
        422,
        "corrupt_file",
    ),
    Case(
        "hdf5-num-samples-inf",
        _upload(_hdf5_with(_set_attr("data/demo_0", "num_samples", np.inf))),
        422,
        "corrupt_file",
    ),
    Case(
        "hdf5-fps-infinite",
        _upload(_hdf5_with(_set_attr("data", "env_args", '{"env_kwargs": {"control_freq": Infinity}}'))),
        422,
        "corrupt_file",
    ),
    Case(
        "hdf5-fps-beyond-64-bits",
        _upload(_hdf5_with(_set_attr("data", "env_args", f'{{"env_kwargs": {{"control_freq": {BIG}}}}}'))),
        422,
        "corrupt_file",
    ),
    Case(
        "hdf5-deep-json-attribute",
        _upload(_hdf5_with(_set_attr("data", "problem_info", DEEP_OBJECT))),
        422,
        "corrupt_file",
    ),
    Case(
        "hdf5-long-digits-attribute",
        _upload(_hdf5_with(_set_attr("data", "env_args", f'{{"x": {LONG_DIGITS}}}'))),
        422,
        "corrupt_file",
    ),
    Case(
        "hdf5-state-keys-deep",
        _upload(_hdf5_with(_set_attr("data", "clare_state_keys", DEEP))),
        422,
        "corrupt_file",
    ),
    Case("hdf5-declares-43m-floats", _upload(_declare_floats(43_000_000)), 413, "too_large"),
    Case(
        "upload-not-a-dataset",
        lambda api, tmp: api.request(
            "POST", f"/v1/policies/{POLICY}/datasets", role="operator", files={"file": ("x.txt", b"hi")}
        ),
        415,
        "unsupported_format",
    ),
]

AUTH_HTTP = [
    Case(
        "upload-without-key",
        lambda api, _: api.client.post(f"/v1/policies/{POLICY}/datasets", files={"file": ("d.hdf5", b"x")}),
        401,
        "missing_key",
    ),
    Case(
        "upload-wrong-key",
        lambda api, _: api.client.post(
            f"/v1/policies/{POLICY}/datasets",
            files={"file": ("d.hdf5", b"x")},
            headers={"Authorization": "Bearer nope"},
        ),
        401,
        "invalid_key",
    ),
    Case(
        "upload-viewer-key",
        _upload(lambda tmp: hdf5_file(episodes(CAMERA_SCHEMA), tmp), role="viewer"),
        403,
        "forbidden",
    ),
    Case(
        "upload-robot-key",
        _upload(lambda tmp: hdf5_file(episodes(CAMERA_SCHEMA), tmp), role="robot"),
        403,
        "forbidden",
    ),
    Case(
        "import-operator-key",
        lambda api, _: api.request(
            "POST", "/v1/policies/import", role="operator", data={"name": "x"}, files={"file": ("c.tar", b"")}
        ),
        403,
        "forbidden",
    ),
    Case(
        "pretraining-without-key",
        lambda api, _: api.client.post(
            "/v1/pretraining", data={"name": "x"}, files={"files": ("d.hdf5", b"x")}
        ),
        401,
        "missing_key",
    ),
    Case(
        "basic-auth",
        lambda api, _: api.client.get("/v1/policies", headers={"Authorization": "Basic YTpi"}),
        401,
        "missing_key",
    ),
    Case(
        "huge-key",
        lambda api, _: api.client.get("/v1/policies", headers={"Authorization": "Bearer " + "k" * 60_000}),
        401,
        "invalid_key",
    ),
    Case("act-viewer-key", lambda api, _: api.request("POST", ACT, role="viewer", json={}), 403, "forbidden"),
    Case("method-not-allowed", lambda api, _: api.request("PUT", "/v1/policies"), 405, "method_not_allowed"),
    Case("unknown-route", _get("/v1/nothing-here"), 404, "not_found"),
    Case("act-body-too-large", _raw(b" " * (17 << 20)), 413, "body_too_large"),
]

CASES = ACT_JSON + ACT_MSGPACK + REGISTRY + IMPORT + UPLOADS + AUTH_HTTP


def _footprint(api: Api) -> tuple[dict[str, int], set[str]]:
    """Rows of every watched table, and every file of the store and the scratch area."""
    engine = create_engine(api.settings.database_url)
    try:
        names = set(inspect(engine).get_table_names())
        with engine.connect() as connection:
            rows = {
                name: connection.execute(select(func.count()).select_from(table(name))).scalar_one()
                for name in WATCHED_TABLES
                if name in names
            }
    finally:
        engine.dispose()
    roots = [Path(api.settings.artifact_root), api.settings.scratch_dir]
    files = {str(p) for root in roots for p in root.rglob("*") if p.is_file()}
    return rows, files


def _refuse_constant(constant: str) -> None:
    raise AssertionError(f"the response holds {constant}")


@pytest.mark.parametrize("case", CASES, ids=str)
def test_hostile_input_gets_its_4xx_and_leaves_nothing(api: Api, tmp_path: Path, case: Case) -> None:
    api.create_policy(POLICY, CAMERA_SCHEMA)
    api.create_policy(STATE_POLICY, STATE_SCHEMA)
    before = _footprint(api)
    response = case.send(api, tmp_path)
    assert response.status_code == case.status, response.text[:500]
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert body["error"]["code"] == case.code, body
    json.loads(response.text, parse_constant=_refuse_constant)  # strict JSON: no NaN, no Infinity
    assert not SERVER_PATH.search(body["error"]["message"]), body["error"]["message"]
    if case.status == 405:
        assert "GET" in response.headers["Allow"] and "POST" in response.headers["Allow"]
    assert _footprint(api) == before


def test_the_suite_covers_every_surface_with_enough_cases() -> None:
    """The issue asks for at least 60 cases across act, uploads, import, registry, auth and HTTP."""
    assert len(CASES) >= 60 and len({case.name for case in CASES}) == len(CASES)
    assert all(group for group in (ACT_JSON, ACT_MSGPACK, REGISTRY, IMPORT, UPLOADS, AUTH_HTTP))
