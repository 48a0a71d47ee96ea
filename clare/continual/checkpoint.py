"""Checkpoints: the base once, then each stage's new tensors only; version n = base + stages 1..n.

A stage directory holds ``stage.safetensors`` (its new adapters, its discriminators with their
running statistics, under the names ClarePolicy's state dict gives them) and ``manifest.json``
(which layers expanded and the link of each new discriminator). Directories are written beside
their target and renamed into place, so a reader never sees half a checkpoint.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from clare.continual.config import ClareConfig
from clare.continual.errors import CheckpointError
from clare.continual.expansion import LayerDecisionPlan
from clare.continual.export import EXPORT_NAME, check_export
from clare.continual.policy import ClarePolicy
from clare.staging import staged_directory

if TYPE_CHECKING:
    from clare.policy.configuration import PolicyConfig

FORMAT_VERSION = 1
CLARE_NAME = "clare.json"
STAGE_WEIGHTS = "stage.safetensors"
STAGE_MANIFEST = "manifest.json"
# Tensors a stage saved before they were recorded may lack: a discriminator's input mean (stages of
# older releases load with it unrecorded, and novelty falls back to the reconstruction error).
OPTIONAL_TENSORS = ("input_mean", "input_count")


def _optional(key: str) -> bool:
    return key.rsplit(".", 1)[-1] in OPTIONAL_TENSORS


def _write_directory(target: Path, write: Callable[[Path], None]) -> Path:
    target = Path(target)
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise CheckpointError(f"{target} already exists and is not empty; checkpoints are never overwritten")
    with staged_directory(target) as staging:
        write(staging)
    return target


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"not a CLARE checkpoint: {path} is missing")
    data = json.loads(path.read_text())
    if data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: unsupported format_version {data.get('format_version')!r}")
    return data


def save_base(model: ClarePolicy, directory: str | Path) -> Path:
    """The frozen base (its own save_pretrained format) plus the CLARE configuration and layer list."""
    if model.num_stages:
        raise CheckpointError("save_base takes the model before its first stage; save stages with save_stage")

    def write(staging: Path) -> None:
        model.base.save_pretrained(staging)
        manifest = {
            "format_version": FORMAT_VERSION,
            "config": model.config.to_dict(),
            "layers": model.layer_names,
        }
        (staging / CLARE_NAME).write_text(json.dumps(manifest, indent=2))

    return _write_directory(Path(directory), write)


def save_stage(model: ClarePolicy, stage: int, directory: str | Path) -> Path:
    """Only stage ``stage``'s new tensors and its manifest."""
    if not 1 <= stage <= model.num_stages:
        raise CheckpointError(f"stage {stage} does not exist (the model has {model.num_stages} stages)")
    # copies: a routed model's discriminator tensors are views into its layers' stacks; the stage's
    # own modules only (the whole model's state dict grows with every stage)
    tensors = {
        f"{path}.{k}": v.detach().to("cpu", copy=True).contiguous()
        for path, module in model.stage_modules(stage).items()
        for k, v in module.state_dict().items()
    }
    layers = {}
    for layer in model.expandable():
        layers[layer.name] = {
            "expanded": bool(layer.adapters_of_stage(stage)),
            "link": layer.link_of(stage),
            "discriminator": stage - 1,
        }
    manifest = {
        "format_version": FORMAT_VERSION,
        "stage": stage,
        "config": model.config.to_dict(),
        "layers": layers,
    }

    def write(staging: Path) -> None:
        save_file(tensors, str(staging / STAGE_WEIGHTS))
        (staging / STAGE_MANIFEST).write_text(json.dumps(manifest, indent=2))

    return _write_directory(Path(directory), write)


def _load_stage(model: ClarePolicy, directory: Path) -> None:
    manifest = _read_json(directory / STAGE_MANIFEST)
    stage = model.num_stages + 1
    if manifest.get("stage") != stage:
        raise CheckpointError(
            f"{directory} holds stage {manifest.get('stage')}, but stage {stage} comes next"
        )
    structure = ClareConfig.from_dict(manifest["config"]).structure()
    if structure != model.config.structure():
        raise CheckpointError(
            f"{directory} was made with modules {structure}, the model has {model.config.structure()}"
        )
    layers = manifest.get("layers", {})
    if list(layers) != model.layer_names:
        raise CheckpointError(f"{directory} is for layers {list(layers)}, the model has {model.layer_names}")
    weights = directory / STAGE_WEIGHTS
    if not weights.is_file():
        raise CheckpointError(f"not a CLARE stage: {weights} is missing")
    plans = {
        name: LayerDecisionPlan(bool(v["expanded"]), int(v["link"]), "checkpoint")
        for name, v in layers.items()
    }
    model.grow(stage, plans)
    try:
        tensors = load_file(str(weights))
        # only the stage's own modules: the whole model's state dict grows with every stage, and
        # reading it per stage would make loading version n cost n^2
        modules = model.stage_modules(stage)
        expected = {f"{path}.{k}" for path, module in modules.items() for k in module.state_dict()}
        missing, unexpected = expected - set(tensors), set(tensors) - expected
        missing = {k for k in missing if not _optional(k)}
        if missing or unexpected:
            raise CheckpointError(
                f"{weights} does not match its manifest: missing {sorted(missing)[:5]}, "
                f"unexpected {sorted(unexpected)[:5]}"
            )
        for path, module in modules.items():
            start = len(path) + 1
            own = module.state_dict()
            state = {
                k[start:]: v.to(own[k[start:]].device, own[k[start:]].dtype)
                for k, v in tensors.items()
                if k.startswith(f"{path}.")
            }
            for key, own_value in own.items():
                if _optional(key):
                    state.setdefault(key, own_value)
            # the file's tensors become the parameters (a copy would hold the stage twice until freed)
            module.load_state_dict(state, assign=True)
    except BaseException:
        model.shrink(stage)
        raise


