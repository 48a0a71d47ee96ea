"""AdaLN layers under CLARE: the base calls them once per chunk on every integration step's input
(B, K, D); each routes on the first step's input, and the chosen adapter runs once on all K steps."""

from __future__ import annotations

import pytest
import torch

from clare.continual import ClarePolicy
from tests.test_continual_units import grown_model, mixed_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def count_adapter_calls(model: ClarePolicy, name: str) -> dict[str, int]:
    calls = {"n": 0}

    def count(module, args, output):
        calls["n"] += 1

    for adapter in model.layer(name).adapters:
        adapter.register_forward_hook(count)
    return calls


def step_by_step(
    model: ClarePolicy, batch: dict, links: dict[str, int], seed: int, steps: int
) -> torch.Tensor:
    """The chunk with the given adapters forced and one ``velocity`` call per integration step."""
    base = model.base
    size = batch["observation.state"].shape[0]
    x = torch.randn(
        (size, base.config.chunk_size, base.config.schema.action_dim),
        generator=torch.Generator().manual_seed(seed),
    )
    with torch.no_grad(), model.forced_routing(links):
        obs = base.encode_observation(batch)
        for k in range(steps):
            x = x + (1.0 / steps) * base.velocity(x, torch.full((size,), k / steps), obs)
    return base.normalizer.unaction(x)


def test_only_adaln_layers_are_stepped() -> None:
    model = grown_model(2)
    assert {layer.name for layer in model.expandable() if layer.stepped} == {
        name for name in model.layer_names if name.endswith("adaln")
    }


def test_adaln_adapters_run_once_per_chunk_and_give_the_step_by_step_chunk() -> None:
    model = grown_model(3)
    adaln = next(name for name in model.layer_names if name.endswith("adaln"))
    calls = count_adapter_calls(model, adaln)
    batch = {k: v[:1] for k, v in mixed_batch(4).items()}  # batch 1: one adapter per layer
    chunk, report = model.predict_with_routing(batch, seed=2, num_inference_steps=6)
    assert calls["n"] == 1
    links = {name: int(adapter[0]) for name, adapter in report.adapters().items()}
    torch.testing.assert_close(chunk, step_by_step(model, batch, links, 2, 6), rtol=1e-5, atol=1e-5)
    assert not torch.equal(model.predict_action_chunk(batch, seed=3, num_inference_steps=6), chunk)


def test_stepped_layers_route_on_the_first_step_as_features_are_captured() -> None:
    model = grown_model(3)
    batch = mixed_batch(8)
    _, six = model.predict_with_routing(batch, seed=0, num_inference_steps=6)
    _, one = model.predict_with_routing(batch, seed=0, num_inference_steps=1)
    for name, decision in six.layers.items():
        torch.testing.assert_close(decision.errors, one.layers[name].errors, rtol=1e-5, atol=1e-6)
        assert torch.equal(decision.adapter, one.layers[name].adapter)
    with torch.no_grad(), model.capturing() as captured, model.routing_session():
        model.base.predict_action_chunk(batch, seed=0, num_inference_steps=6)
    for layer in model.expandable():
        assert captured[layer.name][0].shape == (8, layer.in_features)
