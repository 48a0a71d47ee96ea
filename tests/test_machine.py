"""The kind of CPU a benchmark stage ran on, read from /proc/cpuinfo and torch's kernel level."""

from __future__ import annotations

import torch

from clare.bench.machine import Machine, read_machine, this_machine

CPUINFO = """processor\t: 0
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse2 avx avx2 fma f16c avx512f avx512_bf16 avx512_vnni sha_ni

processor\t: 1
model name\t: Something Else
flags\t\t: fpu sse2
"""


def test_the_first_cpu_names_the_machine_and_only_the_kernel_deciding_flags_count() -> None:
    machine = read_machine(CPUINFO, "AVX512")
    assert machine == Machine(
        "AMD EPYC 9R14", "AVX512", ("avx2", "fma", "f16c", "avx512f", "avx512_vnni", "avx512_bf16")
    )
    assert machine.to_dict() == {
        "key": machine.key,
        "cpu": "AMD EPYC 9R14",
        "capability": "AVX512",
        "flags": ["avx2", "fma", "f16c", "avx512f", "avx512_vnni", "avx512_bf16"],
    }


def test_machines_whose_kernels_may_differ_have_different_keys_and_equal_ones_the_same() -> None:
    machine = read_machine(CPUINFO, "AVX512")
    assert read_machine(CPUINFO, "AVX512").key == machine.key
    assert read_machine(CPUINFO, "AVX2").key != machine.key  # torch held to AVX2 kernels
    assert read_machine(CPUINFO.replace(" avx512_bf16", ""), "AVX512").key != machine.key
    assert read_machine(CPUINFO.replace("9R14", "7R13"), "AVX512").key != machine.key


def test_this_machine_reports_the_kernel_level_torch_runs() -> None:
    machine = this_machine()
    assert machine.capability == torch.backends.cpu.get_cpu_capability()
    assert machine.cpu and len(machine.key) == 8


def test_a_cpuinfo_without_model_or_flags_still_names_a_machine() -> None:
    machine = read_machine("", "DEFAULT")
    assert machine.cpu and machine.flags == ()