def load_stages(model: ClarePolicy, stage_dirs: Sequence[str | Path]) -> ClarePolicy:
    """Add the stages in ``stage_dirs`` (the next ones, in order) to ``model``."""
    for directory in stage_dirs:
        _load_stage(model, Path(directory))
    return model


def _default_base_loader(directory: Path) -> nn.Module:
    from clare.policy.modeling import FlowMatchingPolicy

    return FlowMatchingPolicy.from_pretrained(directory)


def load_version(
    base_dir: str | Path,
    stage_dirs: Sequence[str | Path],
    base_loader: Callable[[Path], nn.Module] | None = None,
) -> ClarePolicy:
    """Model version n: the base from ``base_dir`` plus stages 1..n from ``stage_dirs``, in order."""
    base_dir = Path(base_dir)
    manifest = _read_json(base_dir / CLARE_NAME)
    base = (base_loader or _default_base_loader)(base_dir)
    model = ClarePolicy(base, ClareConfig.from_dict(manifest["config"]))
    if model.layer_names != manifest.get("layers"):
        raise CheckpointError(
            f"{base_dir}: the base's expandable layers differ from {manifest.get('layers')}"
        )
    return load_stages(model, stage_dirs).eval()


def new_base(config: PolicyConfig, clare: ClareConfig, *, seed: int = 0) -> ClarePolicy:
    """A new policy's version 0: a base freshly initialised from ``config`` and wrapped with ``clare``,
    seeded by ``seed`` without touching torch's global generator. Write it with ``save_base``."""
    from clare.policy.modeling import FlowMatchingPolicy

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ClarePolicy(FlowMatchingPolicy(config), clare)


def import_base(
    source: str | Path, directory: str | Path, wrap_config: Callable[[], ClareConfig]
) -> ClarePolicy:
    """Version 0 from a checkpoint directory, written at ``directory``: a CLARE base (``clare.json``
    beside the policy files) as it is, or a plain policy checkpoint (``save_pretrained``) wrapped with
    the configuration ``wrap_config()`` gives, asked for only then. Loaded completely either way, so a
    checkpoint that does not load raises here, before anything is written."""
    source = Path(source)
    if (source / CLARE_NAME).is_file():
        model = load_version(source, [])
        shutil.copytree(source, directory)
        return model
    from clare.policy.modeling import FlowMatchingPolicy

    model = ClarePolicy(FlowMatchingPolicy.from_pretrained(source), wrap_config())
    save_base(model, directory)
    return model


# ------------------------------------------------------------------------------- export archives
#
# The directory format (``export.json`` and the files it lists with their sha256) is
# clare.continual.export's, torch-free; reading one back means loading its version, here.


def read_export(source: str | Path) -> tuple[ClarePolicy, dict[str, Any]]:
    """The version an export holds, loaded completely, and its ``export.json``: ``source`` is the
    archive the service sends (.tar.gz, unpacked to a temporary directory first) or its directory.
    Raises CheckpointError when a file is missing or altered, or the version does not load."""
    import tempfile

    source = Path(source)
    if source.is_dir():
        return _read_export_directory(source)
    from clare.data.archive import safe_extract

    with tempfile.TemporaryDirectory(prefix="clare-export-") as scratch:
        root = safe_extract(source, Path(scratch) / "content")
        entries = [p for p in root.iterdir() if not p.name.startswith(".")]
        if not (root / EXPORT_NAME).is_file() and len(entries) == 1 and entries[0].is_dir():
            root = entries[0]
        return _read_export_directory(root)


def _read_export_directory(directory: Path) -> tuple[ClarePolicy, dict[str, Any]]:
    manifest = check_export(directory)
    version = manifest["version"]
    model = load_version(directory / "base", [directory / "stages" / str(i) for i in range(1, version + 1)])
    return model, manifest
