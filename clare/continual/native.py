"""The batch-1 scoring kernel (``native/fused_scores.c``): compiled on first use, loaded with ctypes.

At batch 1 ``StackedDiscriminators.scores`` is about forty torch calls on (J, ...) tensors per stack,
and at hundreds of stages their fixed costs, not their arithmetic, are what routing adds to an act
beyond reading the panel (docs/results/routing_overhead.md). The kernel does the same computation for
one row in one call. It is compiled with the machine's C compiler (``$CC``, else ``cc``) into
``$CLARE_NATIVE_DIR`` (default ``~/.cache/clare/native``), once per source and target, and written
there atomically, so processes starting together share one build. The target is this CPU
(``-march=native``) unless ``CLARE_NATIVE_MARCH`` names a portable one (``x86-64-v2``, ``x86-64-v3``):
an image built without a compiler at run time ships such a build (docker/Dockerfile), which loads only
on a CPU that has the target's instructions. Where no build fits and none can be made, ``kernel()``
returns None with one warning in the log and scoring stays with torch, whose results agree within the
bound ``scores`` returns; ``CLARE_NATIVE=0`` turns the kernel off. A build with F16C and FMA also reads
a float16 copy of a large panel first (``Screen``), and the float32 panel only for the discriminators
that copy cannot rule out.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("native") / "fused_scores.c"
# no -ffast-math: the kernel must round as IEEE arithmetic does and keep NaN (the bound and the
# certificate rely on both); -fno-math-errno only lets sqrtf be one instruction
FLAGS = ("-O3", "-fno-math-errno", "-fPIC", "-shared")
# the portable targets, with the /proc/cpuinfo flags a CPU needs to run their code
PORTABLE = {
    "x86-64-v2": {"cx16", "lahf_lm", "popcnt", "sse4_1", "sse4_2", "ssse3"},
    "x86-64-v3": {"cx16", "lahf_lm", "popcnt", "sse4_1", "sse4_2", "ssse3", "avx", "avx2", "bmi1", "bmi2",
                  "f16c", "fma", "abm", "movbe", "xsave"},
}  # fmt: skip
_I64, _PTR, _F32 = ctypes.c_int64, ctypes.c_void_p, ctypes.c_float
_ARGTYPES = [_I64] * 5 + [_PTR] * 3 + [_I64] + [_PTR] * 5 + [_PTR] * 6 + [_F32] * 2 + [_I64, _PTR]
_ARGTYPES += [_PTR, _I64, _PTR, _PTR, _PTR] + [_PTR] * 3 + [_PTR] * 4 + [_F32, _PTR]
LANES = 16  # discriminators per vector in the kernel's narrow steps (its LANES)
# a stack's panel from this size on is screened in float16 first (``Screen``). Below it, on this
# project's CPUs (32 MB of L3), the panels largely stay in the cache between acts, and the second copy
# and the candidates' second pass cost as much as half the bytes save: with the screen from 4 MiB, 200
# stages of the small default gave 1.076x the base against 1.050x without it (docs/results/
# routing_overhead.md), where 500 stages, whose panels do not fit, gain 1-3% of the base
SCREEN_MIN_BYTES = 16 << 20
_lock = threading.Lock()
_loaded: dict[str, ctypes.CDLL | None] = {}


def enabled() -> bool:
    """Whether the kernel may be used: not with ``CLARE_NATIVE=0``."""
    return os.environ.get("CLARE_NATIVE", "1") != "0"


def cache_dir() -> Path:
    """Where builds are kept: ``CLARE_NATIVE_DIR``, else ``clare/native`` in the user's cache directory."""
    if os.environ.get("CLARE_NATIVE_DIR"):
        return Path(os.environ["CLARE_NATIVE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "clare" / "native"


def march() -> str:
    """The build's target: ``CLARE_NATIVE_MARCH``, else this CPU."""
    return os.environ.get("CLARE_NATIVE_MARCH", "native")


def _cpu() -> str:
    """What a ``-march=native`` build depends on besides the source: this CPU's feature flags."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _runs_here(target: str) -> bool:
    """Whether this CPU runs code built for ``target``: always for native, by the flags otherwise."""
    if target == "native":
        return True
    needed = PORTABLE.get(target)
    return needed is not None and needed <= set(_cpu().partition(":")[2].split())


def _build(compiler: str, target: str, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".so", delete=False) as tmp:
        partial = Path(tmp.name)
    try:
        subprocess.run(
            [compiler, *FLAGS, f"-march={target}", str(SOURCE), "-o", str(partial), "-lm"],
            check=True,
            capture_output=True,
            text=True,
            timeout=300,
        )
        partial.chmod(0o755)  # readable by every user: an image builds it as root, runs it as another
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def build_path() -> Path:
    """Where the build for this source and target lies (or will)."""
    target = march()
    depends = [SOURCE.read_text(), " ".join(FLAGS), target, _cpu() if target == "native" else ""]
    key = hashlib.sha256("\n".join(depends).encode()).hexdigest()[:20]
    return cache_dir() / f"fused_scores-{target}-{key}.so"


def _library() -> ctypes.CDLL | None:
    target = march()
    if target != "native" and target not in PORTABLE:
        raise ValueError(f"CLARE_NATIVE_MARCH={target!r}: expected native or one of {sorted(PORTABLE)}")
    if not _runs_here(target):
        raise ValueError(f"this CPU lacks instructions of {target}, which the kernel was asked to target")
    path = build_path()
    if not path.exists():
        compiler = shutil.which(os.environ.get("CC", "cc"))
        if compiler is None:
            return None
        _build(compiler, target, path)
    library = ctypes.CDLL(str(path))
    library.clare_fused_scores.argtypes = _ARGTYPES
    library.clare_fused_scores.restype = ctypes.c_int64
    library.clare_screen_supported.restype = ctypes.c_int
    return library


def screen_supported(library: ctypes.CDLL) -> bool:
    """Whether this build reads a float16 screen (built with F16C and FMA: x86-64-v3 and later)."""
    return bool(library.clare_screen_supported())


def kernel() -> ctypes.CDLL | None:
    """The loaded kernel, built first where needed; None where disabled or where it cannot be built."""
    if not enabled():
        return None
    key = f"{cache_dir()}|{march()}"
    with _lock:
        if key not in _loaded:
            try:
                _loaded[key] = _library()
            except (OSError, ValueError, subprocess.SubprocessError) as exc:
                detail = getattr(exc, "stderr", "") or exc
                log.warning("routing scores with torch: no native kernel (%s)", detail)
                _loaded[key] = None
            else:
                if _loaded[key] is None:
                    log.warning("routing scores with torch: no C compiler for the native kernel")
    return _loaded[key]


@dataclass
class Screen:
    """A float16 copy of a stack's panel and the constants of its bound (``StackedDiscriminators.
    _screen``): the kernel reads the copy first, at half the bytes, and scores from the float32
    panel only the discriminators the screen leaves as candidates for their segment's argmin."""

    half: torch.Tensor  # the panel as float16, contiguous
    first: torch.Tensor  # (J,) how far e moves through the first linear's weights, per unit of ||x||
    per_h: torch.Tensor  # (J,) the last linear's and its bias's change in e^2: ||x|| (per_h ||h|| + per_1)
    per_1: torch.Tensor  # (J,)
    scale: float  # the float32 bound on the screen's weights plus those changes, times this


class Scored(NamedTuple):
    """One row's errors (J, 1) and bounds (J, 1), each segment's candidate count, and how many
    discriminators were scored from the float32 panel (all of them without a screen)."""

    errors: torch.Tensor
    bounds: torch.Tensor
    candidates: list[int]
    exact: int


@dataclass
class Prepared:
    """A stack's arguments to the kernel but the row's, fixed while its constants are (``_Constants``):
    the tensors are held so the addresses stay theirs. It also holds the kernel's cache of the previous
    row and the product of the prefix it shared with the one before (``panel_product`` in the C file),
    which one call at a time uses: a call that finds another thread using it runs without."""

    library: ctypes.CDLL
    head: tuple  # width, count, columns, h1, hk
    fixed: tuple  # panel .. scale_error
    work_width: int
    keep: tuple  # the tensors whose addresses ``fixed`` holds
    cache: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # previous row, prefix product, state
    screen: Screen | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    screen_args: tuple = field(init=False, repr=False)  # the screen's pointers and scale, from screen

    def __post_init__(self) -> None:
        """The screen's fixed arguments, read once: the act calls the kernel on every routed layer."""
        s = self.screen
        self.screen_args = (
            () if s is None else (*(t.data_ptr() for t in (s.half, s.first, s.per_h, s.per_1)), s.scale)
        )

    def __call__(self, x: torch.Tensor, segment_ends: ctypes.Array, cached: bool = True) -> Scored:
        """The scores of the row x (1, D) (``Scored``); the same whether or not the cache is used
        (``cached``), bit for bit."""
        _, count, columns, _, _ = self.head
        size = count * columns + LANES * (columns + 2 * self.work_width + 2)
        if self.screen is not None:
            size += count * columns + count + len(segment_ends)
        work = torch.empty(size)
        out = torch.empty(2, count, 1)
        candidates = (ctypes.c_int64 * len(segment_ends))()
        screen: tuple = (None, None, None, None, 0.0, None)
        if self.screen is not None:
            take = torch.empty(count, dtype=torch.uint8)  # per call: the candidates this row leaves
            screen = (*self.screen_args, take.data_ptr())
        held = cached and self.lock.acquire(blocking=False)
        try:
            cache = [t.data_ptr() for t in self.cache] if held else [None, None, None]
            exact = self.library.clare_fused_scores(
                *self.head,
                x.data_ptr(),
                *self.fixed,
                len(segment_ends),
                segment_ends,
                work.data_ptr(),
                self.work_width,
                out[0].data_ptr(),
                out[1].data_ptr(),
                candidates,
                *cache,
                *screen,
            )
        finally:
            if held:
                self.lock.release()
        return Scored(out[0], out[1], list(candidates), int(exact))


def prepare(
    library: ctypes.CDLL,
    panel: torch.Tensor,
    first_bias: torch.Tensor,
    middle: list[tuple[torch.Tensor, torch.Tensor]],
    relu: list[bool],
    gram: torch.Tensor,
    twice_wb: torch.Tensor,
    bias_sq: torch.Tensor,
    near: torch.Tensor,
    slope_x: torch.Tensor,
    slope_h: torch.Tensor,
    scale_root: float,
    scale_error: float,
    screen: Screen | None = None,
) -> Prepared:
    """The kernel's fixed arguments for one stack (shapes as ``StackedDiscriminators`` and its
    ``_Constants`` hold them; every tensor float32, contiguous, on the CPU), with a float16 screen where
    given."""
    width, count, columns = panel.shape
    h1, hk = first_bias.shape[1], gram.shape[1]
    tensors = [panel, first_bias, gram, twice_wb, bias_sq, near, slope_x, slope_h]
    tensors += [t for pair in middle for t in pair]
    if screen is not None:
        if not screen_supported(library):
            raise ValueError("this build of the native kernel has no float16 screen")
        half = screen.half
        if half.dtype != torch.float16 or half.shape != panel.shape or not half.is_contiguous():
            raise ValueError("the screen is the panel as a contiguous float16 tensor")
        tensors += [screen.first, screen.per_h, screen.per_1]
    for t in tensors:
        if t.dtype != torch.float32 or t.device.type != "cpu" or not t.is_contiguous():
            raise ValueError("the native kernel reads float32 contiguous CPU tensors")
    middle_in = (_I64 * max(1, len(middle)))(*[w.shape[2] for w, _ in middle])
    middle_out = (_I64 * max(1, len(middle)))(*[w.shape[1] for w, _ in middle])
    # the narrow steps' tensors lane-minor, the middle weights transposed to (in, out) first
    lane_minor = [_lane_minor(first_bias), _lane_minor(gram), _lane_minor(twice_wb)]
    middle_w = [_lane_minor(w.transpose(1, 2)) for w, _ in middle]
    middle_b = [_lane_minor(b) for _, b in middle]
    weights = (_PTR * max(1, len(middle)))(*[w.data_ptr() for w in middle_w])
    biases = (_PTR * max(1, len(middle)))(*[b.data_ptr() for b in middle_b])
    flags = (ctypes.c_int32 * len(relu))(*[int(r) for r in relu])
    fixed = (
        panel.data_ptr(),
        lane_minor[0].data_ptr(),
        len(middle),
        middle_in,
        middle_out,
        weights,
        biases,
        flags,
        lane_minor[1].data_ptr(),
        lane_minor[2].data_ptr(),
        bias_sq.data_ptr(),
        near.data_ptr(),
        slope_x.data_ptr(),
        slope_h.data_ptr(),
        scale_root,
        scale_error,
    )
    widths = [h1, hk, *(w.shape[1] for w, _ in middle)]
    keep = (*tensors, *lane_minor, *middle_w, *middle_b, middle_in, middle_out, weights, biases, flags)
    cache = (torch.empty(width), torch.empty(count * columns), torch.zeros(2, dtype=torch.int64))
    return Prepared(library, (width, count, columns, h1, hk), fixed, max(widths), keep, cache, screen)


def _lane_minor(t: torch.Tensor) -> torch.Tensor:
    """(J, ...) as (ceil(J / LANES), ..., LANES), contiguous, the last block padded with zeros: the
    kernel's narrow steps read LANES discriminators at once."""
    blocks = -(-t.shape[0] // LANES)
    padded = t.new_zeros(blocks * LANES, *t.shape[1:])
    padded[: t.shape[0]] = t
    return padded.view(blocks, LANES, *t.shape[1:]).movedim(1, -1).contiguous()


def segment_ends(counts: list[int]) -> ctypes.Array:
    """Cumulative ends of segments of ``counts`` discriminators each, as the kernel reads them."""
    ends, total = [], 0
    for n in counts:
        total += n
        ends.append(total)
    return (_I64 * len(ends))(*ends)
