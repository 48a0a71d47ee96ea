"""CLARE behind the shared stage interface: ClarePolicy plus run_stage, evaluated with autonomous routing.

Its chunk provider also scores the router: an evaluation observation counts as correctly routed when
every expandable layer picked the adapter the oracle (the observation's own stage links) would pick;
per-layer counts say which layers misroute. It also keeps, per task, a digest of every chunk's
routing (``routing_digest``): under paired evaluation a task whose digest did not change between two
stages replayed its episodes exactly, so a change in its success is the routing's doing. The oracle
provider routes every observation to its own stage's adapters with the same noise seeds, so the two
evaluations differ by the routing alone.
"""

from __future__ import annotations

import hashlib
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
from clare.sim.rollout import padded


class RoutedChunks:
    """Seeded chunks from autonomous routing, counting how often the routing matches the oracle's.

    Observations of instructions no stage has learned are not counted.
    """

    def __init__(self, model: ClarePolicy, stage_of: dict[str, int]) -> None:
        self.model = model
        self.stage_of = stage_of
        self.correct = 0
        self.total = 0
        self.layer_correct: dict[str, int] = {}
        self.routes: dict[str, dict[int, tuple[int, ...]]] = {}  # task -> noise seed -> adapter per layer

    def routing_digest(self, task: str) -> str | None:
        """A digest of the adapters every chunk of ``task`` was routed to, keyed by the chunk's noise seed
        (which names the episode and the chunk); None if the task was not evaluated."""
        routes = self.routes.get(task)
        if routes is None:
            return None
        return hashlib.sha256(repr(sorted(routes.items())).encode()).hexdigest()[:16]

    @property
    def routing_accuracy(self) -> float | None:
        return self.correct / self.total if self.total else None

    @property
    def layer_accuracy(self) -> dict[str, float]:
        """Per expandable layer, the fraction of scored observations routed to the oracle's adapter."""
        return {name: count / self.total for name, count in self.layer_correct.items()} if self.total else {}

    def __call__(self, batch: dict[str, Any], seeds: Sequence[int]) -> torch.Tensor:
        rows = len(seeds)
        chunk, report = padded(lambda b, s: self.model.predict_with_routing(b, seeds=s), batch, seeds)
        adapters = {name: chosen[:rows].cpu() for name, chosen in report.adapters().items()}
        names = sorted(adapters)
        for row, (task, noise) in enumerate(zip(batch[TASK], seeds, strict=True)):
            self.routes.setdefault(task, {})[noise] = tuple(int(adapters[name][row]) for name in names)
        known = [i for i, task in enumerate(batch[TASK]) if task in self.stage_of]
        if known:
            index = torch.tensor(known)
            stages = [self.stage_of[batch[TASK][i]] for i in known]
            match = torch.ones(len(known), dtype=torch.bool)
            for name, chosen in adapters.items():
                links = self.model.layer(name).links
                oracle = torch.tensor([links[s - 1] for s in stages])
                layer_match = chosen.index_select(0, index) == oracle
                self.layer_correct[name] = self.layer_correct.get(name, 0) + int(layer_match.sum())
                match &= layer_match
            self.correct += int(match.sum())
            self.total += len(known)
        return chunk[:rows]


class OracleChunks:
    """Seeded chunks routed by the stage that learned each observation's instruction; diagnosis only."""

    def __init__(self, model: ClarePolicy, stage_of: dict[str, int]) -> None:
        self.model = model
        self.stage_of = stage_of

    def __call__(self, batch: dict[str, Any], seeds: Sequence[int]) -> torch.Tensor:
        unknown = sorted({task for task in batch[TASK] if task not in self.stage_of})
        if unknown:
            raise ValueError(f"oracle routing needs a learned instruction; no stage learned {unknown}")

        def predict(rows: dict[str, Any], noise: list[int]) -> torch.Tensor:
            stages = torch.tensor([self.stage_of[task] for task in rows[TASK]])
            with self.model.oracle_routing(stages):
                return self.model.predict_action_chunk(rows, seeds=noise)

        return padded(predict, batch, seeds)[: len(seeds)]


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

    def chunk_provider(self) -> RoutedChunks:
        return RoutedChunks(self.model, dict(self.stage_of))

    def oracle_provider(self) -> OracleChunks:
        return OracleChunks(self.model, dict(self.stage_of))
