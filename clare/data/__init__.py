"""Demonstration datasets: the in-memory episode form, file layouts (LeRobot v3, HDF5), validation."""

from clare.data.episodes import Episode, EpisodeDataset
from clare.data.errors import DatasetError
from clare.data.loading import load_dataset
from clare.data.schema import FeatureSchema, FeatureSpec

__all__ = ["DatasetError", "Episode", "EpisodeDataset", "FeatureSchema", "FeatureSpec", "load_dataset"]
