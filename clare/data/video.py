"""Camera streams stored as video files (LeRobot's ``dtype: "video"``), decoded with PyAV.

LeRobot v3 packs the frames of many episodes into one mp4 per camera and file index (AV1 by default,
H.264 and HEVC are common too); an episode's frame ``i`` is the video frame shown at
``from_timestamp + timestamp[i]`` seconds. A file is decoded once, front to back, and every wanted
timestamp takes the decoded frame nearest to it, which must lie within ``tolerance_s``: a video with
fewer frames, or frames at other times, than the data promises is an error that names the file, never
a silently shifted episode. Only frames within the tolerance of a wanted time are kept, at most
twice as many as are wanted (plus a few), so a video holding more frames than the data names costs no
memory beyond what the data declares. Decoding happens when a dataset is read; the arrays it gives are
what training samples from, so no epoch decodes again.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clare.data.errors import DatasetError


def decode_at(
    path: Path, timestamps: np.ndarray, size: tuple[int, int], tolerance_s: float, what: str
) -> np.ndarray:
    """The RGB frames of the video at ``path`` shown at ``timestamps`` (seconds), as (N, H, W, 3) uint8.

    ``size`` is the (height, width) the dataset declares; ``what`` names the file in errors.
    """
    import av  # the FFmpeg bindings load only for datasets that have videos

    times, frames = [], []
    height, width = size
    wanted_sorted = np.sort(np.asarray(timestamps, dtype=np.float64))
    most = 2 * len(wanted_sorted) + 16
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError("corrupt_file", f"{what} has no video stream")
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                if frame.time is None:
                    raise DatasetError("corrupt_file", f"{what} has a frame without a timestamp")
                if (frame.height, frame.width) != (height, width):
                    raise DatasetError(
                        "schema_mismatch",
                        f"{what} holds {frame.height}x{frame.width} frames, info.json declares "
                        f"{height}x{width}",
                    )
                if not _near(wanted_sorted, float(frame.time), tolerance_s):
                    continue
                if len(frames) >= most:
                    raise DatasetError(
                        "corrupt_file",
                        f"{what} holds more than {most} frames at the {len(wanted_sorted)} times named",
                    )
                times.append(float(frame.time))
                frames.append(frame.to_ndarray(format="rgb24"))
    except av.FFmpegError as error:  # its str() names the file by its full path: say only what failed
        reason = getattr(error, "strerror", None) or type(error).__name__
        raise DatasetError("corrupt_file", f"{what} cannot be decoded: {reason}") from None
    if not frames:
        raise DatasetError("corrupt_file", f"{what} holds no video frames at the times the data names")
    shown = np.asarray(times)
    order = np.argsort(shown, kind="stable")
    shown = shown[order]
    wanted = np.asarray(timestamps, dtype=np.float64)
    right = np.clip(np.searchsorted(shown, wanted), 1, len(shown) - 1) if len(shown) > 1 else None
    if right is None:
        nearest = np.zeros(len(wanted), dtype=np.int64)
    else:
        left = right - 1
        nearest = np.where(np.abs(shown[left] - wanted) <= np.abs(shown[right] - wanted), left, right)
    missed = np.flatnonzero(np.abs(shown[nearest] - wanted) > tolerance_s)
    if missed.size:
        t = float(wanted[missed[0]])
        raise DatasetError(
            "corrupt_file",
            f"{what} has no frame at {t:.4f} s (nearest at {float(shown[nearest[missed[0]]]):.4f} s, "
            f"{missed.size} wanted frame(s) missing; it spans {shown[0]:.4f}..{shown[-1]:.4f} s)",
        )
    out = np.empty((len(wanted), height, width, 3), dtype=np.uint8)
    for i, index in enumerate(order[nearest]):
        out[i] = frames[int(index)]
    return out


def _near(wanted_sorted: np.ndarray, time_s: float, tolerance_s: float) -> bool:
    """True when some wanted time lies within ``tolerance_s`` of ``time_s``."""
    if not len(wanted_sorted):
        return False
    index = int(np.searchsorted(wanted_sorted, time_s))
    neighbours = wanted_sorted[max(index - 1, 0) : index + 1]
    return bool(np.any(np.abs(neighbours - time_s) <= tolerance_s))
