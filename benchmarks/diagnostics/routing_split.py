# ruff: noqa: E402
"""Where CLARE's batch-1 latency over the base goes, inside the forward pass (routing_overhead.md).

Times, in rotating turns on the benchmark's 16 random states (``routing_overhead.Observations``):
the plain base; CLARE with one stage's adapters forced (no discriminator runs); CLARE whose
``StackedDiscriminators.scores`` returns the errors and bounds it recorded for that state (routing's
glue: certificates, decisions, sessions); the same with the panel product computed and thrown away
(the memory-bound part, with what its reads evict from the cache); and CLARE as it runs. The steps
between the rows are the adapters, the glue, the panel product and the rest of ``scores``.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/routing_split.py [--stages 200 500]
"""

import argparse
import sys
from collections.abc import Callable

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
import torch

torch.set_num_threads(1)
import routing_overhead as ro

from clare.continual import ClareConfig, ClarePolicy
from clare.continual.stack import StackedDiscriminators


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stages", type=int, nargs="+", default=[200, 500])
    parser.add_argument("--repeats", type=int, default=150)
    args = parser.parse_args()
    torch.manual_seed(0)
    base = ro.make_base("small", 0)
    plain = ro.make_base("small", 0)
    plain.load_state_dict(base.state_dict())
    model = ClarePolicy(base, ClareConfig.preset("small"))
    observations = ro.Observations(base, 1)
    scores = StackedDiscriminators.scores
    recorded: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}

    def recording(stack: StackedDiscriminators, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        result = recorded[id(stack), observations.turn] = scores(stack, x)
        return result

    def replayed(stack: StackedDiscriminators, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return recorded[id(stack), observations.turn]

    def panel_only(stack: StackedDiscriminators, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x.reshape(-1, stack.panel.shape[0]) @ stack.panel.flatten(1)
        return recorded[id(stack), observations.turn]

    def with_scores(replacement: Callable) -> Callable[[], torch.Tensor]:
        def run() -> torch.Tensor:
            StackedDiscriminators.scores = replacement
            try:
                return model.predict_action_chunk(observations.next(), seed=0)
            finally:
                StackedDiscriminators.scores = scores

        return run

    grown = 0
    for stages in args.stages:
        ro.synthesize_stages(model, stages - grown, seed=stages)
        grown = stages
        links = model.stage_links(stages)
        for _ in range(len(observations.batches)):
            with_scores(recording)()
        names = ["base", "forced adapters", "scores replayed", "panel product only", "CLARE"]
        timings = ro.paired_times(
            [
                lambda: plain.predict_action_chunk(observations.next(), seed=0),
                lambda f=links: ro.forced_chunk(model, f, observations.next()),
                with_scores(replayed),
                with_scores(panel_only),
                with_scores(scores),
            ],
            args.repeats,
        )
        first = timings[0].cpu_median
        print(f"{stages} stages, batch 1, medians of {args.repeats} repeats (CPU ms):")
        previous = first
        for name, t in zip(names, timings, strict=True):
            step = t.cpu_median - previous
            print(f"  {name:20s} {t.cpu_median * 1e3:7.2f}  {t.cpu_median / first:.3f}x  (+{step * 1e3:.2f})")
            previous = t.cpu_median


if __name__ == "__main__":
    main()
