"""FlowMatchingPolicy: frozen encoders, linear projections, a DiT decoder with AdaLN, flow matching.

The observation is encoded once per chunk (encoders, per-feature projections, and the global
conditioning vector); the Euler loop then only runs the decoder. Every expandable layer is a plain
``nn.Linear`` submodule called through its attribute, so a wrapper set with ``set_submodule`` (CLARE's
adapters) takes effect everywhere it is used.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from clare.data.schema import ACTION, STATE, TASK
from clare.policy.configuration import CONFIG_NAME, PolicyConfig
from clare.policy.normalize import NormalizationStats, Normalizer, floored_state_std
from clare.policy.text import build_text_encoder, resolve_text_encoder
from clare.policy.vision import build_vision_encoder
from clare.staging import make_readable

WEIGHTS_NAME = "model.safetensors"
FORMAT_VERSION = 1

Batch = Mapping[str, Any]


class Sampling(TypedDict, total=False):
    """How ``predict_action_chunk`` draws a chunk, for a wrapper that forwards its keywords."""

    seed: int | None
    generator: torch.Generator | None
    num_inference_steps: int | None
    seeds: Sequence[int | None] | None


@dataclass
class ObservationEncoding:
    """An observation encoded once per chunk: the global conditioning and (DiT-EncDec) the memory."""

    cond: torch.Tensor  # (B, d)
    memory: torch.Tensor | None = None  # (B, N, d) encoder output, DiT-EncDec only


class Attention(nn.Module):
    """Multi-head attention on scaled_dot_product_attention: one code path in train and eval mode,
    unlike nn.MultiheadAttention's fast path, so a reloaded model computes bit-identical outputs."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.heads, d // self.heads).transpose(1, 2)
        k, v = (
            self.kv(context).view(b, context.shape[1], 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        )
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.dropout(F.gelu(self.fc1(x))))


class EncoderLayer(nn.Module):
    """Pre-norm transformer layer over observation tokens (DiT-EncDec)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, int(dim * mlp_ratio), dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h)
        return x + self.ffn(self.norm2(x))


class DiTBlock(nn.Module):
    """DiT block with adaLN-Zero: the conditioning sets shift, scale and gate of both sub-layers.

    With ``cross_attention`` (DiT-EncDec) a cross-attention sub-layer reads the encoder memory.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float, cross_attention: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ffn = FeedForward(dim, int(dim * mlp_ratio), dropout)
        self.adaln = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.adaln.weight)
        nn.init.zeros_(self.adaln.bias)
        if cross_attention:
            self.norm_cross = nn.LayerNorm(dim)
            self.cross_attn = Attention(dim, heads, dropout)

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """The AdaLN output (..., 6d) for conditioning (..., d): shift, scale and gate of both sub-layers."""
        return self.adaln(F.silu(cond))

    def forward(self, x: torch.Tensor, modulation: torch.Tensor, memory: torch.Tensor | None) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = modulation.unsqueeze(1).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        x = x + gate1 * self.attn(h, h)
        if memory is not None:
            x = x + self.cross_attn(self.norm_cross(x), memory)
        h = self.norm2(x) * (1 + scale2) + shift2
        return x + gate2 * self.ffn(h)


