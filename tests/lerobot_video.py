"""LeRobot v3 datasets with video cameras, written for tests with PyAV independently of the reader.

``video_dataset`` writes a dataset with ``write_lerobot`` (cameras as images), then rewrites each camera
the way LeRobot's writer stores ``dtype: "video"``: all episodes of a camera concatenated into
``videos/<key>/chunk-000/file-000.mp4``, each episode's start in ``meta/episodes``
(``videos/<key>/from_timestamp``), the image column dropped from the data parquet. ``order`` places the
episodes in the file in another order than their indices and ``fps_factor`` writes the video at a
multiple of the dataset's fps with distinct frames in between, so a reader that ignores timestamps
picks the wrong frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from clare.data import Episode, EpisodeDataset, FeatureSchema
from clare.data.lerobot import write_lerobot

VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CODECS = {"av1": "libsvtav1", "h264": "libx264", "hevc": "libx265"}
_OPTIONS = {
    "libsvtav1": {"preset": "12", "crf": "20"},
    "libx264": {"preset": "ultrafast", "crf": "10"},
    "libx265": {"preset": "ultrafast", "crf": "10", "x265-params": "log-level=error"},
}


def smooth_frames(n: int, height: int, width: int, phase: float) -> np.ndarray:
    """Frames a lossy codec keeps close (smooth colour waves), each clearly unlike its neighbours."""
    y, x = np.mgrid[0:height, 0:width]
    frames = [
        np.stack(
            [
                128 + 100 * np.sin(2 * np.pi * (x / width + 0.07 * t + 0.3 * c + phase) + 3 * y / height)
                for c in range(3)
            ],
            axis=-1,
        )
        for t in range(n)
    ]
    return np.stack(frames).clip(0, 255).astype(np.uint8)


def camera_dataset(
    lengths: tuple[int, ...], cameras: dict[str, tuple[int, int]], *, state_dim: int = 3, fps: int = 10
) -> EpisodeDataset:
    rng = np.random.default_rng(0)
    schema = FeatureSchema(state_dim=state_dim, action_dim=2, cameras=cameras)
    episodes = [
        Episode(
            task=f"task {i % 2}",
            state=rng.normal(size=(n, state_dim)).astype(np.float32),
            action=rng.normal(size=(n, 2)).astype(np.float32),
            images={
                cam: smooth_frames(n, h, w, phase=0.5 * i + 0.2 * k)
                for k, (cam, (h, w)) in enumerate(cameras.items())
            },
        )
        for i, n in enumerate(lengths)
    ]
    return EpisodeDataset(schema, episodes, fps)


def video_dataset(
    dataset: EpisodeDataset,
    root: Path,
    *,
    codec: str = "av1",
    order: list[int] | None = None,
    fps_factor: int = 1,
) -> Path:
    """Write ``dataset`` at ``root`` as LeRobot v3 with every camera stored as video (see the module)."""
    write_lerobot(dataset, root)
    order = list(range(len(dataset.episodes))) if order is None else order
    info = json.loads((root / "meta/info.json").read_text())
    episodes_path = root / "meta/episodes/chunk-000/file-000.parquet"
    episodes_meta = pq.read_table(episodes_path)
    data_path = root / "data/chunk-000/file-000.parquet"
    data = pq.read_table(data_path)
    rate = dataset.fps * fps_factor
    for cam in dataset.schema.camera_names:
        key = dataset.schema.image_key(cam)
        height, width = dataset.schema.cameras[cam]
        starts = _encode(
            root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
            [dataset.episodes[i].images[cam] for i in order],
            CODECS[codec],
            rate,
            fps_factor,
        )
        from_ts = np.zeros(len(order))
        to_ts = np.zeros(len(order))
        for slot, index in enumerate(order):
            from_ts[index] = starts[slot] / rate
            to_ts[index] = (starts[slot] + dataset.episodes[index].length * fps_factor) / rate
        for part, values in (
            ("chunk_index", pa.array(np.zeros(len(order), dtype=np.int64))),
            ("file_index", pa.array(np.zeros(len(order), dtype=np.int64))),
            ("from_timestamp", pa.array(from_ts)),
            ("to_timestamp", pa.array(to_ts)),
        ):
            episodes_meta = episodes_meta.append_column(f"videos/{key}/{part}", values)
        data = data.drop_columns([key])
        info["features"][key] = {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": height,
                "video.width": width,
                "video.codec": codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": rate,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    info["video_path"] = VIDEO_PATH
    pq.write_table(episodes_meta, episodes_path)
    pq.write_table(data, data_path)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root


def _encode(path: Path, episodes: list[np.ndarray], codec: str, rate: int, fps_factor: int) -> list[int]:
    """Encode the episodes' frames one after another; returns each episode's first frame number.

    With ``fps_factor`` > 1 every frame is followed by ``fps_factor - 1`` inverted ones, which a reader
    must skip by timestamp."""
    path.parent.mkdir(parents=True, exist_ok=True)
    starts, number = [], 0
    height, width = episodes[0].shape[1:3]
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=rate, options=_OPTIONS[codec])
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for frames in episodes:
            starts.append(number)
            for image in frames:
                for shown in [image] + [255 - image] * (fps_factor - 1):
                    frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(shown), format="rgb24")
                    frame.pts = number
                    number += 1
                    for packet in stream.encode(frame):
                        container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return starts
