"""CLARE behind the shared stage interface: ClarePolicy plus run_stage, evaluated with autonomous routing.

Its chunk provider also scores the router: an evaluation observation counts as correctly routed when
every expandable layer picked the adapter the oracle (the observation's own stage links) would pick;
per-layer counts say which layers misroute. The oracle provider routes every observation to its own
stage's adapters with the same noise seeds, so the two evaluations differ by the routing alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from clare.continual import ClareConfig, ClarePolicy, run_stage, save_stage
from clare.continual.checkpoint import load_stages
from clare.data.episodes import EpisodeDataset
from clare.data.schema import TASK
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn


class RoutedChunks:
    """Seeded chunks from autonomous routing, counting how often the routing matches the oracle's.

    Observations of instructions no stage has learned are not counted.
    """

    def __init__(self, model: ClarePolicy, stage_of: dict[str, int], seed: int = 0) -> None:
        self.model = model
        self.stage_of = stage_of
        self.seed = seed
        self.calls = 0
        self.correct = 0
        self.total = 0
        self.layer_correct: dict[str, int] = {}

    def reset(self) -> None:
        self.calls = 0

    @property
    def routing_accuracy(self) -> float | None:
        return self.correct / self.total if self.total else None

    @property
    def layer_accuracy(self) -> dict[str, float]:
        """Per expandable layer, the fraction of scored observations routed to the oracle's adapter."""
        return {name: count / self.total for name, count in self.layer_correct.items()} if self.total else {}

    def __call__(self, batch: dict[str, Any]) -> torch.Tensor:
        chunk, report = self.model.predict_with_routing(batch, seed=self.seed + self.calls)
        self.calls += 1
        known = [i for i, task in enumerate(batch[TASK]) if task in self.stage_of]
        if known:
            index = torch.tensor(known)
            stages = [self.stage_of[batch[TASK][i]] for i in known]
            match = torch.ones(len(known), dtype=torch.bool)
            for name, adapters in report.adapters().items():
                links = self.model.layer(name).links
                oracle = torch.tensor([links[s - 1] for s in stages])
                layer_match = adapters.cpu().index_select(0, index) == oracle
                self.layer_correct[name] = self.layer_correct.get(name, 0) + int(layer_match.sum())
                match &= layer_match
            self.correct += int(match.sum())
            self.total += len(known)
        return chunk


class OracleChunks:
    """Seeded chunks routed by the stage that learned each observation's instruction; diagnosis only."""

    def __init__(self, model: ClarePolicy, stage_of: dict[str, int], seed: int = 0) -> None:
        self.model = model
        self.stage_of = stage_of
        self.seed = seed
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def __call__(self, batch: dict[str, Any]) -> torch.Tensor:
        unknown = sorted({task for task in batch[TASK] if task not in self.stage_of})
        if unknown:
            raise ValueError(f"oracle routing needs a learned instruction; no stage learned {unknown}")
        stages = torch.tensor([self.stage_of[task] for task in batch[TASK]])
        with self.model.oracle_routing(stages):
            chunk = self.model.predict_action_chunk(batch, seed=self.seed + self.calls)
        self.calls += 1
        return chunk


class ClareMethod:
    """The frozen base grows adapters and discriminators per stage (paper Alg. 1)."""

    name = "clare"

    def __init__(self, base: FlowMatchingPolicy, config: ClareConfig) -> None:
        self._base_parameters = base.num_parameters()
        self.model = ClarePolicy(base, config).eval()
        self.config = config
        self.stage_of: dict[str, int] = {}

    def base_parameters(self) -> int:
        return self._base_parameters

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        if stage_index != self.model.num_stages + 1:
            raise ValueError(f"the next CLARE stage is {self.model.num_stages + 1}, not {stage_index}")
        record = run_stage(self.model, dataset, self.config, progress)
        for task in dataset.tasks:
            self.stage_of.setdefault(task, stage_index)
        evidence = record.to_dict()
        return {
            "loss": record.adapter_loss,
            "params_added": record.parameters_added,
            "adapters_added": record.adapters_added,
            "expanded_layers": [layer.name for layer in record.layers if layer.expanded],
            "timings": record.timings,
            "samples_per_second": record.timings.get("adapter_samples_per_second"),
            "z_score": record.z_score,
            "expansion": {
                layer["name"]: {k: v for k, v in layer.items() if k != "name"} for layer in evidence["layers"]
            },
        }

    def save_state(self, directory: Path) -> None:
        """Every stage's checkpoint (the base is the run's own and is not repeated)."""
        directory.mkdir(parents=True, exist_ok=True)
        for stage in range(1, self.model.num_stages + 1):
            save_stage(self.model, stage, directory / f"stage-{stage}")

    def load_state(self, directory: Path, datasets: Sequence[EpisodeDataset]) -> None:
        if self.model.num_stages:
            raise ValueError("load_state needs a CLARE model without stages")
        load_stages(self.model, [directory / f"stage-{stage}" for stage in range(1, len(datasets) + 1)])
        self.model.eval()
        for stage, dataset in enumerate(datasets, 1):
            for task in dataset.tasks:
                self.stage_of.setdefault(task, stage)

    def chunk_provider(self, seed: int = 0) -> RoutedChunks:
        return RoutedChunks(self.model, dict(self.stage_of), seed)

    def oracle_provider(self, seed: int = 0) -> OracleChunks:
        return OracleChunks(self.model, dict(self.stage_of), seed)
