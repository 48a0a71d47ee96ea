"""Where a CLARE run's routing goes wrong on one task: the adapter each layer chose, chunk by chunk.

Loads a run's saved state (NAME_seedS.state/stage-K, the model after stage K), rolls out ``--task``
with paired evaluation (the run's seeds) and prints, for the first chunks of every episode, the
adapter each layer chose where it differs from the one the task's own stage links there ('.' where
it matches), then one line per episode: whether it succeeded, how many of its chunks routed every
layer to the task's own adapters, the first chunk that did not, and the adapters taken instead.
``--force LAYER=ADAPTER`` fixes one layer's adapter, so a counterfactual shows whether the other
layers route correctly once that one does. Usage, from the repository root:

    OMP_NUM_THREADS=1 .venv/bin/python docs/results/twins/diagnose_routing.py \\
        --state docs/results/twins/clare_seed0.state --stage 7 --task faucet-open --episodes 10 \\
        [--force proj_state=4] [--chunks 6]
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path
from typing import Any

import torch

from clare.baselines.clare_method import RoutedChunks
from clare.baselines.registry import MethodSettings, make_method
from clare.bench.runner import RunConfig, cached_demos
from clare.policy import FlowMatchingPolicy
from clare.sim.rollout import Evaluator, noise_seed
from clare.sim.tasks import get_task


class ChunkLog(RoutedChunks):
    """RoutedChunks that also keeps, call by call, the adapters every row's chunk was routed to."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.calls: list[list[tuple[int, ...]]] = []

    def __call__(self, batch: dict[str, Any], seeds: Any) -> torch.Tensor:
        chunk = super().__call__(batch, seeds)
        self.calls.append(
            [self.routes[task][noise] for task, noise in zip(batch["task"], seeds, strict=True)]
        )
        return chunk


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--state", type=Path, required=True, help="a run's NAME_seedS.state directory")
    parser.add_argument("--stage", type=int, required=True, help="the saved stage to load")
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--chunks", type=int, default=6, help="chunks printed per episode")
    parser.add_argument("--force", action="append", default=[], help="LAYER=ADAPTER, repeatable")
    args = parser.parse_args()
    torch.set_num_threads(1)
    fingerprint = json.loads((args.state / "run.json").read_text())
    run = RunConfig(**{k: v for k, v in fingerprint.items() if k != "tasks"})
    obs = run.observation()
    tasks = run.tasks[: args.stage]
    datasets = [cached_demos(task, obs, run.seed, run.episodes, Path(run.cache)) for task in tasks]
    base = FlowMatchingPolicy.from_pretrained(run.base)
    settings = MethodSettings(run.steps, run.seed, run.batch_size, run.clare, run.replay_episodes)
    method = make_method("clare", base, settings)
    method.load_state(args.state / f"stage-{args.stage}" / "method", datasets)
    model = method.model
    for item in args.force:
        layer, adapter = item.split("=")
        model.layer(layer).routing.forced = int(adapter)
    provider = ChunkLog(model, dict(method.stage_of))
    with Evaluator(obs, workers=1, max_steps=run.max_steps) as evaluator:
        result = evaluator.evaluate(
            provider, [args.task], n_rollouts=args.episodes, progress=False, seed=run.seed
        )
    stage = tasks.index(args.task) + 1
    names = sorted(model.layer_names)
    own = tuple(model.layer(name).links[stage - 1] for name in names)
    print(
        f"{args.task} after stage {args.stage}, forced {args.force or 'nothing'}: success "
        f"{result[args.task].success_rate:.2f}, routing accuracy {provider.routing_accuracy:.3f}"
    )
    print("layers:", ", ".join(f"{name} (own adapter {k})" for name, k in zip(names, own, strict=True)))
    for call, routes in enumerate(provider.calls[: args.chunks]):
        marks = [
            " ".join("." if a == o else str(a) for a, o in zip(route, own, strict=True)) for route in routes
        ]
        print(f"chunk {call}: " + " | ".join(marks))
    routes = provider.routes[get_task(args.task).instruction]  # the provider sees instructions
    for number, episode in enumerate(result[args.task].episodes):
        chunks = []
        while (noise := noise_seed(run.seed, args.task, episode.seed, len(chunks))) in routes:
            chunks.append(routes[noise])
        off = [i for i, route in enumerate(chunks) if route != own]
        taken = Counter(a for i in off for a, o in zip(chunks[i], own, strict=True) if a != o)
        print(
            f"episode {number}: {'success' if episode.success else 'failure'} after {episode.steps} steps, "
            f"{len(chunks) - len(off)} of {len(chunks)} chunks on its own adapters"
            + (f", first off at chunk {off[0]}, instead {dict(sorted(taken.items()))}" if off else "")
        )


if __name__ == "__main__":
    main()
