"""LeRobot v3 datasets on disk, read with full validation and written in the same layout.

The layout is LeRobot's ``codebase_version`` v3.0: ``meta/info.json`` (fps, features, totals, path
templates), ``meta/tasks.parquet`` (task strings as the pandas index, ``task_index`` column),
``meta/episodes/chunk-000/file-000.parquet`` (one row per episode: length, tasks, where its frames
are), ``meta/stats.json`` and ``data/chunk-000/file-000.parquet`` with one row per frame.

Camera streams are written the way LeRobot stores ``dtype: "image"`` features: a struct
``{"bytes": PNG, "path": null}`` per frame inside the parquet. Reading also takes LeRobot's default,
``dtype: "video"`` (one mp4 per camera and file under ``videos/``, located by ``info.json``'s
``video_path`` and each episode's ``videos/<key>/{chunk_index,file_index,from_timestamp}``), decoded
by :mod:`clare.data.video` at the frames' ``timestamp`` s.

The reader reads what it is asked for: the state is the concatenation of ``state_keys`` (default
``observation.state``), and only the cameras in ``cameras`` (default: all) are decoded. Every other
feature is named in the dataset's ``ignored`` map, with the reason, and costs nothing to read.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from clare.data.episodes import Episode, EpisodeDataset
from clare.data.errors import DatasetError
from clare.data.schema import ACTION, IMAGE_PREFIX, OBSERVATION_PREFIX, STATE, FeatureSchema
from clare.progress import progress_bar
from clare.staging import staged_directory

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_MAX_BYTES = 8 << 30
DATA_FILE_SIZE_MB = 100

_INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_FLOAT_TYPES = {"float32": pa.float32(), "float64": pa.float64()}
_IMAGE_FORMATS = {"PNG", "JPEG"}
# Sanity bounds on what info.json may declare, checked before any array of that size is allocated.
MAX_DIMENSION = 1 << 16
MAX_FPS = 10_000
MAX_EPISODES = 1_000_000
MAX_EPISODES_META_BYTES = 1 << 30
MAX_EPISODE_FRAMES = 100_000
MAX_TASKS = 100_000
MAX_TASK_TEXT_BYTES = 64 << 20
_INDEX_BYTES = 8  # each of episode_index, frame_index, task_index (and timestamp) as decoded


# ----------------------------------------------------------------------------------------------- writing


def write_lerobot(
    dataset: EpisodeDataset, root: Path, *, progress: bool = False, file_size_mb: int = DATA_FILE_SIZE_MB
) -> Path:
    """Write ``dataset`` as a LeRobot v3 dataset at ``root`` (a new or empty directory).

    A state split over several keys (``schema.state_keys``, e.g. ``observation.state`` then
    ``observation.environment_state``) is written as one feature per key, each its slice of the state,
    as LeRobot stores them; reading it back takes the same ``state_keys``. Frames go to
    ``data/chunk-XXX/file-YYY.parquet``, a new file once one holds ``file_size_mb`` (whole episodes
    per file, as LeRobot does). Files are written to a temporary directory beside
    ``root`` and moved into place at the end, so a failure leaves nothing behind.
    """
    dataset.validate()
    root = Path(root)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise FileExistsError(f"{root} exists and is not an empty directory")
    with staged_directory(root) as staging:
        _write_into(dataset, staging, progress, file_size_mb << 20)
    return root


class _DataFiles:
    """Episode tables gathered into data files of about ``max_bytes`` each."""

    def __init__(self, root: Path, schema: FeatureSchema, max_bytes: int) -> None:
        self.root = root
        self.max_bytes = max_bytes
        self.metadata = {"huggingface": json.dumps({"info": {"features": _hf_features(schema)}})}
        self.pending: list[pa.Table] = []
        self.pending_bytes = 0
        self.file_number = 0

    @property
    def location(self) -> tuple[int, int]:
        """(chunk_index, file_index) of the file the next episode goes to."""
        return divmod(self.file_number, CHUNKS_SIZE)

    def reserve(self, nbytes: int) -> None:
        """Start a new file if ``nbytes`` more would overflow a non-empty one."""
        if self.pending and self.pending_bytes + nbytes > self.max_bytes:
            self.flush()

    def add(self, table: pa.Table) -> None:
        self.pending.append(table)
        self.pending_bytes += table.nbytes

    def flush(self) -> None:
        if not self.pending:
            return
        chunk_index, file_index = self.location
        table = pa.concat_tables(self.pending).replace_schema_metadata(self.metadata)
        _write_parquet(table, self.root / DATA_PATH.format(chunk_index=chunk_index, file_index=file_index))
        self.pending, self.pending_bytes = [], 0
        self.file_number += 1


def _write_into(dataset: EpisodeDataset, root: Path, progress: bool, max_file_bytes: int) -> None:
    schema = dataset.schema
    tasks = list(dict.fromkeys(episode.task for episode in dataset.episodes))
    task_index = {task: i for i, task in enumerate(tasks)}
    stats = _StatsAccumulator(schema)
    files = _DataFiles(root, schema, max_file_bytes)
    episode_rows: list[dict[str, Any]] = []
    start = 0
    for index, episode in enumerate(
        progress_bar(dataset.episodes, desc="write LeRobot v3", unit="episode", disable=not progress)
    ):
        length = episode.length
        frame_index = np.arange(length, dtype=np.int64)
        table = pa.table(
            {
                **{key: _fixed_list(values) for key, values in _state_parts(schema, episode.state)},
                **{schema.image_key(cam): _png_structs(episode.images[cam]) for cam in schema.camera_names},
                ACTION: _fixed_list(episode.action),
                "timestamp": pa.array((frame_index / dataset.fps).astype(np.float32)),
                "frame_index": pa.array(frame_index),
                "episode_index": pa.array(np.full(length, index, dtype=np.int64)),
                "index": pa.array(start + frame_index),
                "task_index": pa.array(np.full(length, task_index[episode.task], dtype=np.int64)),
            }
        )
        files.reserve(table.nbytes)
        chunk_index, file_index = files.location
        files.add(table)
        row: dict[str, Any] = {
            "episode_index": index,
            "tasks": [episode.task],
            "length": length,
            "data/chunk_index": chunk_index,
            "data/file_index": file_index,
            "dataset_from_index": start,
            "dataset_to_index": start + length,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        for name, values in (*_state_parts(schema, episode.state), (ACTION, episode.action)):
            for stat, value in _vector_stats(values).items():
                row[f"stats/{name}/{stat}"] = value
        episode_rows.append(row)
        stats.add(episode)
        start += length
    files.flush()

    _write_parquet(
        pa.Table.from_pylist(episode_rows), root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    )
    _write_parquet(_tasks_table(tasks), root / TASKS_PATH)
    _write_json(root / STATS_PATH, stats.result())
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": None,
        "total_episodes": len(dataset.episodes),
        "total_frames": start,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": max_file_bytes >> 20,
        "video_files_size_in_mb": 500,
        "fps": dataset.fps,
        "splits": {"train": f"0:{len(dataset.episodes)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": _info_features(schema),
    }
    _write_json(root / INFO_PATH, info)


def _state_parts(schema: FeatureSchema, state: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The state's slice of each state key, in order."""
    parts, offset = [], 0
    for key, dim in schema.state_keys:
        parts.append((key, state[:, offset : offset + dim]))
        offset += dim
    return parts


