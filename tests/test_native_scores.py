"""The native batch-1 scoring kernel (clare.continual.native) computes what torch's ``scores`` does,
within the bound, counts the certificate's candidates as ``certify`` would, and routes as each
discriminator alone; without a compiler, scoring stays with torch."""

from __future__ import annotations

import copy
import logging
import os
import shutil
import threading

import pytest
import torch

from clare.continual import native
from clare.continual.discriminators import Discriminator
from clare.continual.stack import StackedDiscriminators
from tests.test_stacked_routing import alone, between, bias_twins, trained_discriminators

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(autouse=True)
def compiler_present() -> None:
    """Every machine this project runs CI on has a C compiler; elsewhere these tests need one."""
    if shutil.which(os.environ.get("CC", "cc")) is None and not os.environ.get("CI"):
        pytest.skip("no C compiler: the native kernel cannot be built here")


def torch_scores(stack: StackedDiscriminators, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``scores`` as torch computes it, on a stack without the kernel."""
    stack._constants().kernel = None
    try:
        return stack.scores(x)
    finally:
        stack._cache = None


def kernel_scores(stack: StackedDiscriminators, x: torch.Tensor, counts: list[int]):
    kernel = stack._constants().kernel
    assert kernel is not None, "the kernel did not build"
    return kernel(x, native.segment_ends(counts))


def assert_kernel_agrees(stack: StackedDiscriminators, rows: torch.Tensor) -> None:
    for i in range(rows.shape[0]):
        x = rows[i : i + 1]
        errors, bounds, candidates, _ = kernel_scores(stack, x, [len(stack)])
        reference, reference_bounds = torch_scores(stack, x)
        expected = alone(stack.members, x)
        assert errors.shape == bounds.shape == (len(stack), 1)
        assert bool(((errors - expected).abs() <= bounds).all())
        assert bool(((errors - reference).abs() <= bounds + reference_bounds).all())
        torch.testing.assert_close(bounds, reference_bounds, rtol=1e-3, atol=1e-7)
        ceiling = (reference + reference_bounds).amin(0)
        assert candidates == [int(((reference - reference_bounds) <= ceiling).sum())]


@pytest.mark.parametrize(
    "width,hidden,bottleneck",
    [
        (24, (16, 4, 16), "linear"),
        (8, (12, 3, 5), "relu"),
        (40, (6,), "linear"),
        (17, (9, 5, 7, 3, 11), "linear"),
    ],
)
def test_the_kernel_scores_as_torch_and_each_discriminator_alone(
    width: int, hidden: tuple[int, ...], bottleneck: str
) -> None:
    torch.manual_seed(width)
    discriminators = [Discriminator(width, hidden, bottleneck) for _ in range(9)]
    stack = StackedDiscriminators.adopt(discriminators)
    assert_kernel_agrees(stack, torch.randn(12, width) * 3)


def test_trained_discriminators_route_as_each_alone_through_the_kernel() -> None:
    discriminators, centres = trained_discriminators(6, seed=4)
    stack = StackedDiscriminators.adopt(discriminators)
    rows = torch.cat([between(centres, 30, seed=5), centres])
    assert_kernel_agrees(stack, rows)
    for i in range(rows.shape[0]):
        x = rows[i : i + 1]
        assert torch.equal(stack.routing_errors(x).argmin(0), alone(discriminators, x).argmin(0))


def test_near_ties_at_one_row_leave_several_candidates_and_compute_alone() -> None:
    """Twins whose output biases differ by about 1e-6: the kernel counts more than one candidate, and
    the certified errors are each discriminator's own (on a row the kernel's argmin alone misses)."""
    twins = bias_twins(64, [1e-6] * 3, seed=3)
    stack = StackedDiscriminators.adopt(twins)
    rows = torch.randn(200, 64)
    missed = 0
    for i in range(rows.shape[0]):
        x = rows[i : i + 1]
        expected = alone(twins, x)
        errors, _, candidates, _ = kernel_scores(stack, x, [4])
        assert candidates[0] > 1
        missed += int(errors.argmin(0) != expected.argmin(0))
        assert torch.equal(stack.routing_errors(x), expected)
    assert missed > 0, "no row where rounding alone decides: no test"


def test_segments_are_certified_each_on_its_own() -> None:
    """A stack of two layers' discriminators: each segment's candidates are counted among its own."""
    discriminators, centres = trained_discriminators(6, seed=6)
    stack = StackedDiscriminators.adopt(discriminators)
    x = centres[1:2] + 0.05
    errors, bounds, candidates, _ = kernel_scores(stack, x, [2, 4])
    for (start, stop), count in zip([(0, 2), (2, 6)], candidates, strict=True):
        part, part_bounds = errors[start:stop], bounds[start:stop]
        assert count == int(((part - part_bounds) <= (part + part_bounds).amin(0)).sum())
    parts = stack.certified(x, [2, 4])
    expected = alone(discriminators, x)
    assert [p.shape for p in parts] == [(2, 1), (4, 1)]
    assert int(parts[0].argmin()) == int(expected[:2].argmin())
    assert int(parts[1].argmin()) == int(expected[2:].argmin())


def test_a_non_finite_row_leaves_no_candidate_and_every_discriminator_computes_alone() -> None:
    discriminators, _ = trained_discriminators(3, seed=7)
    stack = StackedDiscriminators.adopt(discriminators)
    x = torch.randn(1, 24)
    x[0, 5] = float("nan")
    errors, _, candidates, _ = kernel_scores(stack, x, [3])
    assert candidates == [0]
    assert bool(torch.isnan(errors).all())
    assert bool(torch.isnan(stack.routing_errors(x)).all())


def test_in_place_changes_reach_the_kernel_and_copies_score_their_own_weights() -> None:
    discriminators, centres = trained_discriminators(4, seed=8)
    stack = StackedDiscriminators.adopt(discriminators)
    x = centres[2:3]
    assert int(stack.routing_errors(x).argmin()) == 2
    copied = copy.deepcopy(stack)
    with torch.no_grad():
        discriminators[2].linears[-1].bias.add_(5.0)  # an in-place write into the shared storage
    errors, bounds = stack.scores(x)
    assert bool(((errors - alone(discriminators, x)).abs() <= bounds).all())
    assert int(stack.routing_errors(x).argmin()) != 2
    assert copied._cache is None, "a copy must not carry the kernel's addresses of the original"


def test_without_a_compiler_scoring_stays_with_torch(
    tmp_path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("CLARE_NATIVE_DIR", str(tmp_path / "none"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with caplog.at_level(logging.WARNING, logger="clare.continual.native"):
        assert native.kernel() is None
    assert "no C compiler" in caplog.text
    discriminators, centres = trained_discriminators(3, seed=9)
    stack = StackedDiscriminators.adopt(discriminators)
    assert stack._constants().kernel is None
    x = centres[0:1]
    errors, bounds = stack.scores(x)
    assert bool(((errors - alone(discriminators, x)).abs() <= bounds).all())
    assert int(stack.routing_errors(x).argmin()) == 0


def test_a_failing_build_is_logged_and_leaves_nothing_half_written(
    tmp_path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    fake = tmp_path / "broken-cc"
    fake.write_text(
        "#!/bin/sh\n[ \"$1\" = --version ] && echo 'broken 1.0' && exit 0\necho 'cc: error' >&2; exit 1\n"
    )
    fake.chmod(0o755)
    monkeypatch.setenv("CLARE_NATIVE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(fake))
    with caplog.at_level(logging.WARNING, logger="clare.continual.native"):
        assert native.kernel() is None
    assert "no native kernel" in caplog.text and "cc: error" in caplog.text
    assert list((tmp_path / "cache").iterdir()) == []


def test_the_build_is_cached_per_directory_and_off_with_clare_native_0(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CLARE_NATIVE_DIR", str(tmp_path))
    library = native.kernel()
    assert library is not None
    built = list(tmp_path.iterdir())
    assert len(built) == 1 and built[0].suffix == ".so"
    assert built[0].stat().st_mode & 0o777 == 0o755, "another user (the image's) must be able to load it"
    native._loaded.clear()
    stamp = built[0].stat().st_mtime_ns
    assert native.kernel() is not None
    assert built[0].stat().st_mtime_ns == stamp, "a built kernel is loaded again, not rebuilt"
    monkeypatch.setenv("CLARE_NATIVE", "0")
    assert native.kernel() is None


def test_candidate_counts_match_the_certificate_at_its_edge() -> None:
    """Twins perturbed from 1e-6 to 1e-3 put some errors just beyond the smallest error plus its bound
    but within their own bound of it: those stay candidates, as ``certify`` counts them."""
    twins = bias_twins(32, torch.logspace(-6, -3, 7).tolist(), seed=11)
    stack = StackedDiscriminators.adopt(twins)
    rows = torch.randn(300, 32)
    at_edge = 0
    for i in range(rows.shape[0]):
        errors, bounds, candidates, _ = kernel_scores(stack, rows[i : i + 1], [len(twins)])
        ceiling = (errors + bounds).amin(0)
        assert candidates == [int(((errors - bounds) <= ceiling).sum())]
        at_edge += int(((errors > ceiling) & (errors - bounds <= ceiling)).any())
    assert at_edge > 0, "no error at the certificate's edge: no test"


def test_a_portable_build_loads_without_a_compiler_on_a_cpu_that_runs_it(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The image's case: built for x86-64-v3 where a compiler is, loaded where none is."""
    if not native._runs_here("x86-64-v3"):
        pytest.skip("this CPU does not run x86-64-v3 code")
    monkeypatch.setenv("CLARE_NATIVE_DIR", str(tmp_path))
    monkeypatch.setenv("CLARE_NATIVE_MARCH", "x86-64-v3")
    assert native.kernel() is not None
    assert [p.name.split("-")[1:4] for p in tmp_path.iterdir()] == [["x86", "64", "v3"]]
    native._loaded.clear()
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    library = native.kernel()
    assert library is not None
    discriminators, centres = trained_discriminators(3, seed=10)
    stack = StackedDiscriminators.adopt(discriminators)
    assert_kernel_agrees(stack, centres + 0.1)


