"""The native kernel's float16 screen (clare.continual.native.Screen): its bound holds where rounding to
float16 moves an error as far as it can, the discriminators it rules out cannot be the argmin, and the
ones it leaves are scored from the float32 panel exactly as without it, so routing stays each
discriminator's own argmin."""

from __future__ import annotations

import pytest
import torch

from clare.continual import ClarePolicy, native
from clare.continual.discriminators import Discriminator
from clare.continual.stack import StackedDiscriminators
from tests.test_continual_support import held_out_batch, small_config, synthesize_stage, tiny_base
from tests.test_native_scores import prefix_sharing_rows
from tests.test_stacked_routing import alone, between, bias_twins, trained_discriminators

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# rounds to 1 in float16, by almost half a unit in the last place: every weight of this value moves by
# almost the unit roundoff, all in one direction, the case a norm bound must just cover
HALF_ULP = 1 + 0.499 * 2**-10


@pytest.fixture(autouse=True)
def screened(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every stack screened, however small; a build without the screen cannot run these tests."""
    library = native.kernel()
    if library is None or not native.screen_supported(library):
        pytest.skip("no native kernel with a float16 screen on this machine")
    monkeypatch.setattr(native, "SCREEN_MIN_BYTES", 0)


def kernels(stack: StackedDiscriminators, monkeypatch: pytest.MonkeyPatch) -> tuple:
    """The stack's kernel with its screen, and one without (the float32 panel alone)."""
    stack._cache = None
    with_screen = stack._constants().kernel
    monkeypatch.setattr(native, "SCREEN_MIN_BYTES", 1 << 62)
    stack._cache = None
    without = stack._constants().kernel
    monkeypatch.setattr(native, "SCREEN_MIN_BYTES", 0)
    stack._cache = None
    assert with_screen.screen is not None and without.screen is None
    return with_screen, without


def one_way(scale: float, part: str) -> Discriminator:
    """A 64-1-64 autoencoder whose weights of ``part`` (the first linear's, the last linear's or its bias)
    all round to float16 by almost half a unit, one way; every other weight is exact in float16."""
    d = Discriminator(64, (1,))
    with torch.no_grad():
        d.linears[0].weight.fill_(HALF_ULP if part == "first" else 1.0)
        d.linears[0].bias.zero_()
        d.linears[1].weight.fill_(0.0 if part == "bias" else scale * (HALF_ULP if part == "last" else 1.0))
        d.linears[1].bias.fill_(scale * HALF_ULP if part == "bias" else 0.0)
    return d


@pytest.mark.parametrize(
    "part,scales",
    [
        ("first", [2**-6, 2**-4, 2**-3, 2**-2]),
        ("last", [2**-6, 2**-4, 2**-3, 2**-2]),
        ("bias", [1, 0.5, 0.25, 4]),
    ],
)
def test_the_screen_bounds_the_largest_change_rounding_makes(part: str, scales: list[float]) -> None:
    """x = 1 lines the row up with the rounding: each error moves by nearly what the bound allows for
    that part (the bound leaves out any one of its three terms and these fail). The first
    discriminator fits x; the screen rules the others out, so theirs are the screen's errors and bounds."""
    discriminators = [one_way(scale, part) for scale in scales]
    stack = StackedDiscriminators.adopt(discriminators)
    x = torch.ones(1, 64)
    scored = stack._constants().kernel(x, native.segment_ends([len(stack)]), cached=False)
    assert scored.exact == 1, "the screen ruled nothing out: no test"
    assert bool(((scored.errors - alone(discriminators, x)).abs() <= scored.bounds).all())
    assert scored.candidates == [1] and int(scored.errors.argmin()) == 0


def assert_screen_routes_exactly(stack: StackedDiscriminators, rows: list[torch.Tensor], monkeypatch) -> int:
    """Per row, cached and not: every bound holds against the discriminator alone, the candidate count
    is at most the float32 kernel's, the argmin is each alone's, and it is scored bit for bit as the
    float32 kernel scores it. Returns how many discriminators the screen ruled out in all."""
    with_screen, without = kernels(stack, monkeypatch)
    ends = native.segment_ends([len(stack)])
    ruled_out = 0
    for x in rows:
        expected = alone(stack.members, x)
        plain = without(x, ends, cached=False)
        for scored in (with_screen(x, ends), with_screen(x, ends, cached=False)):
            assert bool(((scored.errors - expected).abs() <= scored.bounds).all())
            assert 1 <= scored.candidates[0] <= plain.candidates[0]
            best = int(expected.argmin())
            assert int(scored.errors.argmin()) == best or scored.candidates[0] > 1
            assert torch.equal(scored.errors[best], plain.errors[best])
            ruled_out += len(stack) - scored.exact
    stack._cache = None
    for x in rows:
        assert torch.equal(stack.routing_errors(x).argmin(0), alone(stack.members, x).argmin(0))
    return ruled_out


@pytest.mark.parametrize("width,hidden", [(64, (16, 4, 16)), (40, (6,)), (17, (9, 5, 7, 3, 11))])
def test_the_screen_routes_as_each_discriminator_alone(width: int, hidden: tuple, monkeypatch) -> None:
    torch.manual_seed(width)
    stack = StackedDiscriminators.adopt([Discriminator(width, hidden) for _ in range(40)])
    rows = prefix_sharing_rows(width, seed=width)
    assert assert_screen_routes_exactly(stack, rows, monkeypatch) > 0, "the screen ruled nothing out: no test"


def test_trained_discriminators_and_near_ties_route_exactly_through_the_screen(monkeypatch) -> None:
    discriminators, centres = trained_discriminators(6, seed=4)
    trained = StackedDiscriminators.adopt(discriminators)
    rows = torch.cat([between(centres, 30, seed=5), centres])
    assert assert_screen_routes_exactly(trained, [r[None] for r in rows], monkeypatch) > 0
    twins = StackedDiscriminators.adopt(bias_twins(64, [1e-6, 1e-6, 1e-2, 1.0, 3.0], seed=3))
    rows = torch.randn(40, 64, generator=torch.Generator().manual_seed(2))
    assert assert_screen_routes_exactly(twins, [r[None] for r in rows], monkeypatch) > 0


def test_a_non_finite_row_is_scored_from_float32_by_every_discriminator() -> None:
    discriminators, _ = trained_discriminators(3, seed=7)
    stack = StackedDiscriminators.adopt(discriminators)
    x = torch.randn(1, 24)
    x[0, 5] = float("inf")
    scored = stack._constants().kernel(x, native.segment_ends([3]))
    assert scored.exact == 3 and scored.candidates == [0]
    assert not bool(torch.isfinite(scored.errors).any())
    assert not bool(torch.isfinite(stack.routing_errors(x)).any())


def test_in_place_changes_reach_the_screen() -> None:
    discriminators, centres = trained_discriminators(4, seed=8)
    stack = StackedDiscriminators.adopt(discriminators)
    x = centres[2:3]
    assert int(stack.routing_errors(x).argmin()) == 2
    with torch.no_grad():
        discriminators[2].linears[-1].bias.add_(5.0)  # an in-place write into the shared storage
    screen = stack._constants().kernel.screen
    assert torch.equal(screen.half, stack.panel.to(torch.float16)), "the screen kept the old weights"
    assert int(stack.routing_errors(x).argmin()) != 2


def test_the_screen_is_made_only_where_it_gains_and_float16_holds_the_panel(monkeypatch) -> None:
    discriminators, _ = trained_discriminators(3, seed=9)
    stack = StackedDiscriminators.adopt(discriminators)
    assert stack._constants().kernel.screen is not None
    monkeypatch.setattr(native, "SCREEN_MIN_BYTES", stack.panel.numel() * 4 + 1)
    stack._cache = None
    assert stack._constants().kernel.screen is None, "a panel below SCREEN_MIN_BYTES is read as it is"
    monkeypatch.setattr(native, "SCREEN_MIN_BYTES", 0)
    stack._cache = None
    with torch.no_grad():  # each stage saw one input (an instruction): the prefix cache holds it whole
        stack.error_mean.fill_(2.0)
        stack.error_std.zero_()
    assert stack._constants().kernel.screen is None
    with torch.no_grad():
        stack.error_std.fill_(0.5)
    assert stack._constants().kernel.screen is not None
    with torch.no_grad():
        discriminators[0].linears[0].weight[0, 0] = 7e4  # beyond float16's largest finite value
    assert stack._constants().kernel.screen is None
    x = torch.randn(1, 24)
    assert torch.equal(stack.routing_errors(x).argmin(0), alone(discriminators, x).argmin(0))


def test_a_build_without_f16c_has_no_screen_and_scores_from_float32(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("CLARE_NATIVE_DIR", str(tmp_path))
    monkeypatch.setenv("CLARE_NATIVE_MARCH", "x86-64-v2")
    if not native._runs_here("x86-64-v2"):
        pytest.skip("this CPU does not run x86-64-v2 code")
    library = native.kernel()
    assert library is not None and not native.screen_supported(library)
    discriminators, centres = trained_discriminators(3, seed=10)
    stack = StackedDiscriminators.adopt(discriminators)
    assert stack._constants().kernel.screen is None
    x = centres[1:2] + 0.1
    assert torch.equal(stack.routing_errors(x).argmin(0), alone(discriminators, x).argmin(0))


def test_a_policy_acts_and_routes_alike_with_and_without_the_screen(monkeypatch) -> None:
    """Twelve synthetic stages on the tiny base, every stack screened: the same chunks, the same
    adapters at every layer; the novelty score reads the screen's errors for the stages it ruled out,
    within their bound, so it moves by no more than rounding."""
    model = ClarePolicy(tiny_base(), small_config())
    generator = torch.Generator().manual_seed(3)
    for _ in range(12):
        synthesize_stage(model, {name: True for name in model.layer_names}, generator)
    batches = [held_out_batch(task % 3, frames=1) for task in range(6)]
    ruled_out = []
    call = native.Prepared.__call__

    def counting(self, x, ends, cached=True):
        scored = call(self, x, ends, cached)
        ruled_out.append(self.head[1] - scored.exact)
        return scored

    monkeypatch.setattr(native.Prepared, "__call__", counting)

    def act() -> list:
        for layer in model.expandable():  # stack again, so the kernels are prepared under this setting
            layer.forget_stack()
            if layer.group is not None:
                layer.group.invalidate()
        answers = [model.predict_with_routing(batch, seed=0) for batch in batches]
        return [(chunk, report.adapters(), report.combined_z()) for chunk, report in answers]

    screened = act()
    assert sum(ruled_out) > 0, "the screen ruled nothing out: no test"
    monkeypatch.setattr(native, "SCREEN_MIN_BYTES", 1 << 62)
    ruled_out.clear()
    exact = act()
    assert sum(ruled_out) == 0
    for (chunk, adapters, z), (chunk_f32, adapters_f32, z_f32) in zip(screened, exact, strict=True):
        assert torch.equal(chunk, chunk_f32)
        assert adapters.keys() == adapters_f32.keys()
        assert all(torch.equal(adapters[name], adapters_f32[name]) for name in adapters)
        torch.testing.assert_close(z, z_f32, rtol=0, atol=1e-3)