def _fixed_list(values: np.ndarray) -> pa.Array:
    values = np.ascontiguousarray(values, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _png_structs(frames: np.ndarray) -> pa.Array:
    encoded = []
    for frame in frames:
        buffer = BytesIO()
        Image.fromarray(frame, mode="RGB").save(buffer, format="PNG", compress_level=1)
        encoded.append(buffer.getvalue())
    return pa.StructArray.from_arrays(
        [pa.array(encoded, pa.binary()), pa.nulls(len(encoded), pa.string())], names=["bytes", "path"]
    )


def _info_features(schema: FeatureSchema) -> dict[str, Any]:
    features: dict[str, Any] = {}
    start = 0
    for key, dim in schema.state_keys:
        features[key] = {
            "dtype": "float32",
            "shape": [dim],
            "names": [f"state_{i}" for i in range(start, start + dim)],
        }
        start += dim
    for cam in schema.camera_names:
        h, w = schema.cameras[cam]
        features[schema.image_key(cam)] = {
            "dtype": "image",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
        }
    features[ACTION] = {
        "dtype": "float32",
        "shape": [schema.action_dim],
        "names": [f"action_{i}" for i in range(schema.action_dim)],
    }
    features.update(_INDEX_FEATURES)
    return features


def _hf_features(schema: FeatureSchema) -> dict[str, Any]:
    """The Hugging Face ``datasets`` feature description, so ``datasets`` decodes the image structs."""

    def sequence(length: int) -> dict[str, Any]:
        return {"feature": {"dtype": "float32", "_type": "Value"}, "length": length, "_type": "Sequence"}

    features: dict[str, Any] = {key: sequence(dim) for key, dim in schema.state_keys}
    features.update({schema.image_key(cam): {"_type": "Image"} for cam in schema.camera_names})
    features[ACTION] = sequence(schema.action_dim)
    features.update(
        {name: {"dtype": spec["dtype"], "_type": "Value"} for name, spec in _INDEX_FEATURES.items()}
    )
    return features


def _tasks_table(tasks: list[str]) -> pa.Table:
    """Tasks with pandas metadata making ``task`` the index, as ``pandas.read_parquet`` expects."""
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "task": pa.array(tasks)})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _vector_stats(values: np.ndarray) -> dict[str, list[float] | list[int]]:
    values = values.astype(np.float64)
    return {
        "min": values.min(axis=0).tolist(),
        "max": values.max(axis=0).tolist(),
        "mean": values.mean(axis=0).tolist(),
        "std": values.std(axis=0).tolist(),
        "count": [int(values.shape[0])],
    }


