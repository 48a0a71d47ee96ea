"""HDF5 demonstrations in the LIBERO / robomimic layout, read with validation and written back.

The layout: ``data/demo_N/actions`` (T, A), ``data/demo_N/obs/<key>`` per observation, and file
metadata in ``data.attrs``. LIBERO writes ``problem_info`` (JSON with ``language_instruction``) and
``env_args``; robomimic writes only ``env_args`` (JSON with ``env_name`` and ``env_kwargs``).

Observation keys map to the feature schema: uint8 (T, H, W, 3) keys named ``<cam>_rgb`` (LIBERO)
or ``<cam>_image`` (robomimic) become camera ``<cam>``; the low-dimensional keys are concatenated
into ``observation.state``, in the order stored by :func:`write_hdf5` (``clare_state_keys``), in a
caller's declared order, or else sorted by name. Images are taken as stored (LIBERO's are rendered
upside down; a policy trained on them sees them that way).
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from clare.data.episodes import Episode, EpisodeDataset
from clare.data.errors import DatasetError
from clare.data.schema import FeatureSchema
from clare.progress import progress_bar
from clare.staging import make_readable

DEFAULT_FPS = 20
MAX_FPS = 10_000
DEFAULT_MAX_BYTES = 8 << 30
MAX_EPISODE_FRAMES = 100_000
STATE_KEYS_ATTR = "clare_state_keys"
_CAMERA_SUFFIXES = ("_rgb", "_image")
_DEMO = re.compile(r"demo_(\d+)")


def write_hdf5(
    dataset: EpisodeDataset,
    path: Path,
    *,
    state_keys: dict[str, int] | None = None,
    progress: bool = False,
) -> Path:
    """Write ``dataset`` as a LIBERO-style HDF5 file, atomically (temporary file, then rename).

    ``state_keys`` splits ``observation.state`` into named obs keys (for example
    ``{"ee_pos": 3, "gripper_states": 2}``); by default the whole state is one key, ``state``.
    """
    dataset.validate()
    path = Path(path)
    keys = state_keys or {"state": dataset.schema.state_dim}
    if sum(keys.values()) != dataset.schema.state_dim or min(keys.values()) <= 0:
        raise ValueError(f"state_keys {keys} do not split a state of {dataset.schema.state_dim} values")
    overlap = {f"{cam}_rgb" for cam in dataset.schema.camera_names} & set(keys)
    if overlap:
        raise ValueError(f"state_keys {sorted(overlap)} collide with camera keys")
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, staging = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
    os.close(handle)
    try:
        with h5py.File(staging, "w") as file:
            data = file.create_group("data")
            tasks = dataset.tasks
            if len(tasks) == 1:
                data.attrs["problem_info"] = json.dumps({"language_instruction": tasks[0]})
            data.attrs["env_args"] = json.dumps(
                {"env_name": "clare", "env_kwargs": {"control_freq": dataset.fps}}
            )
            data.attrs[STATE_KEYS_ATTR] = json.dumps(list(keys))
            data.attrs["total"] = dataset.num_frames
            data.attrs["num_demos"] = len(dataset.episodes)
            for index, episode in enumerate(
                progress_bar(dataset.episodes, desc="write HDF5", unit="demo", disable=not progress)
            ):
                demo = data.create_group(f"demo_{index}")
                demo.attrs["num_samples"] = episode.length
                demo.attrs["language_instruction"] = episode.task
                demo.create_dataset("actions", data=episode.action)
                obs = demo.create_group("obs")
                offset = 0
                for key, width in keys.items():
                    obs.create_dataset(key, data=episode.state[:, offset : offset + width])
                    offset += width
                for cam in dataset.schema.camera_names:
                    obs.create_dataset(f"{cam}_rgb", data=episode.images[cam])
        make_readable(Path(staging))
        os.replace(staging, path)
    except BaseException:
        Path(staging).unlink(missing_ok=True)
        raise
    return path


def read_hdf5(
    path: Path,
    *,
    task: str | None = None,
    state_keys: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    progress: bool = False,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_ratio: float | None = None,
    ratio_grace_bytes: int = 16 << 20,
) -> EpisodeDataset:
    """Read and validate a LIBERO / robomimic HDF5 file.

    The instruction is ``task`` if given, else the demo's ``language_instruction`` attribute, else
    LIBERO's ``problem_info``, else robomimic's ``env_args`` environment name (robomimic files
    carry no language). ``cameras`` selects cameras by name; ``max_bytes`` bounds what is loaded,
    checked from the declared dataset shapes before anything is read; with ``max_ratio`` they may also
    declare at most that many times the file's size once past ``ratio_grace_bytes`` (an 8 KiB file
    of unallocated chunks can declare gigabytes of fill values).
    """
    path = Path(path)
    try:
        file = h5py.File(path, "r")
    except OSError as error:
        raise DatasetError("corrupt_file", f"{path.name} is not a readable HDF5 file: {error}") from None
    if max_ratio is not None:
        max_bytes = min(max_bytes, max(int(max_ratio * path.stat().st_size), ratio_grace_bytes))
    try:
        with file:
            return _read(file, path.name, task, state_keys, cameras, progress, max_bytes)
    except (OSError, KeyError, RuntimeError) as error:
        raise DatasetError("corrupt_file", f"{path.name} cannot be read: {error}") from None


def _read(
    file: h5py.File,
    name: str,
    task: str | None,
    state_keys: Sequence[str] | None,
    cameras: Sequence[str] | None,
    progress: bool,
    max_bytes: int,
) -> EpisodeDataset:
    data = _child(file, "data", name, h5py.Group)
    demos = sorted(
        (key for key in data if _DEMO.fullmatch(key)), key=lambda key: int(_DEMO.fullmatch(key).group(1))
    )
    if not demos:
        raise DatasetError("empty", f"{name} has no data/demo_N groups")
    attrs = data.attrs
    env_args = _json_attr(attrs, "env_args")
    problem_info = _json_attr(attrs, "problem_info")
    fps = _fps(env_args)
    first = _child(_child(data, demos[0], name, h5py.Group), "obs", f"{demos[0]}", h5py.Group)
    low_dim, camera_keys = _classify(first, demos[0])
    state_order = _state_order(attrs, low_dim, state_keys, demos[0])
    camera_map = _select_cameras(camera_keys, cameras, demos[0])
    total = 0
    for demo_name in demos:
        demo = _child(data, demo_name, name, h5py.Group)
        for dataset in _datasets(demo, demo_name):
            total += dataset.size * dataset.dtype.itemsize
            if dataset.ndim and dataset.shape[0] > MAX_EPISODE_FRAMES:
                raise DatasetError(
                    "too_large",
                    f"{demo_name} declares {dataset.shape[0]} frames (limit {MAX_EPISODE_FRAMES})",
                )
        if total > max_bytes:
            raise DatasetError(
                "too_large",
                f"{name} declares more than {max_bytes} bytes of demonstrations "
                f"(the limit for a file of {file.id.get_filesize()} bytes)",
            )

    episodes = [
        _read_demo(data[demo_name], demo_name, state_order, camera_map, task, problem_info, env_args)
        for demo_name in progress_bar(demos, desc="read HDF5", unit="demo", disable=not progress)
    ]
    first_episode = episodes[0]
    schema = FeatureSchema(
        state_dim=first_episode.state.shape[1],
        action_dim=first_episode.action.shape[1],
        cameras={cam: frames.shape[1:3] for cam, frames in first_episode.images.items()},
    )
    reference = _frame_shapes(first_episode)
    for demo_name, episode in zip(demos, episodes, strict=True):
        for what, shape in _frame_shapes(episode).items():
            if shape != reference[what]:
                raise DatasetError(
                    "schema_mismatch",
                    f"{demo_name}: {what} has per-frame shape {shape}, {demos[0]} has {reference[what]}",
                )
    dataset = EpisodeDataset(schema=schema, episodes=episodes, fps=fps)
    dataset.validate()
    return dataset


def _frame_shapes(episode: Episode) -> dict[str, tuple[int, ...]]:
    shapes = {"observation.state": episode.state.shape[1:], "actions": episode.action.shape[1:]}
    shapes.update({f"camera {cam}": frames.shape[1:] for cam, frames in episode.images.items()})
    return shapes


def _read_demo(
    demo: h5py.Group,
    name: str,
    state_order: list[str],
    camera_map: dict[str, str],
    task: str | None,
    problem_info: dict[str, Any],
    env_args: dict[str, Any],
) -> Episode:
    """One demo as an Episode, its arrays checked for shape, dtype, length and finiteness."""
    actions = _array(_child(demo, "actions", name, h5py.Dataset), f"{name}/actions", 2)
    length = actions.shape[0]
    if length == 0:
        raise DatasetError("empty", f"{name} has no frames")
    num_samples = _int_attr(demo.attrs, "num_samples", name)
    if num_samples is not None and num_samples != length:
        raise DatasetError(
            "corrupt_file", f"{name}: num_samples is {num_samples} but actions has {length} rows"
        )
    obs = _child(demo, "obs", name, h5py.Group)
    parts = []
    for key in state_order:
        where = f"{name}/obs/{key}"
        part = _array(_child(obs, key, f"{name}/obs", h5py.Dataset), where, 2)
        parts.append(_same_length(part, length, where).astype(np.float32))
    images = {}
    for cam, key in camera_map.items():
        where = f"{name}/obs/{key}"
        frames = _child(obs, key, f"{name}/obs", h5py.Dataset)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise DatasetError(
                "schema_mismatch",
                f"{where} has shape {frames.shape} and dtype {frames.dtype}, expected (T, H, W, 3) uint8",
            )
        images[cam] = _same_length(frames[()], length, where)
    instruction = task or _instruction(demo.attrs, problem_info, env_args)
    if not instruction:
        raise DatasetError(
            "schema_mismatch",
            f"{name} has no task instruction (no language_instruction, problem_info or env_args)",
        )
    return Episode(
        task=instruction,
        state=np.concatenate(parts, axis=1),
        action=actions.astype(np.float32),
        images=images,
    )


def _child(group: h5py.Group, key: str, where: str, kind: type | tuple[type, ...]) -> Any:
    """The member ``key`` of ``group``, refusing links that could reach outside the file."""
    link = group.get(key, getlink=True)
    if link is None:
        raise DatasetError("corrupt_file", f"{where} has no {key!r}")
    if not isinstance(link, h5py.HardLink):
        raise DatasetError(
            "unsafe_archive", f"{where}/{key} is a {type(link).__name__}; links are not accepted"
        )
    member = group[key]
    if not isinstance(member, kind):
        expected = "group" if kind is h5py.Group else "dataset"
        raise DatasetError("corrupt_file", f"{where}/{key} is not an HDF5 {expected}")
    if isinstance(member, h5py.Dataset) and (member.is_virtual or member.external):
        raise DatasetError("unsafe_archive", f"{where}/{key} stores its data outside the file")
    return member


def _datasets(group: h5py.Group, where: str) -> list[h5py.Dataset]:
    found = []
    for key in group:
        member = _child(group, key, where, (h5py.Group, h5py.Dataset))
        found.extend(_datasets(member, f"{where}/{key}") if isinstance(member, h5py.Group) else [member])
    return found


def _int_attr(attrs: h5py.AttributeManager, key: str, where: str) -> int | None:
    """An integer attribute, or None; a string, an array, a fraction or a non-finite number is refused."""
    raw = attrs.get(key)
    if raw is None:
        return None
    value = raw.item() if isinstance(raw, np.ndarray) and raw.size == 1 else raw
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool):
        raise DatasetError("corrupt_file", f"{where}.attrs[{key!r}] is not an integer: {str(raw)[:40]}")
    return value


def _loads(text: str) -> Any:
    """``json.loads``, with every way hostile text fails (nesting, digit limits) as JSONDecodeError."""
    try:
        return json.loads(text)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", text[:40], 0) from None
    except json.JSONDecodeError:
        raise
    except ValueError as error:  # integers past Python's digit limit
        raise json.JSONDecodeError(str(error)[:120], text[:40], 0) from None


def _json_attr(attrs: h5py.AttributeManager, key: str) -> dict[str, Any]:
    raw = attrs.get(key)
    if raw is None:
        return {}
    if isinstance(raw, bytes):
        raw = raw.decode("utf-8", errors="replace")
    try:
        value = _loads(str(raw))
    except json.JSONDecodeError as error:
        raise DatasetError("corrupt_file", f"data.attrs[{key!r}] is not valid JSON: {error}") from None
    if not isinstance(value, dict):
        raise DatasetError("corrupt_file", f"data.attrs[{key!r}] is not a JSON object")
    return value


def _fps(env_args: dict[str, Any]) -> int:
    kwargs = env_args.get("env_kwargs")
    value = kwargs.get("control_freq") if isinstance(kwargs, dict) else None
    if value is None:
        return DEFAULT_FPS
    if (
        not isinstance(value, int | float)
        or isinstance(value, bool)
        or not math.isfinite(value)
        or not 0 < value <= MAX_FPS
        or int(value) != value
    ):
        raise DatasetError(
            "corrupt_file", f"env_args control_freq {str(value)[:40]} is not an integer in 1..{MAX_FPS}"
        )
    return int(value)


def _classify(obs: h5py.Group, where: str) -> tuple[list[str], dict[str, str]]:
    """Split obs keys into low-dimensional keys and cameras (camera name -> key)."""
    low_dim, cameras = [], {}
    for key in obs:
        member = _child(obs, key, f"{where}/obs", h5py.Dataset)
        camera = next((key.removesuffix(s) for s in _CAMERA_SUFFIXES if key.endswith(s) and key != s), None)
        if camera and member.ndim == 4:
            cameras[camera] = key
        elif member.ndim in (1, 2) and np.issubdtype(member.dtype, np.number):
            low_dim.append(key)
    return sorted(low_dim), cameras


def _state_order(
    attrs: h5py.AttributeManager, low_dim: list[str], declared: Sequence[str] | None, where: str
) -> list[str]:
    if declared is not None:
        order = list(declared)
    elif STATE_KEYS_ATTR in attrs:
        order = _json_list(attrs[STATE_KEYS_ATTR])
    else:
        order = low_dim
    missing = [key for key in order if key not in low_dim]
    if missing:
        raise DatasetError(
            "schema_mismatch", f"{where}/obs has no low-dimensional key {missing[0]!r} (has {low_dim})"
        )
    if not order:
        raise DatasetError(
            "schema_mismatch", f"{where}/obs has no low-dimensional keys for observation.state"
        )
    return order


def _json_list(raw: Any) -> list[str]:
    try:
        value = _loads(raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else str(raw))
    except json.JSONDecodeError:
        value = None
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise DatasetError("corrupt_file", f"data.attrs[{STATE_KEYS_ATTR!r}] is not a JSON list of names")
    return value


def _select_cameras(available: dict[str, str], wanted: Sequence[str] | None, where: str) -> dict[str, str]:
    if wanted is None:
        return dict(sorted(available.items()))
    missing = [cam for cam in wanted if cam not in available]
    if missing:
        raise DatasetError(
            "schema_mismatch", f"{where}/obs has no camera {missing[0]!r} (has {sorted(available)})"
        )
    return {cam: available[cam] for cam in wanted}


def _array(dataset: h5py.Dataset, where: str, ndim: int) -> np.ndarray:
    array = dataset[()]
    if array.ndim == 1 and ndim == 2:
        array = array[:, None]
    if array.ndim != ndim or not np.issubdtype(array.dtype, np.number):
        raise DatasetError(
            "schema_mismatch",
            f"{where} has shape {array.shape} and dtype {array.dtype}, expected a (T, D) number array",
        )
    if np.issubdtype(array.dtype, np.floating) and not np.isfinite(array).all():
        raise DatasetError("non_finite", f"{where} contains NaN or inf")
    return array


def _same_length(array: np.ndarray, length: int, where: str) -> np.ndarray:
    if array.shape[0] != length:
        raise DatasetError("corrupt_file", f"{where} has {array.shape[0]} frames, actions has {length}")
    return array


def _instruction(
    demo_attrs: h5py.AttributeManager, problem_info: dict[str, Any], env_args: dict[str, Any]
) -> str:
    for value in (
        demo_attrs.get("language_instruction"),
        problem_info.get("language_instruction"),
        env_args.get("env_name"),
    ):
        if isinstance(value, bytes):
            value = value.decode("utf-8", errors="replace")
        if isinstance(value, list | np.ndarray):
            value = " ".join(str(v) for v in value)
        if isinstance(value, str) and value.strip():
            return value.strip()
    return ""
