"""Vision encoders: a small CNN trained in pre-training and frozen after, or a local pretrained backbone.

Both take uint8 images (B, H, W, 3) and return one feature vector per image, so the policy does not
care which one it holds.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def images_to_float(images: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> normalised float (B, 3, H, W)."""
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be uint8 (B, H, W, 3), got {tuple(images.shape)} {images.dtype}")
    x = images.permute(0, 3, 1, 2).float().div_(255.0)
    return (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)


class SmallCNN(nn.Module):
    """Strided conv stack with GroupNorm (no batch statistics, so train and eval agree), then a 1x1
    conv that squeezes the channels, pooled to 4x4.

    Keeping a coarse 4x4 grid instead of a global average preserves where things are in the image,
    which manipulation needs. Squeezing to ``channels[-1] // 8`` channels first keeps the feature at a
    few hundred dimensions instead of thousands: the camera projection, and the adapters and
    discriminators CLARE grows on it, are sized by it, and at batch 1 their cost is reading weights.
    """

    grid = 4

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for i, ch in enumerate(channels):
            kernel = 5 if i == 0 else 3
            layers += [
                nn.Conv2d(in_ch, ch, kernel, stride=2, padding=kernel // 2),
                nn.GroupNorm(8, ch),
                nn.ReLU(),
            ]
            in_ch = ch
        squeezed = max(8, in_ch // 8)
        self.net = nn.Sequential(
            *layers, nn.Conv2d(in_ch, squeezed, 1), nn.AdaptiveAvgPool2d(self.grid), nn.Flatten()
        )
        self.out_dim = squeezed * self.grid * self.grid
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images_to_float(images, self.mean, self.std))


class PretrainedBackbone(nn.Module):
    """A vision model loaded with ``transformers`` from a local directory; never downloads, never trains.

    Works with ViT-style models (DINOv2, ViT), CLIP (its image tower) and conv nets; the feature is
    the pooled output when the model has one, else the mean over tokens or spatial positions.
    """

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        directory = Path(path)
        if not (directory / "config.json").is_file():
            raise FileNotFoundError(f"no pretrained vision backbone at {directory}: config.json is missing")
        try:
            from transformers import AutoConfig, AutoModel
        except ImportError as error:  # pragma: no cover - depends on the environment
            raise ImportError(
                "loading a pretrained vision backbone needs the 'transformers' package"
            ) from error
        config = AutoConfig.from_pretrained(directory, local_files_only=True)
        model = AutoModel.from_pretrained(directory, local_files_only=True)
        vision_config = getattr(config, "vision_config", None) or config
        self.model = model.eval().requires_grad_(False)
        size = getattr(vision_config, "image_size", 224)
        self.image_size = tuple(size) if isinstance(size, (list, tuple)) else (int(size), int(size))
        mean, std = IMAGENET_MEAN, IMAGENET_STD
        processor = directory / "preprocessor_config.json"
        if processor.is_file():
            data = json.loads(processor.read_text())
            mean, std = tuple(data.get("image_mean", mean)), tuple(data.get("image_std", std))
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32), persistent=False)
        with torch.no_grad():
            self.out_dim = int(self.forward(torch.zeros(1, *self.image_size, 3, dtype=torch.uint8)).shape[-1])

    def train(self, mode: bool = True) -> PretrainedBackbone:
        super().train(mode)
        self.model.eval()
        return self

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images_to_float(images, self.mean, self.std)
        if tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False)
        if hasattr(self.model, "get_image_features"):
            out = self.model.get_image_features(pixel_values=x)
            return out if isinstance(out, torch.Tensor) else out.pooler_output
        out = self.model(pixel_values=x)
        pooled = getattr(out, "pooler_output", None)
        if pooled is not None:
            return pooled.flatten(1)
        hidden = out.last_hidden_state
        return hidden.mean(dim=1) if hidden.ndim == 3 else hidden.flatten(2).mean(-1)


def build_vision_encoder(kind: str, channels: tuple[int, ...], backbone_path: str | None) -> nn.Module:
    if kind == "cnn":
        return SmallCNN(channels)
    if kind == "pretrained":
        if not backbone_path:
            raise ValueError("a pretrained vision encoder needs a local directory path")
        return PretrainedBackbone(backbone_path)
    raise ValueError(f"unknown vision encoder {kind!r}")
