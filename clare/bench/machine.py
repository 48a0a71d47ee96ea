"""Which kind of CPU ran a part of a benchmark run, since paired episodes are bit-identical on one kind only.

Paired evaluation fixes every episode's seeds, so on one machine a model that did not change replays its
episodes exactly. Across kinds of CPU it need not: torch's matrix kernels (oneDNN, MKL) choose their
instructions by what the CPU offers, and the last bits of a forward pass change with them. On the twins
base, the 50 seed-0 zero-shot episodes of drawer-open have one digest under AVX-512 and another with the
kernels held to AVX2, at the same success rate (docs/results/README.md). A run that spans sittings can
change machine between stages; recording the machine with each stage tells such a change from the
model's own.
"""

from __future__ import annotations

import functools
import hashlib
import json
import platform
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

# The CPU features that decide which matrix kernels torch's libraries run.
VECTOR_FLAGS = (
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "amx_tile",
    "amx_bf16",
)
CPUINFO = Path("/proc/cpuinfo")


@dataclass(frozen=True)
class Machine:
    """A kind of CPU as the kernels see it: its model name, torch's kernel level, its vector features."""

    cpu: str
    capability: str
    flags: tuple[str, ...]

    @property
    def key(self) -> str:
        """A short name for this kind: equal keys, the same kernels."""
        return hashlib.sha256(json.dumps(asdict(self)).encode()).hexdigest()[:8]

    def to_dict(self) -> dict[str, str | list[str]]:
        return {"key": self.key, "cpu": self.cpu, "capability": self.capability, "flags": list(self.flags)}


def read_machine(cpuinfo: str, capability: str) -> Machine:
    """The machine that ``cpuinfo`` (the text of /proc/cpuinfo) describes, its first CPU's entries."""
    model, flags = "", set[str]()
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        name = name.strip()
        if name == "model name" and not model:
            model = value.strip()
        elif name == "flags" and not flags:
            flags = set(value.split())
    cpu = model or platform.processor() or platform.machine()
    return Machine(cpu, capability, tuple(flag for flag in VECTOR_FLAGS if flag in flags))


@functools.cache
def this_machine() -> Machine:
    """The machine this process runs on."""
    text = CPUINFO.read_text(errors="replace") if CPUINFO.exists() else ""
    return read_machine(text, torch.backends.cpu.get_cpu_capability())
