"""A policy's version 0 built by clare.continual.checkpoint: a new base is reproducible by its seed
and leaves torch's generator alone; an imported one is a CLARE base kept as it is, or a plain policy
wrapped with the configuration asked for only then; a checkpoint that does not load writes nothing."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors import SafetensorError

from clare.continual import ClareConfig, ClarePolicy, load_version, save_base
from clare.continual.checkpoint import CLARE_NAME, import_base, new_base
from clare.policy import PolicyConfig
from tests.test_service_support import STATE_SCHEMA, TINY


def _config() -> PolicyConfig:
    return PolicyConfig.preset("tiny", STATE_SCHEMA, **TINY)


def _same_weights(a: ClarePolicy, b: ClarePolicy) -> bool:
    left, right = a.state_dict(), b.state_dict()
    return left.keys() == right.keys() and all(torch.equal(left[k], right[k]) for k in left)


def test_a_new_base_is_the_same_for_one_seed_and_leaves_the_global_generator_alone() -> None:
    clare = ClareConfig.preset("small")
    torch.manual_seed(123)
    expected_draw = torch.rand(3)
    torch.manual_seed(123)
    first = new_base(_config(), clare, seed=4)
    assert torch.equal(torch.rand(3), expected_draw)
    assert first.num_stages == 0 and first.config == clare
    assert _same_weights(first, new_base(_config(), clare, seed=4))
    assert not _same_weights(first, new_base(_config(), clare, seed=5))


def test_import_keeps_a_clare_base_and_wraps_a_plain_policy(tmp_path: Path) -> None:
    clare = ClareConfig.preset("small", adapter_width=8)
    base = new_base(_config(), clare, seed=1)
    save_base(base, tmp_path / "clare-base")
    asked: list[bool] = []

    def wrap() -> ClareConfig:
        asked.append(True)
        return ClareConfig.preset("small")

    kept = import_base(tmp_path / "clare-base", tmp_path / "kept", wrap)
    assert asked == [] and kept.config == clare and _same_weights(kept, base)
    assert (tmp_path / "kept" / CLARE_NAME).is_file()

    base.base.save_pretrained(tmp_path / "plain")
    wrapped = import_base(tmp_path / "plain", tmp_path / "wrapped", wrap)
    assert asked == [True] and wrapped.config == ClareConfig.preset("small")
    reloaded = load_version(tmp_path / "wrapped", [])
    assert reloaded.config == wrapped.config and _same_weights(reloaded, wrapped)


def test_a_checkpoint_that_does_not_load_writes_nothing(tmp_path: Path) -> None:
    new_base(_config(), ClareConfig.preset("small"), seed=0).base.save_pretrained(tmp_path / "plain")
    (tmp_path / "plain" / "model.safetensors").write_bytes(b"not weights")
    with pytest.raises(SafetensorError):
        import_base(tmp_path / "plain", tmp_path / "out", lambda: ClareConfig.preset("small"))
    assert not (tmp_path / "out").exists()
