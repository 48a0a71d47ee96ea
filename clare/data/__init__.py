"""Demonstration datasets: the in-memory episode form, file layouts (LeRobot v3, HDF5), validation.

The names below load on first use (PEP 562), as ``clare.continual``'s do: a module that needs only
the error or the schema (the service's error handlers and request checks) does not import the readers'
format libraries (h5py, pyarrow, PIL) with them."""

from __future__ import annotations

from typing import TYPE_CHECKING

from clare.lazy import lazy_exports

if TYPE_CHECKING:
    from clare.data.episodes import Episode, EpisodeDataset
    from clare.data.errors import DatasetError
    from clare.data.loading import load_dataset
    from clare.data.schema import FeatureSchema, FeatureSpec

_EXPORTS = {
    "DatasetError": "errors",
    "Episode": "episodes",
    "EpisodeDataset": "episodes",
    "FeatureSchema": "schema",
    "FeatureSpec": "schema",
    "load_dataset": "loading",
}

__all__ = ["DatasetError", "Episode", "EpisodeDataset", "FeatureSchema", "FeatureSpec", "load_dataset"]


__getattr__ = lazy_exports(__name__, _EXPORTS)
