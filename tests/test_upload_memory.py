"""An upload of at most the upload limit grows the memory of the process that takes it, and of the
reader it starts, by at most twice that limit plus 512 MiB, whatever it decodes to.

Each bomb is built here and uploaded by a fresh API in a subprocess (a small upload limit, so the
bound is tight and the test quick), which reports its own peak RSS growth over the upload (VmHWM,
reset beforehand) and the peak RSS of the dataset reader it started (that process's own VmHWM). A
valid dataset near the limit is accepted within the same bound. Without the bounds, the parquet bombs
decode to gigabytes and the HDF5 file reads its declared fill values. Uploads at the same time
wait for one of two readers per API process.
"""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import tarfile
import textwrap
import zlib
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.test_service_support import CAMERA_SCHEMA, STATE_SCHEMA, episodes, lerobot_archive

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 4 << 20
BOUND = 2 * LIMIT + (512 << 20)
RESULTS = ROOT / "docs" / "results" / "upload_memory.json"

# The upload path in a process of its own: a warm-up upload loads everything an upload needs, then
# the peak is reset and the bomb uploaded.
UPLOAD = textwrap.dedent(
    """
    import json, logging, sys
    from pathlib import Path
    from service.core.config import get_settings
    from tests.test_service_support import CAMERA_SCHEMA, STATE_SCHEMA, episodes, hdf5_file

    def status(key):
        for line in open("/proc/self/status"):
            if line.startswith(key):
                return int(line.split()[1]) * 1024

    from tests.test_service_support import make_api
    settings = get_settings()
    settings.ensure_dirs()
    api = next(make_api(settings))
    schema = CAMERA_SCHEMA if sys.argv[2] == "camera" else STATE_SCHEMA
    assert api.create_policy("arm", schema)
    warm = hdf5_file(episodes(schema), Path(sys.argv[3]))
    assert api.upload("arm", warm).status_code == 201
    peaks = []

    class Peaks(logging.Handler):
        def emit(self, record):
            if hasattr(record, "peak_rss"):
                peaks.append(record.peak_rss)

    reader_log = logging.getLogger("clare.data.isolated")
    reader_log.addHandler(Peaks())
    reader_log.setLevel(logging.INFO)
    with open("/proc/self/clear_refs", "w") as refs:
        refs.write("5")
    before = status("VmRSS")
    response = api.upload("arm", Path(sys.argv[1]))
    grown = status("VmHWM") - before
    reader = peaks[-1] if peaks else 0  # the reader process's own peak (VmHWM), 0 when none ran
    body = response.json()
    code = body.get("error", {}).get("code") if response.status_code >= 400 else None
    print(json.dumps({"status": response.status_code, "code": code, "grown": grown, "reader": reader}))
    """
)


