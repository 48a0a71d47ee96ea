"""Reading a dataset in a memory-capped child process: the summary of what load_dataset reads, and a
file that needs more memory than the cap refused as too_large instead of growing the caller."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from clare.data import DatasetError, FeatureSchema, load_dataset
from clare.data.archive import ArchiveLimits
from clare.data.isolated import summarize_isolated
from tests.test_service_support import CAMERA_SCHEMA, episodes, lerobot_archive


def test_the_summary_is_what_load_dataset_reads(tmp_path: Path) -> None:
    path = lerobot_archive(episodes(CAMERA_SCHEMA, count=3, length=7), tmp_path)
    summary = summarize_isolated(
        path, CAMERA_SCHEMA, limits=ArchiveLimits(), memory_bytes=256 << 20, timeout_s=120, workdir=tmp_path
    )
    dataset = load_dataset(path, schema=CAMERA_SCHEMA, workdir=tmp_path)
    assert summary.tasks == dataset.tasks and summary.fps == dataset.fps
    assert (
        (summary.num_episodes, summary.num_frames) == (3, 21) == (len(dataset.episodes), dataset.num_frames)
    )
    assert summary.ignored == dataset.ignored


def test_a_file_that_needs_more_than_the_cap_is_too_large(tmp_path: Path) -> None:
    """96 MB of compressed zeros, allowed by the limits given, read under a 32 MiB cap."""
    path = tmp_path / "zeros.hdf5"
    with h5py.File(path, "w") as file:
        for index in range(40):
            demo = file.create_group(f"data/demo_{index}")
            demo.attrs["language_instruction"] = "push"
            demo.create_dataset("actions", data=np.zeros((100_000, 2), np.float32), compression="gzip")
            demo.create_dataset("obs/state", data=np.zeros((100_000, 4), np.float32), compression="gzip")
    assert path.stat().st_size < 1 << 20
    limits = ArchiveLimits(max_total_bytes=1 << 30, max_ratio=1e9)
    schema = FeatureSchema(state_dim=4, action_dim=2)
    with pytest.raises(DatasetError) as caught:
        summarize_isolated(
            path, schema, limits=limits, memory_bytes=32 << 20, timeout_s=120, workdir=tmp_path
        )
    assert caught.value.code == "too_large", caught.value
    assert "memory" in caught.value.message and str(tmp_path) not in caught.value.message