@pytest.mark.parametrize(
    "target,cpu,message",
    [("x86-64-v3", "flags\t\t: fpu sse sse2", "lacks instructions"), ("pentium-pro", "", "expected native")],
)
def test_a_target_this_cpu_cannot_run_is_refused(
    tmp_path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    target: str,
    cpu: str,
    message: str,
) -> None:
    monkeypatch.setenv("CLARE_NATIVE_DIR", str(tmp_path))
    monkeypatch.setenv("CLARE_NATIVE_MARCH", target)
    monkeypatch.setattr(native, "_cpu", lambda: cpu)
    with caplog.at_level(logging.WARNING, logger="clare.continual.native"):
        assert native.kernel() is None
    assert message in caplog.text
    assert list(tmp_path.iterdir()) == []


def prefix_sharing_rows(width: int, seed: int) -> list[torch.Tensor]:
    """Rows as a robot's episodes send them: an instruction part that repeats, a state part that does
    not; then a new instruction, a repeated row, and prefixes of every length."""
    generator = torch.Generator().manual_seed(seed)
    instruction = torch.randn(width // 2, generator=generator)
    rows = [torch.cat([instruction, torch.randn(width - width // 2, generator=generator)]) for _ in range(3)]
    rows.append(rows[-1].clone())  # the same row again
    other = torch.randn(width // 2, generator=generator)
    rows += [torch.cat([other, torch.randn(width - width // 2, generator=generator)]) for _ in range(2)]
    for cut in (
        width - 1,
        0,
        width // 3,
        7,
        9,
        width,
    ):  # shares the first ``cut`` entries with the row before
        row = rows[-1].clone()
        cut = min(cut, width)
        row[cut:] = torch.randn(width - cut, generator=generator)
        rows.append(row)
    return [r[None] for r in rows]


@pytest.mark.parametrize("width", [512, 13, 8, 40])
def test_the_cache_of_a_shared_prefix_gives_the_uncached_results_bit_for_bit(width: int) -> None:
    torch.manual_seed(width)
    stack = StackedDiscriminators.adopt([Discriminator(width, (16, 4, 16)) for _ in range(7)])
    kernel = stack._constants().kernel
    assert kernel is not None
    ends = native.segment_ends([7])
    reused = 0
    for x in prefix_sharing_rows(width, seed=width):
        before = int(kernel.cache[2][0])
        cached = kernel(x, ends)
        reused += int(before > 0 and int(kernel.cache[2][0]) >= before)
        plain = kernel(x, ends, cached=False)
        assert torch.equal(cached[0], plain[0]) and torch.equal(cached[1], plain[1]) and cached[2] == plain[2]
        assert bool(((cached[0] - alone(stack.members, x)).abs() <= cached[1]).all())
    assert reused > 0, "no row reused a cached prefix: no test"


def test_threads_sharing_a_stack_get_the_uncached_results() -> None:
    torch.manual_seed(5)
    stack = StackedDiscriminators.adopt([Discriminator(64, (16, 4, 16)) for _ in range(40)])
    kernel = stack._constants().kernel
    assert kernel is not None
    ends = native.segment_ends([40])
    rows = [x for seed in range(4) for x in prefix_sharing_rows(64, seed)]
    expected = [kernel(x, ends, cached=False)[0] for x in rows]
    failures: list[int] = []

    def work(offset: int) -> None:
        for turn in range(200):
            i = (offset + turn) % len(rows)
            if not torch.equal(kernel(rows[i], ends)[0], expected[i]):
                failures.append(i)

    threads = [threading.Thread(target=work, args=(k * 5,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert failures == []