def _measure(path: Path, schema: str, tmp_path: Path) -> dict[str, int | str | None]:
    assert path.stat().st_size < LIMIT - (64 << 10), path.stat().st_size
    env = {name: value for name, value in os.environ.items() if not name.startswith("CLARE_")}
    env.update(
        CLARE_DATA_DIR=str(tmp_path / "clare"),
        CLARE_MAX_UPLOAD_BYTES=str(LIMIT),
        PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "client"), env.get("PYTHONPATH", "")]),
        OMP_NUM_THREADS="1",
    )
    warm = tmp_path / "warm"
    warm.mkdir()
    done = subprocess.run(
        [sys.executable, "-c", UPLOAD, str(path), schema, str(warm)],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def _repack(root: Path, archive: Path) -> Path:
    archive.unlink(missing_ok=True)
    with tarfile.open(archive, "w:gz" if archive.name.endswith(".gz") else "w") as out:
        out.add(root, arcname="lerobot")
    return archive


def _replace_frames(root: Path, lengths: list[int], image: bytes | None) -> None:
    """Make the dataset at ``root`` hold episodes of ``lengths`` all-zero frames (every image the
    same ``image`` bytes), written with parquet's dictionary encoding, so the file stays small."""
    rows = sum(lengths)
    episode = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.concatenate([np.arange(n) for n in lengths])
    zeros = pa.array(np.zeros(rows * 4, np.float32))
    columns = {
        "observation.state": pa.FixedSizeListArray.from_arrays(zeros, 4),
        "action": pa.FixedSizeListArray.from_arrays(zeros.slice(0, rows * 2), 2),
        "timestamp": pa.array(np.zeros(rows, np.float32)),  # read for videos only
        "frame_index": pa.array(frame),
        "episode_index": pa.array(episode),
        "index": pa.array(np.zeros(rows, np.int64)),  # not read
        "task_index": pa.array(np.zeros(rows, np.int64)),
    }
    if image is not None:
        png = pa.DictionaryArray.from_arrays(pa.array(np.zeros(rows, np.int32)), pa.array([image]))
        paths = pa.nulls(rows, pa.string())
        columns["observation.images.front"] = pa.StructArray.from_arrays(
            [png, paths], names=["bytes", "path"]
        )
    data = next((root / "data").rglob("*.parquet"))
    pq.write_table(
        pa.table(columns),
        data,
        use_dictionary=[name for name in columns if name != "frame_index"]
        + ["observation.images.front.bytes"],
        column_encoding={"frame_index": "DELTA_BINARY_PACKED"},
        dictionary_pagesize_limit=64 << 20,
        row_group_size=1 << 22,
        compression="zstd",
        store_schema=False,  # read back as plain binary: every row its own copy of the image
    )
    meta = next((root / "meta" / "episodes").rglob("*.parquet"))
    ends = np.cumsum(lengths)
    pq.write_table(
        pa.table(
            {
                "episode_index": pa.array(np.arange(len(lengths))),
                "length": pa.array(np.asarray(lengths, np.int64)),
                "dataset_from_index": pa.array(ends - lengths),
                "dataset_to_index": pa.array(ends),
            }
        ),
        meta,
    )
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info.update(total_frames=rows, total_episodes=len(lengths))
    info_path.write_text(json.dumps(info))


def _zero_frames_bomb(tmp: Path) -> Path:
    """The issue's bomb: a tar.gz of a few KiB whose parquet holds 6M all-zero frames in episodes
    within the frame limit, declaring little once decompressed (dictionary and run-length pages)."""
    archive = lerobot_archive(episodes(STATE_SCHEMA), tmp)
    _replace_frames(tmp / "lerobot", [100_000] * 60, None)
    return _repack(tmp / "lerobot", archive)


def _png_with_padding(padding: int) -> bytes:
    """A valid 8x8 PNG carrying ``padding`` random bytes in a private ancillary chunk."""
    buffer = io.BytesIO()
    from PIL import Image

    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(buffer, format="PNG")
    png = buffer.getvalue()
    payload = np.random.default_rng(0).integers(0, 256, padding, dtype=np.uint8).tobytes()
    chunk = struct.pack(">I", len(payload)) + b"prVt" + payload
    chunk += struct.pack(">I", zlib.crc32(b"prVt" + payload))
    return png[:33] + chunk + png[33:]  # after the signature and IHDR


def _image_dictionary_bomb(tmp: Path) -> Path:
    """One 1 MiB image, stored once in a dictionary page and named by 1,600 frames: 1.6 GB of image
    bytes once every row holds its own, while the decoded frames take 300 KiB."""
    archive = lerobot_archive(episodes(CAMERA_SCHEMA), tmp, suffix=".tar")
    _replace_frames(tmp / "lerobot", [800, 800], _png_with_padding(1 << 20))
    return _repack(tmp / "lerobot", archive)


def _hdf5_fill_value_bomb(tmp: Path) -> Path:
    """3 MiB of HDF5 (random padding outside data/) whose 250 demos of 100,000 never-written frames
    declare 600 MB of fill values: within 200x the file's size and within the frame limit."""
    path = tmp / "fill.hdf5"
    with h5py.File(path, "w") as file:
        file["padding"] = np.random.default_rng(0).integers(0, 256, 3 << 20, dtype=np.uint8)
        for index in range(250):
            demo = file.create_group(f"data/demo_{index}")
            demo.attrs["language_instruction"] = "push"
            demo.create_dataset("actions", shape=(100_000, 2), dtype="f4", chunks=(50_000, 2))
            demo.create_dataset("obs/state", shape=(100_000, 4), dtype="f4", chunks=(50_000, 4))
    return path


def _archive_bomb(tmp: Path) -> Path:
    """A tar.gz of 9,000 empty members and one of 1 GiB of zeros (about 1 MiB packed)."""
    path = tmp / "bomb.tar.gz"
    with tarfile.open(path, "w:gz", compresslevel=9) as out:
        for index in range(9_000):
            out.addfile(tarfile.TarInfo(f"lerobot/empty/{index}"), io.BytesIO(b""))
        info = tarfile.TarInfo("lerobot/zeros.bin")
        info.size = 1 << 30

        class Zeros:
            left = info.size

            def read(self, size: int = -1) -> bytes:
                n = self.left if size < 0 else min(size, self.left)
                self.left -= n
                return bytes(n)

        out.addfile(info, Zeros())  # type: ignore[arg-type]
    return path


def _valid_near_the_limit(tmp: Path) -> Path:
    """A real dataset of 10,000 camera frames (random images), decoding to about 3 MB."""
    return lerobot_archive(episodes(CAMERA_SCHEMA, count=10, length=1000), tmp)


# name: (build, schema, expected status, expected error code)
UPLOADS = {
    "parquet-zero-frames": (_zero_frames_bomb, "state", 413, "too_large"),
    "parquet-image-dictionary": (_image_dictionary_bomb, "camera", 413, "too_large"),
    "hdf5-fill-values": (_hdf5_fill_value_bomb, "state", 413, "too_large"),
    "archive-gzip-bomb": (_archive_bomb, "state", 413, "too_large"),
    "valid-near-the-limit": (_valid_near_the_limit, "camera", 201, None),
}


def measure(name: str, tmp_path: Path) -> dict[str, int | str | None]:
    """Build the upload ``name`` under ``tmp_path`` and measure it (also what the results record)."""
    build = UPLOADS[name][0]
    directory = tmp_path / "upload"
    directory.mkdir()
    path = build(directory)
    return {"upload_bytes": path.stat().st_size, **_measure(path, UPLOADS[name][1], tmp_path)}


@pytest.mark.parametrize("name", sorted(UPLOADS))
def test_an_upload_grows_memory_by_at_most_twice_the_upload_limit(name: str, tmp_path: Path) -> None:
    _, _, status, code = UPLOADS[name]
    measured = measure(name, tmp_path)
    assert (measured["status"], measured["code"]) == (status, code), measured
    assert int(measured["reader"] or 0) > 0, "the upload was not read in a reader process"  # type: ignore[arg-type]
    assert int(measured["grown"]) + int(measured["reader"]) <= BOUND, measured  # type: ignore[arg-type]


def test_at_most_two_readers_run_at_once_per_api_process(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each reader may take twice the upload limit: five uploads at once take four times it, not ten."""
    import threading
    import time

    from service.api import uploads
    from service.core.config import Settings

    running, most, lock = [0], [0], threading.Lock()

    def reader(*_args: object, **_kwargs: object) -> None:
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.3)
        with lock:
            running[0] -= 1

    monkeypatch.setattr(uploads, "summarize_isolated", reader)
    settings = Settings(data_dir=tmp_path)
    schema = STATE_SCHEMA
    threads = [
        threading.Thread(target=uploads.read_dataset, args=(tmp_path / "x.hdf5", schema, settings, tmp_path))
        for _ in range(5)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert most[0] == uploads.MAX_READERS == 2