class _StatsAccumulator:
    """Dataset-wide statistics in LeRobot's stats.json form, gathered one episode at a time."""

    def __init__(self, schema: FeatureSchema) -> None:
        self.schema = schema
        self.vectors: dict[str, list[np.ndarray]] = {key: [] for key in schema.state_key_names}
        self.vectors[ACTION] = []
        self.images: dict[str, dict[str, Any]] = {}

    def add(self, episode: Episode) -> None:
        for key, values in _state_parts(self.schema, episode.state):
            self.vectors[key].append(values)
        self.vectors[ACTION].append(episode.action)
        for cam, frames in episode.images.items():
            pixels = frames.reshape(-1, 3).astype(np.float64) / 255.0
            entry = self.images.setdefault(
                cam, {"sum": np.zeros(3), "sq": np.zeros(3), "min": np.ones(3), "max": np.zeros(3), "n": 0}
            )
            entry["sum"] += pixels.sum(axis=0)
            entry["sq"] += (pixels**2).sum(axis=0)
            entry["min"] = np.minimum(entry["min"], pixels.min(axis=0))
            entry["max"] = np.maximum(entry["max"], pixels.max(axis=0))
            entry["n"] += pixels.shape[0]

    def result(self) -> dict[str, Any]:
        stats: dict[str, Any] = {
            name: _vector_stats(np.concatenate(parts)) for name, parts in self.vectors.items()
        }
        for cam, entry in self.images.items():
            mean = entry["sum"] / entry["n"]
            std = np.sqrt(np.maximum(entry["sq"] / entry["n"] - mean**2, 0.0))
            frames = entry["n"] // (self.schema.cameras[cam][0] * self.schema.cameras[cam][1])

            def per_channel(value: np.ndarray) -> list[list[list[float]]]:
                return value.reshape(3, 1, 1).tolist()

            stats[self.schema.image_key(cam)] = {
                "min": per_channel(entry["min"]),
                "max": per_channel(entry["max"]),
                "mean": per_channel(mean),
                "std": per_channel(std),
                "count": [int(frames)],
            }
        return stats


def _write_parquet(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False))


# ----------------------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class _Layout:
    """What info.json promises for the features read: the schema, dtypes on disk, totals, videos."""

    schema: FeatureSchema
    fps: int
    dtypes: dict[str, str]
    total_episodes: int | None
    total_frames: int | None
    videos: frozenset[str] = frozenset()  # cameras stored as video
    video_path: str = ""
    ignored: dict[str, str] = field(default_factory=dict)

    @property
    def vector_keys(self) -> list[str]:
        return [*self.schema.state_key_names, ACTION]


