"""The torch device a worker trains and evaluates on, from ``CLARE_WORKER_DEVICE`` / ``--device``.

``auto`` takes the GPU where torch sees one, so the same command runs on a GPU machine and a CPU
machine; naming ``cuda`` on a machine without one is an error at start-up, not a silent CPU run.
"""

from __future__ import annotations

import torch


class DeviceUnavailable(RuntimeError):
    """The configured device does not exist on this machine."""


def resolve_device(name: str) -> torch.device:
    """``auto`` -> ``cuda`` when available, else ``cpu``; ``cpu`` / ``cuda[:N]`` checked to exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceUnavailable(f"device {name!r}: torch sees no CUDA device on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise DeviceUnavailable(
                f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    elif device.type != "cpu":
        raise DeviceUnavailable(f"device {name!r}: a worker runs on cpu or cuda[:N]")
    return device


def describe(device: torch.device) -> str:
    """The device as the worker's start-up log names it, with the GPU's model."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)