class Decoder(nn.Module):
    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        d, horizon, action_dim = config.dim, config.chunk_size, config.schema.action_dim
        cross = config.architecture == "dit_encdec"
        self.action_in = nn.Linear(action_dim, d)
        self.pos = nn.Parameter(torch.randn(1, horizon, d) * 0.02)
        self.blocks = nn.ModuleList(
            DiTBlock(d, config.num_heads, config.mlp_ratio, config.dropout, cross)
            for _ in range(config.num_layers)
        )
        self.norm_out = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, action_dim)

    def modulations(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """Every block's AdaLN output for ``cond`` (B, d), or (B, K, d) for K integration steps at once."""
        return [block.modulation(cond) for block in self.blocks]

    def forward(
        self, noisy: torch.Tensor, modulations: list[torch.Tensor], memory: torch.Tensor | None
    ) -> torch.Tensor:
        x = self.action_in(noisy) + self.pos
        for block, modulation in zip(self.blocks, modulations, strict=True):
            x = block(x, modulation, memory)
        return self.action_out(self.norm_out(x))


class TimeEmbedding(nn.Module):
    """Sinusoidal embedding of the flow time s in [0, 1], then an MLP."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(
            -math.log(10_000.0) * torch.arange(half, device=s.device, dtype=torch.float32) / half
        )
        angles = (s.float() * 1000.0)[:, None] * freqs[None, :]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


class FlowMatchingPolicy(nn.Module):
    """The base VLA (paper Sec. IV-A): conditional flow matching over action chunks (Eq. 1)."""

    def __init__(self, config: PolicyConfig, stats: NormalizationStats | None = None) -> None:
        super().__init__()
        schema = config.schema
        config = config.replace(text_encoder=resolve_text_encoder(config.text_encoder))
        self.config = config
        d = config.dim
        self.normalizer = Normalizer(
            stats or NormalizationStats.identity(schema.state_dim, schema.action_dim), config.std_floor
        )
        self.text_encoder = build_text_encoder(config.text_encoder, config.text_dim)
        self.cameras = schema.camera_names
        self.vision_encoder = (
            build_vision_encoder(config.vision_encoder, config.cnn_channels, config.vision_backbone_path)
            if self.cameras
            else None
        )
        if self.vision_encoder is not None and (
            config.vision_frozen or config.vision_encoder == "pretrained"
        ):
            self.vision_encoder.requires_grad_(False)
        if self.cameras:
            self.proj_images = nn.ModuleDict(
                {cam: nn.Linear(self.vision_encoder.out_dim, d) for cam in self.cameras}
            )
        if self.text_encoder is not None:
            self.proj_text = nn.Linear(self.text_encoder.dim, d)
        self.proj_state = nn.Linear(schema.state_dim, d)
        self.num_tokens = len(self.cameras) + (self.text_encoder is not None) + 1
        self.proj_cond = nn.Linear(self.num_tokens * d, d)
        self.time_embedding = TimeEmbedding(d)
        if config.architecture == "dit_encdec":
            self.token_type = nn.Parameter(torch.randn(1, self.num_tokens, d) * 0.02)
            self.encoder = nn.ModuleDict(
                {
                    "layers": nn.ModuleList(
                        EncoderLayer(d, config.num_heads, config.mlp_ratio, config.dropout)
                        for _ in range(config.num_encoder_layers)
                    ),
                    "norm": nn.LayerNorm(d),
                }
            )
        self.decoder = Decoder(config)
        self._queue: deque[torch.Tensor] = deque()

    def step_batched_layers(self) -> list[str]:
        """Modules that ``predict_action_chunk`` calls once per chunk with the integration steps as
        axis 1 of their input (B, K, d): the AdaLN modulations, whose inputs do not depend on the
        noisy actions. Training calls them on (B, d)."""
        return [f"decoder.blocks.{i}.adaln" for i in range(self.config.num_layers)]

    def freeze_vision_encoder(self) -> None:
        """End of pre-training: the CNN stops learning and the saved config says so."""
        if self.vision_encoder is not None:
            self.vision_encoder.requires_grad_(False)
            for parameter in self.vision_encoder.parameters():
                parameter.grad = None
        self.config = self.config.replace(vision_frozen=True)

    # ----------------------------------------------------------------- observation
    def _check_batch(self, batch: Batch) -> int:
        if STATE not in batch:
            raise ValueError(f"batch is missing {STATE!r}")
        state = torch.as_tensor(batch[STATE])
        if state.ndim != 2 or state.shape[1] != self.config.schema.state_dim:
            raise ValueError(f"{STATE} must be (B, {self.config.schema.state_dim}), got {tuple(state.shape)}")
        size = state.shape[0]
        for cam in self.cameras:
            key = self.config.schema.image_key(cam)
            if key not in batch:
                raise ValueError(f"batch is missing camera {key!r}")
            h, w = self.config.schema.cameras[cam]
            image = batch[key]
            if tuple(image.shape) != (size, h, w, 3):
                raise ValueError(f"{key} must be ({size}, {h}, {w}, 3) uint8, got {tuple(image.shape)}")
        if self.text_encoder is not None:
            tasks = batch.get(TASK)
            if tasks is None or isinstance(tasks, str) or len(tasks) != size:
                raise ValueError(f"batch needs {TASK!r}: a list of {size} instruction strings")
        return size

    def _device(self) -> torch.device:
        return self.decoder.action_out.weight.device

    def encode_observation(self, batch: Batch) -> ObservationEncoding:
        """Encoders, projections and the global conditioning vector, once per observation."""
        self._check_batch(batch)
        device = self._device()
        tokens = []
        if self.cameras:
            frozen = not any(p.requires_grad for p in self.vision_encoder.parameters())
            for cam in self.cameras:
                images = torch.as_tensor(batch[self.config.schema.image_key(cam)]).to(device)
                with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen):
                    feature = self.vision_encoder(images)
                tokens.append(self.proj_images[cam](feature))
        if self.text_encoder is not None:
            text = self.text_encoder.encode(list(batch[TASK])).to(device)
            tokens.append(self.proj_text(text))
        state = torch.as_tensor(batch[STATE], dtype=torch.float32).to(device)
        tokens.append(self.proj_state(self.normalizer.state(state)))
        cond = self.proj_cond(torch.cat(tokens, dim=-1))
        memory = None
        if self.config.architecture == "dit_encdec":
            x = torch.stack(tokens, dim=1) + self.token_type
            for layer in self.encoder["layers"]:
                x = layer(x)
            memory = self.encoder["norm"](x)
        return ObservationEncoding(cond=cond, memory=memory)

    def velocity(self, noisy: torch.Tensor, s: torch.Tensor, obs: ObservationEncoding) -> torch.Tensor:
        """The learned vector field v(A^s, o, s) in normalised action units."""
        modulations = self.decoder.modulations(obs.cond + self.time_embedding(s))
        return self.decoder(noisy, modulations, obs.memory)

    # ----------------------------------------------------------------- training
    def forward(
        self, batch: Batch, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Conditional flow-matching loss (Eq. 1), ignoring padded chunk steps."""
        if ACTION not in batch:
            raise ValueError(f"training batch is missing {ACTION!r}")
        device = self._device()
        target = self.normalizer.action(torch.as_tensor(batch[ACTION], dtype=torch.float32).to(device))
        size = self._check_batch(batch)
        expected = (size, self.config.chunk_size, self.config.schema.action_dim)
        if tuple(target.shape) != expected:
            raise ValueError(f"{ACTION} must be {expected}, got {tuple(target.shape)}")
        obs = self.encode_observation(batch)
        # drawn where the generator lives (the training loops keep theirs on the CPU), so a seed gives
        # the same noise on every device and a saved generator state resumes it exactly
        where = generator.device if generator is not None else target.device
        noise = torch.randn(target.shape, generator=generator, device=where).to(target.device)
        s = torch.rand(size, generator=generator, device=where).to(target.device)
        noisy = (1 - s)[:, None, None] * noise + s[:, None, None] * target
        error = (self.velocity(noisy, s, obs) - (target - noise)).pow(2).mean(-1)
        is_pad = batch.get("action_is_pad")
        if is_pad is None:
            loss = error.mean()
        else:
            keep = (~torch.as_tensor(is_pad, dtype=torch.bool).to(device)).float()
            loss = (error * keep).sum() / keep.sum().clamp_min(1.0)
        return loss, {"loss": float(loss.detach())}

    # ----------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: Batch,
        *,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
        seeds: Sequence[int | None] | None = None,
    ) -> torch.Tensor:
        """Euler integration of the vector field from CPU-seeded noise; (B, H, A) in dataset units.

        ``seeds`` (one per sample, instead of ``seed``/``generator``) draws each sample's noise from its
        own seed, exactly as a call on that sample alone with ``seed`` would: a server batching several
        robots' requests then answers each as if it had been alone (None: a fresh random seed)."""
        size = self._check_batch(batch)
        steps = num_inference_steps or self.config.num_inference_steps
        if steps <= 0:
            raise ValueError(f"num_inference_steps must be positive, got {steps}")
        device = self._device()
        obs = self.encode_observation(batch)
        shape = (size, self.config.chunk_size, self.config.schema.action_dim)
        x = initial_noise(shape, seed=seed, generator=generator, seeds=seeds).to(device)
        dt = 1.0 / steps
        # The conditioning of every step is known before the loop, so each AdaLN module runs once
        # per chunk on all K steps (reading its weights once, not K times).
        times = self.time_embedding(torch.tensor([k * dt for k in range(steps)], device=device))
        modulations = self.decoder.modulations(obs.cond[:, None, :] + times[None])  # (B, K, 6d) each
        for k in range(steps):
            x = x + dt * self.decoder(x, [m[:, k] for m in modulations], obs.memory)
        return self.normalizer.unaction(x).float()

    @torch.no_grad()
    def select_action(self, batch: Batch, *, seed: int | None = None) -> torch.Tensor:
        """One action (B, A) per call; a new chunk is predicted when the queue of n_action_steps runs out."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch, seed=seed)
            self._queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        return self._queue.popleft()

    def reset(self) -> None:
        """Forget queued actions (call at the start of each episode)."""
        self._queue.clear()

    # ----------------------------------------------------------------- checkpoints
    def checkpoint_state(self) -> dict[str, torch.Tensor]:
        """The tensors a checkpoint holds: all but a pretrained backbone, which loads from its path."""
        state = self.state_dict()
        if self.config.vision_encoder == "pretrained":
            state = {k: v for k, v in state.items() if not k.startswith("vision_encoder.")}
        return {k: v.detach().cpu().contiguous() for k, v in state.items()}

    @torch.no_grad()
    def floor_state_std(self) -> int:
        """Floor the stored state std at ``STATE_STD_FLOOR`` without changing what the policy computes,
        and return how many dimensions changed.

        ``proj_state`` is the only reader of the normalised state, so scaling its weight's column d by
        new_std_d / std_d keeps ``proj_state(normalizer.state(x))`` the same function of the raw state:
        what a checkpoint pre-trained before the floor learned is kept, and its normalised inputs move
        by at most 1 / STATE_STD_FLOOR per unit. Only for a base policy: a CLARE stage's adapters and
        discriminators on ``proj_state`` read the normalised state in its old scale."""
        stats = self.normalizer.stats
        floored = floored_state_std(stats.state_std)
        ratio = torch.as_tensor(floored / stats.state_std, dtype=self.proj_state.weight.dtype)
        self.proj_state.weight.mul_(ratio.to(self.proj_state.weight.device))
        stats.state_std = floored
        self.normalizer.state_std.copy_(torch.as_tensor(floored).clamp_min(self.config.std_floor))
        return int((ratio != 1).sum())

    def manifest(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "schema": self.config.schema.to_dict(),
            "normalization": self.normalizer.stats.to_dict(),
        }

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write model.safetensors and config.json; each file appears complete or not at all."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        _atomic_write(directory / WEIGHTS_NAME, lambda path: save_file(self.checkpoint_state(), str(path)))
        manifest = json.dumps(self.manifest(), indent=2, sort_keys=True)
        _atomic_write(directory / CONFIG_NAME, lambda path: path.write_text(manifest))
        return directory

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, map_location: str | torch.device = "cpu"
    ) -> FlowMatchingPolicy:
        directory = Path(directory)
        config_path, weights_path = directory / CONFIG_NAME, directory / WEIGHTS_NAME
        for path in (config_path, weights_path):
            if not path.is_file():
                raise FileNotFoundError(f"not a saved policy: {path} is missing")
        manifest = json.loads(config_path.read_text())
        if manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{config_path}: unsupported format_version {manifest.get('format_version')!r}")
        config = PolicyConfig.from_dict(manifest["config"])
        policy = cls(config, NormalizationStats.from_dict(manifest["normalization"]))
        state = load_file(str(weights_path))
        expected = set(policy.checkpoint_state())
        missing, unexpected = expected - set(state), set(state) - expected
        if missing or unexpected:
            raise ValueError(
                f"{weights_path} does not match its config: missing {sorted(missing)[:5]}, "
                f"unexpected {sorted(unexpected)[:5]}"
            )
        policy.load_state_dict(state, strict=config.vision_encoder != "pretrained")
        return policy.to(map_location).eval()

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


def _seeded(seed: int | None) -> torch.Generator:
    generator = torch.Generator(device="cpu")
    if seed is None:
        generator.seed()
    else:
        generator.manual_seed(int(seed))
    return generator


def initial_noise(
    shape: tuple[int, int, int],
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    seeds: Sequence[int | None] | None = None,
) -> torch.Tensor:
    """The flow's starting point (B, H, A), drawn on the CPU so a seed means the same noise on every
    device: from ``generator``, or one generator seeded by ``seed`` for the whole batch, or with
    ``seeds`` one generator per sample, so sample i's noise is what a batch of one with ``seeds[i]``
    gets whatever else shares its batch."""
    if seeds is None:
        return torch.randn(shape, generator=generator or _seeded(seed), device="cpu")
    if seed is not None or generator is not None:
        raise ValueError("pass seeds (one per sample) or seed/generator, not both")
    if len(seeds) != shape[0]:
        raise ValueError(f"seeds must hold one seed per sample ({shape[0]}), got {len(seeds)}")
    return torch.cat([torch.randn((1, *shape[1:]), generator=_seeded(s), device="cpu") for s in seeds])


def _atomic_write(target: Path, write: Any) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        make_readable(Path(tmp))
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