def read_lerobot(
    root: Path,
    *,
    state_keys: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    progress: bool = False,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> EpisodeDataset:
    """Read and validate a LeRobot v3 dataset directory.

    Checks that info.json exists and parses, that the ``state_keys`` (default ``observation.state``)
    and ``action`` are present with the declared shapes and float dtypes, that each camera read is an
    ``image`` or ``video`` feature of (height, width, 3), that values are finite and that episode
    lengths agree with ``meta/episodes``. ``cameras`` selects the cameras read (default: all).
    ``max_bytes`` bounds the unpacked size of the parquet data, read from its metadata first.
    """
    root = Path(root)
    layout = _read_info(root, list(state_keys) if state_keys else [STATE], cameras)
    tasks = _read_tasks(root)
    episodes_meta = _read_episodes_meta(root, sorted(layout.videos), max_bytes)
    _check_episode_lengths(episodes_meta)
    table = _read_data(root, layout, max_bytes)
    columns = _frame_columns(table, layout)
    order = np.lexsort((columns["frame_index"], columns["episode_index"]))
    episode_of_row = columns["episode_index"][order]
    found, starts, counts = np.unique(episode_of_row, return_index=True, return_counts=True)
    found_lengths = dict(zip(found.tolist(), zip(starts.tolist(), counts.tolist(), strict=True), strict=True))

    listed = [int(i) for i in episodes_meta["episode_index"]]
    if len(set(listed)) != len(listed):
        raise DatasetError("corrupt_file", "meta/episodes lists an episode_index more than once")
    unlisted = sorted(set(found_lengths) - set(listed))
    if unlisted:
        raise DatasetError(
            "corrupt_file", f"data/ has frames of episodes {unlisted[:5]} missing from meta/episodes"
        )
    if layout.total_episodes is not None and layout.total_episodes != len(listed):
        raise DatasetError(
            "corrupt_file",
            f"info.json says total_episodes={layout.total_episodes}, meta/episodes lists {len(listed)}",
        )

    episodes = []
    spans: list[tuple[np.ndarray, str]] = []
    for position, episode_index in enumerate(
        progress_bar(listed, desc="read LeRobot v3", unit="episode", disable=not progress)
    ):
        where = f"episode {episode_index}"
        length = int(episodes_meta["length"][position])
        if length == 0:
            raise DatasetError("empty", f"{where} has no frames (meta/episodes length 0)")
        start, count = found_lengths.get(episode_index, (0, 0))
        if count != length:
            raise DatasetError(
                "corrupt_file", f"{where}: meta/episodes says {length} frames, data/ holds {count}"
            )
        rows = order[start : start + count]
        if not np.array_equal(columns["frame_index"][rows], np.arange(length)):
            raise DatasetError("corrupt_file", f"{where}: frame_index is not 0..{length - 1}")
        task_ids = np.unique(columns["task_index"][rows])
        if task_ids.size != 1:
            raise DatasetError(
                "schema_mismatch",
                f"{where} has {task_ids.size} task indices; CLARE needs one instruction per episode",
            )
        task_id = int(task_ids[0])
        if task_id not in tasks:
            raise DatasetError("corrupt_file", f"{where}: task_index {task_id} is not in meta/tasks.parquet")
        images = {
            cam: _decode_images(table.column(layout.schema.image_key(cam)), rows, layout, cam, where)
            for cam in layout.schema.camera_names
            if cam not in layout.videos
        }
        spans.append((rows, where))
        state = np.concatenate([columns[key][rows] for key in layout.schema.state_key_names], axis=1)
        episodes.append(
            Episode(
                task=tasks[task_id],
                state=state.astype(np.float32),
                action=columns[ACTION][rows].astype(np.float32),
                images=images,
            )
        )
    if layout.videos:
        _VideoFrames(root, layout, episodes_meta, table).fill(episodes, spans)
    dataset = EpisodeDataset(
        schema=layout.schema, episodes=episodes, fps=layout.fps, ignored=dict(layout.ignored)
    )
    dataset.validate()
    return dataset


def _read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise DatasetError("corrupt_file", f"{what} is missing: not a LeRobot v3 dataset")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except RecursionError:
        raise DatasetError("corrupt_file", f"{what} is nested too deeply") from None
    except ValueError as error:  # UnicodeDecodeError, JSONDecodeError, integers past the digit limit
        raise DatasetError("corrupt_file", f"{what} is not valid JSON: {str(error)[:200]}") from None


def _read_info(root: Path, state_keys: list[str], wanted_cameras: Sequence[str] | None) -> _Layout:
    info = _read_json(root / INFO_PATH, INFO_PATH)
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise DatasetError("corrupt_file", f"{INFO_PATH} has no 'features' object")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise DatasetError(
            "corrupt_file",
            f"{INFO_PATH} has codebase_version {version!r}; only LeRobot v3.x datasets are read",
        )
    fps = info.get("fps")
    if isinstance(fps, float) and fps.is_integer():
        fps = int(fps)
    if not isinstance(fps, int) or isinstance(fps, bool) or not 0 < fps <= MAX_FPS:
        raise DatasetError(
            "corrupt_file", f"{INFO_PATH} has no integer 'fps' in 1..{MAX_FPS} (got {str(fps)[:40]})"
        )
    features: dict[str, Any] = info["features"]
    dims: dict[str, int] = {}
    dtypes: dict[str, str] = {}
    for name in (*state_keys, ACTION):
        spec = features.get(name)
        if not isinstance(spec, dict):
            raise DatasetError(
                "schema_mismatch", f"{INFO_PATH} has no feature {name!r}{_offer(features, name)}"
            )
        dtype = spec.get("dtype")
        if dtype not in _FLOAT_TYPES:
            raise DatasetError(
                "schema_mismatch", f"feature {name!r} has dtype {dtype!r}, expected float32 or float64"
            )
        shape = _shape(spec, name)
        if len(shape) != 1:
            raise DatasetError(
                "schema_mismatch", f"feature {name!r} has shape {shape}, expected one dimension"
            )
        dims[name] = shape[0]
        dtypes[name] = dtype
    all_cameras = {name.removeprefix(IMAGE_PREFIX) for name in features if name.startswith(IMAGE_PREFIX)}
    read = sorted(all_cameras) if wanted_cameras is None else list(wanted_cameras)
    cameras: dict[str, tuple[int, int]] = {}
    videos = set()
    for cam in read:
        name = IMAGE_PREFIX + cam
        spec = features.get(name)
        if not isinstance(spec, dict):
            present = sorted(IMAGE_PREFIX + c for c in all_cameras)
            raise DatasetError(
                "schema_mismatch",
                f"{name}: the policy expects this camera, the dataset has {present}; record it, or use a "
                "policy without it",
            )
        dtype = spec.get("dtype")
        if dtype not in ("image", "video"):
            raise DatasetError(
                "schema_mismatch", f"feature {name!r} has dtype {dtype!r}, expected 'image' or 'video'"
            )
        shape = _shape(spec, name)
        names = spec.get("names") or []
        channel_first = len(names) == 3 and str(names[0]).startswith("channel")
        hwc = (shape[1], shape[2], shape[0]) if channel_first and len(shape) == 3 else shape
        if len(hwc) != 3 or hwc[2] != 3:
            raise DatasetError(
                "schema_mismatch", f"feature {name!r} has shape {shape}, expected (height, width, 3)"
            )
        cameras[cam] = (hwc[0], hwc[1])
        if dtype == "video":
            videos.add(cam)
    video_path = info.get("video_path")
    if videos and not isinstance(video_path, str):
        raise DatasetError("corrupt_file", f"{INFO_PATH} has video features but no 'video_path' template")
    ignored = _ignored(features, [*state_keys, ACTION], set(cameras))
    schema = FeatureSchema(
        state_dim=sum(dims[key] for key in state_keys),
        action_dim=dims[ACTION],
        cameras=cameras,
        state_keys=tuple((key, dims[key]) for key in state_keys),
    )
    return _Layout(
        schema=schema,
        fps=fps,
        dtypes=dtypes,
        total_episodes=_optional_int(info, "total_episodes"),
        total_frames=_optional_int(info, "total_frames"),
        videos=frozenset(videos),
        video_path=video_path if videos else "",
        ignored=ignored,
    )


def _offer(features: dict[str, Any], missing: str) -> str:
    """A hint naming the dataset's state-like features when one the reader needs is missing."""
    if not missing.startswith(OBSERVATION_PREFIX):
        return ""
    vectors = sorted(
        name
        for name, spec in features.items()
        if name.startswith(OBSERVATION_PREFIX) and not name.startswith(IMAGE_PREFIX)
    )
    return f" (its observation vectors: {vectors}); build the state from those keys instead"


def _ignored(features: dict[str, Any], used: list[str], cameras: set[str]) -> dict[str, str]:
    """Every feature of info.json that is neither read nor one of LeRobot's frame indices, with why."""
    state = [key for key in used if key != ACTION]
    ignored = {}
    for name in sorted(features):
        if name in used or name in _INDEX_FEATURES:
            continue
        if name.startswith(IMAGE_PREFIX):
            if name.removeprefix(IMAGE_PREFIX) in cameras:
                continue
            reason = "a camera the policy does not use"
        elif name.startswith(OBSERVATION_PREFIX):
            reason = f"not one of the state keys {state}"
        else:
            reason = "not an observation, action or frame index"
        ignored[name] = reason
    return ignored


def _shape(spec: dict[str, Any], name: str) -> tuple[int, ...]:
    shape = spec.get("shape")
    if not isinstance(shape, list | tuple) or not all(
        isinstance(d, int) and not isinstance(d, bool) and 0 < d <= MAX_DIMENSION for d in shape
    ):
        raise DatasetError(
            "schema_mismatch",
            f"feature {name!r} has an invalid shape {str(shape)[:80]} (sizes are 1..{MAX_DIMENSION})",
        )
    return tuple(shape)


def _optional_int(info: dict[str, Any], key: str) -> int | None:
    value = info.get(key)
    if value is None:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise DatasetError("corrupt_file", f"{INFO_PATH} has an invalid {key!r}: {str(value)[:40]}")
    return value


def _read_parquet(
    path: Path, what: str, columns: list[str] | None = None, dictionaries: list[str] | None = None
) -> pa.Table:
    """The table at ``path``; the columns in ``dictionaries`` stay dictionary-encoded as stored, so a
    value repeated on every row (a dictionary bomb) is held once until :func:`_decoded_binary_bytes`
    has measured what expanding it would cost."""
    if not path.is_file():
        raise DatasetError("corrupt_file", f"{what} is missing")
    try:
        return pq.read_table(path, columns=columns, read_dictionary=dictionaries or None)
    except (pa.ArrowException, OSError) as error:
        raise DatasetError("corrupt_file", f"{what} cannot be read: {error}") from None


def _metadata(path: Path, what: str) -> pq.FileMetaData:
    """A parquet file's footer: its row counts and sizes, read before any of its data."""
    try:
        return pq.read_metadata(path)
    except (pa.ArrowException, OSError) as error:
        raise DatasetError("corrupt_file", f"{what} cannot be read: {error}") from None


def _unpacked_bytes(metadata: pq.FileMetaData) -> int:
    """The file's pages after decompression, as its footer declares them (before dictionary decoding)."""
    return sum(
        metadata.row_group(g).column(c).total_uncompressed_size
        for g in range(metadata.num_row_groups)
        for c in range(metadata.row_group(g).num_columns)
    )


def _decoded_binary_bytes(column: pa.ChunkedArray | pa.Array) -> int:
    """Bytes a binary or string column takes once every row holds its own value: for a dictionary
    column, the lengths of the values its indices name, counted without expanding them."""
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    total = 0
    for chunk in chunks:
        if pa.types.is_dictionary(chunk.type):
            lengths = pc.binary_length(chunk.dictionary).fill_null(0)
            total += int(pc.sum(lengths.take(chunk.indices.fill_null(0))).as_py() or 0)
        else:
            total += int(pc.sum(pc.binary_length(chunk).fill_null(0)).as_py() or 0)
    return total


def _read_tasks(root: Path) -> dict[int, str]:
    path = root / TASKS_PATH
    if path.is_file() and _metadata(path, TASKS_PATH).num_rows > MAX_TASKS:
        raise DatasetError("too_large", f"{TASKS_PATH} declares more than {MAX_TASKS} tasks")
    names = pq.read_schema(path).names if path.is_file() else []
    text_column = next((c for c in ("task", "__index_level_0__") if c in names), None)
    if text_column is None or "task_index" not in names:
        _read_parquet(path, TASKS_PATH)  # missing or unreadable: say so
        raise DatasetError("corrupt_file", f"{TASKS_PATH} needs a 'task' index and a 'task_index' column")
    table = _read_parquet(path, TASKS_PATH, ["task_index", text_column], [text_column])
    text = table.column(text_column)
    if pa.types.is_dictionary(text.type) and not (
        pa.types.is_string(text.type.value_type) or pa.types.is_large_string(text.type.value_type)
    ):
        raise DatasetError("corrupt_file", f"{TASKS_PATH} holds non-text tasks")
    if (pa.types.is_string(text.type) or pa.types.is_dictionary(text.type)) and (
        _decoded_binary_bytes(text) > MAX_TASK_TEXT_BYTES
    ):
        raise DatasetError(
            "too_large", f"{TASKS_PATH} holds more than {MAX_TASK_TEXT_BYTES} bytes of task text"
        )
    indices = table.column("task_index").to_pylist()
    texts = text.to_pylist()
    if not all(isinstance(i, int) for i in indices) or not all(isinstance(t, str) for t in texts):
        raise DatasetError("corrupt_file", f"{TASKS_PATH} holds non-integer indices or non-text tasks")
    return dict(zip(indices, texts, strict=True))


def _read_episodes_meta(root: Path, video_cameras: list[str], max_bytes: int) -> dict[str, list[Any]]:
    """Episode indices and lengths from meta/episodes, checked against their frame spans if given,
    and for each video camera where its frames are (``videos/<key>/...`` columns). Only those columns
    are read, once the files' footers say that they fit ``max_bytes``."""
    paths = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not paths:
        raise DatasetError("corrupt_file", "meta/episodes/ has no parquet files")
    listed: dict[str, list[Any]] = {"episode_index": [], "length": []}
    video_columns = [
        f"videos/{IMAGE_PREFIX}{cam}/{part}"
        for cam in video_cameras
        for part in ("chunk_index", "file_index", "from_timestamp")
    ]
    listed.update({column: [] for column in video_columns})
    span = ("dataset_from_index", "dataset_to_index")
    declared = 0
    for path in paths:
        what = str(path.relative_to(root))
        # What the file declares is checked before it is read: its episode count and unpacked size.
        metadata = _metadata(path, what)
        declared += metadata.num_rows
        limit = min(MAX_EPISODES_META_BYTES, max_bytes)
        wanted = [*video_columns, "episode_index", "length", *span]
        present = [name for name in metadata.schema.to_arrow_schema().names if name in wanted]
        if declared > MAX_EPISODES or _unpacked_bytes(metadata) > limit or declared * 8 * len(wanted) > limit:
            raise DatasetError(
                "too_large",
                f"meta/episodes declares more than {MAX_EPISODES} episodes or {limit} bytes",
            )
        table = _read_parquet(path, what, present)
        for column in video_columns:
            if column not in table.column_names:
                raise DatasetError("corrupt_file", f"{what} has no {column!r} column for its video")
            values = table.column(column).to_pylist()
            number = float if column.endswith("timestamp") else int
            if not all(isinstance(v, number) and not isinstance(v, bool) and v >= 0 for v in values):
                kind = "non-negative numbers" if number is float else "non-negative integers"
                raise DatasetError("corrupt_file", f"{what}: {column!r} must hold {kind}")
            listed[column].extend(values)
        values = {}
        for column in ("episode_index", "length", *span):
            if column not in table.column_names:
                if column in span:
                    continue
                raise DatasetError("corrupt_file", f"{what} has no {column!r} column")
            values[column] = table.column(column).to_pylist()
            if not all(isinstance(v, int) and v >= 0 for v in values[column]):
                raise DatasetError("corrupt_file", f"{what}: {column!r} must hold non-negative integers")
        if all(column in values for column in span):
            for episode, length, low, high in zip(
                values["episode_index"], values["length"], *(values[c] for c in span), strict=True
            ):
                if high - low != length:
                    raise DatasetError(
                        "corrupt_file",
                        f"episode {episode}: meta/episodes spans frames {low}..{high} "
                        f"but gives length {length}",
                    )
        for column in ("episode_index", "length"):
            listed[column].extend(values[column])
    return listed


def _check_episode_lengths(episodes_meta: dict[str, list[Any]]) -> None:
    """The per-episode frame limit, from meta/episodes' lengths: before any frame is read."""
    for episode, length in zip(episodes_meta["episode_index"], episodes_meta["length"], strict=True):
        if length > MAX_EPISODE_FRAMES:
            raise DatasetError(
                "too_large", f"episode {episode} has {length} frames (limit {MAX_EPISODE_FRAMES})"
            )


def _decoded_frame_bytes(layout: _Layout) -> int:
    """What one frame costs once read: its vectors as stored, its images decoded, its indices."""
    schema = layout.schema
    dims = dict((*schema.state_keys, (ACTION, schema.action_dim)))
    vectors = sum(dims[name] * _FLOAT_TYPES[layout.dtypes[name]].byte_width for name in layout.vector_keys)
    return vectors + sum(h * w * 3 for h, w in schema.cameras.values()) + 4 * _INDEX_BYTES


def _read_data(root: Path, layout: _Layout, max_bytes: int) -> pa.Table:
    paths = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not paths:
        raise DatasetError("corrupt_file", "data/ has no parquet files")
    resolved_root = root.resolve()
    images = [layout.schema.image_key(c) for c in layout.schema.camera_names if c not in layout.videos]
    names = [*layout.vector_keys, *images, "episode_index", "frame_index", "task_index"]
    if layout.videos:
        names.append("timestamp")
    # Every file's footer first: what the frames declare decides before a byte of data is decoded.
    footers = []
    unpacked = rows = 0
    for path in paths:
        what = str(path.relative_to(root))
        if not path.resolve().is_relative_to(resolved_root):
            raise DatasetError("unsafe_archive", f"{what} links outside the dataset directory")
        metadata = _metadata(path, what)
        unpacked += _unpacked_bytes(metadata)
        if unpacked > max_bytes:
            raise DatasetError("too_large", f"data/ unpacks to more than {max_bytes} bytes")
        rows += metadata.num_rows
        present = set(metadata.schema.to_arrow_schema().names)
        missing = [name for name in names if name not in present]
        if missing:
            raise DatasetError("schema_mismatch", f"{what} has no column {missing[0]!r}")
        footers.append((path, what))
    frame_bytes = _decoded_frame_bytes(layout)
    if rows * frame_bytes > max_bytes:
        raise DatasetError(
            "too_large",
            f"data/ declares {rows} frames of {frame_bytes} bytes each, more than the {max_bytes}-byte limit",
        )
    if layout.total_frames is not None and layout.total_frames != rows:
        raise DatasetError(
            "corrupt_file", f"info.json says total_frames={layout.total_frames}, data/ holds {rows}"
        )
    encoded = [f"{key}.bytes" for key in images]
    tables = [_read_parquet(path, what, columns=names, dictionaries=encoded) for path, what in footers]
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowInvalid as error:
        raise DatasetError("schema_mismatch", f"data files disagree on their columns: {error}") from None
    image_bytes = 0
    for key in images:
        column = table.column(key)
        if pa.types.is_struct(column.type) and column.type.get_field_index("bytes") >= 0:
            image_bytes += sum(_decoded_binary_bytes(chunk.field("bytes")) for chunk in column.chunks)
    if image_bytes > max_bytes:
        raise DatasetError(
            "too_large",
            f"data/ holds more than {max_bytes} bytes of encoded images (as every frame reads them)",
        )
    return table


def _frame_columns(table: pa.Table, layout: _Layout) -> dict[str, np.ndarray]:
    columns = {name: _integer_column(table, name) for name in ("episode_index", "frame_index", "task_index")}
    dims = dict((*layout.schema.state_keys, (ACTION, layout.schema.action_dim)))
    for name in layout.vector_keys:
        columns[name] = _vector_column(table, name, dims[name], layout.dtypes[name])
    return columns


def _integer_column(table: pa.Table, name: str) -> np.ndarray:
    column = table.column(name)
    if not pa.types.is_integer(column.type) or column.null_count:
        raise DatasetError(
            "schema_mismatch", f"column {name!r} must hold integers without nulls, got {column.type}"
        )
    return column.to_numpy().astype(np.int64)


def _vector_column(table: pa.Table, name: str, dim: int, dtype: str) -> np.ndarray:
    column = table.column(name).combine_chunks()
    kind = column.type
    if not (pa.types.is_fixed_size_list(kind) or pa.types.is_list(kind) or pa.types.is_large_list(kind)):
        raise DatasetError("schema_mismatch", f"column {name!r} has type {kind}, expected a list of {dtype}")
    if kind.value_type != _FLOAT_TYPES[dtype]:
        raise DatasetError(
            "schema_mismatch",
            f"column {name!r} holds {kind.value_type}, but info.json declares dtype {dtype}",
        )
    if column.null_count:
        raise DatasetError("schema_mismatch", f"column {name!r} has missing rows")
    lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    bad = np.flatnonzero(lengths != dim)
    if bad.size:
        raise DatasetError(
            "schema_mismatch",
            f"column {name!r} row {int(bad[0])} has shape ({int(lengths[bad[0]])},), "
            f"info.json declares ({dim},)",
        )
    values = column.flatten()
    if values.null_count:
        raise DatasetError("schema_mismatch", f"column {name!r} has missing values")
    return values.to_numpy(zero_copy_only=False).reshape(len(column), dim)


def _decode_images(
    column: pa.ChunkedArray, rows: np.ndarray, layout: _Layout, cam: str, where: str
) -> np.ndarray:
    name = layout.schema.image_key(cam)
    if not pa.types.is_struct(column.type) or column.type.get_field_index("bytes") < 0:
        raise DatasetError(
            "schema_mismatch", f"column {name!r} has type {column.type}, expected an image struct"
        )
    height, width = layout.schema.cameras[cam]
    encoded = column.take(pa.array(rows)).combine_chunks().field("bytes").to_pylist()
    frames = np.empty((len(rows), height, width, 3), dtype=np.uint8)
    for i, data in enumerate(encoded):
        if data is None:
            raise DatasetError("corrupt_file", f"{where}: {name} frame {i} has no embedded image bytes")
        try:
            image = Image.open(BytesIO(data))
        except (OSError, Image.DecompressionBombError, ValueError) as error:  # ValueError: metadata bombs
            raise DatasetError(
                "corrupt_file", f"{where}: {name} frame {i} is not a readable image: {error}"
            ) from None
        with image:
            if image.format not in _IMAGE_FORMATS:
                raise DatasetError(
                    "corrupt_file", f"{where}: {name} frame {i} is {image.format}, not PNG or JPEG"
                )
            if image.size != (width, height):
                raise DatasetError(
                    "schema_mismatch",
                    f"{where}: {name} frame {i} is {image.size[1]}x{image.size[0]}, "
                    f"info.json declares {height}x{width}",
                )
            try:
                frames[i] = np.asarray(image.convert("RGB"))
            except (OSError, ValueError) as error:
                raise DatasetError(
                    "corrupt_file", f"{where}: {name} frame {i} cannot be decoded: {error}"
                ) from None
    return frames


class _VideoFrames:
    """The video cameras' frames: each video file is decoded once, for all the episodes it holds."""

    def __init__(
        self, root: Path, layout: _Layout, episodes_meta: dict[str, list[Any]], table: pa.Table
    ) -> None:
        self.root = root
        self.layout = layout
        self.meta = episodes_meta
        self.timestamps = table.column("timestamp").to_numpy().astype(np.float64)
        self.tolerance_s = 0.25 / layout.fps

    def fill(self, episodes: list[Episode], spans: list[tuple[np.ndarray, str]]) -> None:
        """Set ``images[cam]`` of every episode (in meta/episodes order, rows ``spans``) for each video."""
        from clare.data.video import decode_at

        for cam in sorted(self.layout.videos):
            key = IMAGE_PREFIX + cam
            files: dict[tuple[int, int], list[int]] = {}
            for position in range(len(episodes)):
                location = (
                    int(self.meta[f"videos/{key}/chunk_index"][position]),
                    int(self.meta[f"videos/{key}/file_index"][position]),
                )
                files.setdefault(location, []).append(position)
            for (chunk, file), positions in files.items():
                relative = self._video_file(key, chunk, file)
                path = self.root / relative
                where = spans[positions[0]][1]
                if not path.is_file():
                    raise DatasetError("corrupt_file", f"{where}: {relative} is missing")
                if not path.resolve().is_relative_to(self.root.resolve()):
                    raise DatasetError("unsafe_archive", f"{relative} links outside the dataset directory")
                times = [
                    float(self.meta[f"videos/{key}/from_timestamp"][p]) + self.timestamps[spans[p][0]]
                    for p in positions
                ]
                frames = decode_at(
                    path, np.concatenate(times), self.layout.schema.cameras[cam], self.tolerance_s, relative
                )
                offset = 0
                for position, wanted in zip(positions, times, strict=True):
                    episodes[position].images[cam] = frames[offset : offset + len(wanted)]
                    offset += len(wanted)

    def _video_file(self, key: str, chunk: int, file: int) -> str:
        try:
            return self.layout.video_path.format(video_key=key, chunk_index=chunk, file_index=file)
        except (KeyError, IndexError, ValueError) as error:
            raise DatasetError(
                "corrupt_file", f"{INFO_PATH}'s video_path cannot be filled in: {error}"
            ) from None
