"""The AdaLN forecast: inside a routing session each AdaLN adapter runs once per chunk on the inputs of
every integration step, and gives the chunk that running it step by step gives."""

from __future__ import annotations

import pytest
import torch

from clare.continual import ClarePolicy
from tests.test_continual_units import grown_model, mixed_batch


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def count_adapter_calls(model: ClarePolicy, name: str) -> dict[str, int]:
    calls = {"n": 0}

    def count(module, args, output):
        calls["n"] += 1

    for adapter in model.layer(name).adapters:
        adapter.register_forward_hook(count)
    return calls


def test_adaln_adapters_run_once_per_chunk_with_the_per_step_result(monkeypatch: pytest.MonkeyPatch) -> None:
    model = grown_model(3)
    adaln = next(name for name in model.layer_names if name.endswith("adaln"))
    calls = count_adapter_calls(model, adaln)
    batch = {k: v[:1] for k, v in mixed_batch(4).items()}  # batch 1: one adapter per layer
    forecast = model.predict_action_chunk(batch, seed=2, num_inference_steps=6)
    assert calls["n"] == 1

    # a forecast that matches no input: every step checks, drops it and runs its adapter itself
    calls["n"] = 0
    original = ClarePolicy._time_embeddings
    monkeypatch.setattr(
        ClarePolicy, "_time_embeddings", lambda self, *a: [e + 1.0 for e in original(self, *a)]
    )
    per_step = model.predict_action_chunk(batch, seed=2, num_inference_steps=6)
    assert calls["n"] == 6
    torch.testing.assert_close(forecast, per_step, rtol=1e-5, atol=1e-6)
    assert not torch.equal(model.predict_action_chunk(batch, seed=3, num_inference_steps=6), per_step)


def test_a_forecast_for_other_steps_falls_back_after_the_first_step() -> None:
    model = grown_model(3)
    adaln = next(name for name in model.layer_names if name.endswith("adaln"))
    calls = count_adapter_calls(model, adaln)
    batch = {k: v[:1] for k, v in mixed_batch(4).items()}
    expected = model.predict_action_chunk(batch, seed=1, num_inference_steps=7)
    calls["n"] = 0
    with torch.no_grad(), model.routing_session(steps=5):  # forecast s = k/5, the loop runs s = k/7
        chunk = model.base.predict_action_chunk(batch, seed=1, num_inference_steps=7)
    assert calls["n"] == 1 + 6  # step 0 (s = 0) matches the forecast, steps 1..6 run alone
    torch.testing.assert_close(chunk, expected, rtol=1e-5, atol=1e-6)
