"""Preparing demonstration datasets for pre-training: concatenation and observation selection."""

from __future__ import annotations

from dataclasses import replace

from clare.data import DatasetError, Episode, EpisodeDataset


def concatenate(datasets: list[EpisodeDataset]) -> EpisodeDataset:
    """One dataset of all episodes; every dataset must share the first one's schema."""
    if not datasets:
        raise ValueError("no datasets given")
    schema = datasets[0].schema
    for index, dataset in enumerate(datasets[1:], start=1):
        if dataset.schema != schema:
            raise DatasetError(
                "schema_mismatch", f"dataset {index} has schema {dataset.schema}, dataset 0 has {schema}"
            )
    episodes = [episode for dataset in datasets for episode in dataset.episodes]
    return EpisodeDataset(schema, episodes, datasets[0].fps)


def select_observations(dataset: EpisodeDataset, obs: str) -> EpisodeDataset:
    """``state`` drops the cameras (a state-only policy); ``rgb`` keeps them and needs at least one."""
    if obs == "rgb":
        if not dataset.schema.cameras:
            raise DatasetError("schema_mismatch", "--obs rgb needs a dataset with camera images; it has none")
        return dataset
    if obs != "state":
        raise ValueError(f"observation mode must be state or rgb, got {obs!r}")
    schema = replace(dataset.schema, cameras={})
    episodes: list[Episode] = [replace(episode, images={}) for episode in dataset.episodes]
    return EpisodeDataset(schema, episodes, dataset.fps)
