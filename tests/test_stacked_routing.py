"""Batched routing (clare.continual.stack) decides exactly as each discriminator alone: on trained
discriminators, on near ties, after in-place weight changes, loads and deep copies."""

from __future__ import annotations

import copy

import pytest
import torch

from clare.continual import ClarePolicy, run_stage
from clare.continual.discriminators import Discriminator
from clare.continual.stack import (
    StackedDiscriminators,
    _small_products,
    _spread,
    gamma,
    spectral_norm,
    unit_roundoff,
)
from tests.test_continual_support import (
    held_out_batch,
    small_config,
    synthesize_stage,
    task_dataset,
    tiny_base,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def alone(discriminators, x: torch.Tensor) -> torch.Tensor:
    """Errors (J, B) as each discriminator computes them itself."""
    with torch.no_grad():
        return torch.stack([d.error(x) for d in discriminators])


def trained_discriminators(count: int, width: int = 24, seed: int = 0) -> tuple[list, torch.Tensor]:
    """``count`` discriminators, each trained on its own cluster, and the cluster centres."""
    torch.manual_seed(seed)  # the discriminators' initial weights
    generator = torch.Generator().manual_seed(seed)
    centres = torch.randn(count, width, generator=generator) * 2.0
    discriminators = []
    for centre in centres:
        d = Discriminator(width, (16, 4, 16))
        d.requires_grad_(True)
        optimizer = torch.optim.Adam(d.parameters(), lr=1e-2)
        for _ in range(150):
            x = centre + 0.3 * torch.randn(64, width, generator=generator)
            optimizer.zero_grad()
            d.error(x).mean().backward()
            optimizer.step()
        d.requires_grad_(False)
        discriminators.append(d)
    return discriminators, centres


def bias_twins(width: int, scales: list[float], seed: int) -> list[Discriminator]:
    """A discriminator and one copy per scale whose output bias is moved by noise of that scale: their
    errors lie within about that much of each other."""
    torch.manual_seed(seed)
    first = Discriminator(width, (16, 4, 16))
    generator = torch.Generator().manual_seed(seed + 1)
    twins = [first]
    for scale in scales:
        twin = copy.deepcopy(first)
        with torch.no_grad():
            twin.linears[-1].bias.add_(torch.randn(width, generator=generator) * scale)
        twins.append(twin)
    return twins


def between(centres: torch.Tensor, rows: int, seed: int) -> torch.Tensor:
    """Inputs on the segments between two centres, where two discriminators nearly tie."""
    generator = torch.Generator().manual_seed(seed)
    pairs = torch.randint(len(centres), (rows, 2), generator=generator)
    mix = torch.rand(rows, 1, generator=generator)
    return mix * centres[pairs[:, 0]] + (1 - mix) * centres[pairs[:, 1]]


def test_trained_discriminators_route_as_each_alone_also_between_their_stages() -> None:
    discriminators, centres = trained_discriminators(6)
    noise = torch.randn(6, 24, generator=torch.Generator().manual_seed(5))
    x = torch.cat([between(centres, 400, seed=1), centres + 0.3 * noise])
    expected = alone(discriminators, x)
    stack = StackedDiscriminators.adopt(discriminators)
    errors, bounds = stack.scores(x)
    # the bound holds, and it is tight enough to decide nearly all of these rows without a fallback
    assert bool(((errors - expected).abs() <= bounds).all())
    candidates = ((errors - bounds) <= (errors + bounds).min(0).values).sum(0)
    assert float((candidates == 1).float().mean()) >= 0.95
    assert torch.equal(stack.routing_errors(x).argmin(0), expected.argmin(0))
    # token-shaped inputs (B, T, D): the error is the mean over tokens, and so is its bound
    tokens = x[:60].view(20, 3, 24)
    expected = alone(discriminators, tokens)
    errors, bounds = stack.scores(tokens)
    assert errors.shape == (6, 20) and bool(((errors - expected).abs() <= bounds).all())
    assert torch.equal(stack.routing_errors(tokens).argmin(0), expected.argmin(0))


def test_near_ties_fall_back_to_each_discriminator_alone() -> None:
    """Twins whose output biases differ by about 1e-6 tie within float error: the batched errors
    alone pick another twin on many rows, the certified ones never do."""
    twins = bias_twins(64, [1e-6] * 3, seed=3)
    x = torch.randn(400, 64)
    stack = StackedDiscriminators.adopt(twins)
    # what each computes as it is now stored (its rounding depends on the layout of its weights)
    expected = alone(twins, x).argmin(0)
    errors, _ = stack.scores(x)
    assert not torch.equal(errors.argmin(0), expected), "no row where rounding alone decides: no test"
    assert torch.equal(stack.routing_errors(x).argmin(0), expected)


@pytest.mark.parametrize("shape", [(16, 4), (4, 16), (16, 16), (8, 2), (2, 8), (8, 8)])
@pytest.mark.parametrize("rows", [1, 3, 16, 40])
def test_small_products_of_every_path_agree_within_their_rounding(shape: tuple[int, int], rows: int) -> None:
    """Whichever way ``_small_products`` takes (a multiply-add per column, a broadcast product, ``bmm``),
    each result lies within gamma(in + 1, u) |W| |h| + |b| of the exact product, the bound that
    ``scores`` assumes; and the batch-1 paths give what ``bmm`` gives within twice that."""
    generator = torch.Generator().manual_seed(rows * 100 + shape[0])
    outer, inner = shape
    count = 300
    weight = torch.randn(count, outer, inner, generator=generator)
    bias = torch.randn(count, outer, generator=generator)
    h = torch.randn(rows, count, inner, generator=generator)
    got = _small_products(weight, _spread(weight), h, bias)
    exact = torch.einsum("joi,nji->njo", weight.double(), h.double()) + bias.double()
    magnitude = torch.einsum("joi,nji->njo", weight.abs().double(), h.abs().double()) + bias.abs().double()
    rounding = gamma(inner + 1, unit_roundoff(torch.float32, weight.device)) * magnitude
    assert got.shape == (rows, count, outer)
    assert bool(((got.double() - exact).abs() <= rounding).all())
    by_bmm = torch.bmm(h.transpose(0, 1), weight.transpose(1, 2)).transpose(0, 1) + bias
    assert bool(((got - by_bmm).double().abs() <= 2 * rounding).all())


def test_one_row_at_a_time_scores_within_the_bound_and_routes_as_each_alone() -> None:
    """At batch 1 (the robot's call) ``scores`` takes its fast small products: the bound still holds
    against each discriminator alone, for each row as for the batch (which takes ``bmm``)."""
    discriminators, centres = trained_discriminators(6, seed=1)
    stack = StackedDiscriminators.adopt(discriminators)
    x = torch.cat([between(centres, 40, seed=3), centres])
    batch_errors, batch_bounds = stack.scores(x)
    for i in range(x.shape[0]):
        row = x[i : i + 1]
        expected = alone(discriminators, row)
        errors, bounds = stack.scores(row)
        assert errors.shape == bounds.shape == (6, 1)
        assert bool(((errors - expected).abs() <= bounds).all())
        assert bool(((errors[:, 0] - batch_errors[:, i]).abs() <= bounds[:, 0] + batch_bounds[:, i]).all())
        assert torch.equal(stack.routing_errors(row).argmin(0), expected.argmin(0))


def test_in_place_changes_and_loads_are_seen_by_the_next_call() -> None:
    discriminators, centres = trained_discriminators(4, seed=2)
    stack = StackedDiscriminators.adopt(discriminators)
    x = between(centres, 200, seed=4)

    def agrees() -> None:
        expected = alone(discriminators, x)
        errors, bounds = stack.scores(x)
        assert bool(((errors - expected).abs() <= bounds).all())
        assert torch.equal(stack.routing_errors(x).argmin(0), expected.argmin(0))

    agrees()
    with torch.no_grad():  # in place, the last linear (whose products the stack caches)
        discriminators[1].linears[-1].weight.mul_(1.5)
        discriminators[2].linears[-1].bias.add_(0.7)
    agrees()
    discriminators[3].load_state_dict(discriminators[0].state_dict())
    agrees()
    # an optimizer step on a stacked discriminator, as its stage's training takes
    d = discriminators[0]
    d.requires_grad_(True)
    optimizer = torch.optim.SGD(d.parameters(), lr=0.5)
    d.error(centres[1:2] + torch.zeros(8, 24)).mean().backward()
    optimizer.step()
    d.requires_grad_(False)
    agrees()


def assert_routes_as_each_alone(model: ClarePolicy, batch: dict) -> None:
    with model.capturing() as captured:
        _, report = model.predict_with_routing(batch, seed=0)
    for layer in model.expandable():
        x = captured[layer.name][0]
        expected = alone(layer.discriminators, x).argmin(0)
        assert torch.equal(report.layers[layer.name].discriminator, expected), layer.name


def mixed(tasks: range, frames: int) -> dict:
    parts = [held_out_batch(task, frames) for task in tasks]
    return {
        "observation.state": torch.cat([p["observation.state"] for p in parts]),
        "task": [t for p in parts for t in p["task"]],
    }


def test_a_trained_model_routes_as_each_discriminator_alone() -> None:
    config = small_config(adapter_steps=10, discriminator_steps=80)
    model = ClarePolicy(tiny_base(), config)
    for task in range(3):
        run_stage(model, task_dataset(task), config)
    batch = mixed(range(4), 6)
    assert_routes_as_each_alone(model, batch)
    for size in (1, 5):  # one robot, and a small batch
        assert_routes_as_each_alone(model, {k: v[:size] for k, v in batch.items()})


def test_a_deep_copy_and_a_load_that_replaces_parameters_route_with_their_own_weights() -> None:
    model = ClarePolicy(tiny_base(), small_config())
    generator = torch.Generator().manual_seed(7)
    for stage in range(4):
        synthesize_stage(model, {name: stage % 2 == 0 for name in model.layer_names}, generator)
    batch = mixed(range(4), 4)
    assert_routes_as_each_alone(model, batch)  # the stacks exist now, and a copy copies them
    twin = copy.deepcopy(model)
    with torch.no_grad():  # the twin's discriminators change in place; the model's must not
        for layer in twin.expandable():
            for d in layer.discriminators:
                for p in d.parameters():
                    p.copy_(torch.randn(p.shape, generator=generator) * 0.3)
    assert_routes_as_each_alone(twin, batch)
    assert_routes_as_each_alone(model, batch)
    # load_state_dict(assign=True) puts new tensors in place of the stack's views
    layer = model.expandable()[0]
    state = {
        k: torch.randn(v.shape, generator=generator) * 0.3 if ".linears." in k else v.clone()
        for k, v in layer.state_dict().items()
    }
    layer.load_state_dict(state, assign=True)
    assert_routes_as_each_alone(model, batch)


@pytest.mark.parametrize("shape", [(5, 64, 4), (5, 4, 64), (3, 16, 16), (2, 1, 9)])
def test_the_spectral_norm_from_the_gram_matrix_is_the_largest_singular_value(shape: tuple) -> None:
    m = torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(sum(shape)))
    torch.testing.assert_close(spectral_norm(m), torch.linalg.matrix_norm(m, ord=2), rtol=1e-12, atol=0)
