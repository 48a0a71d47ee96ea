"""Reading a dataset nobody has vouched for in a child process with a memory limit, for its summary.

The readers check what a file declares before decoding it, but a file can still cost more than it
declares (a parquet dictionary page that every row names, a codec's own buffers). Decoding in a
child process whose address space is capped (``RLIMIT_AS``) keeps such a file from taking the caller
down: the child fails with ``too_large`` and only its summary, never its arrays, crosses back.

Run as ``python -m clare.data.isolated``: a JSON request on stdin, a JSON answer on stdout.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import signal
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from clare.data.archive import ArchiveLimits
from clare.data.errors import DatasetError
from clare.data.schema import FeatureSchema

log = logging.getLogger("clare.data.isolated")
_NEAR_CAP = 32 << 20

# Single-threaded native libraries: one small arena and stack set, so the cap measures the data.
_CHILD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "MALLOC_ARENA_MAX": "2",
    "ARROW_DEFAULT_MEMORY_POOL": "system",
}


@dataclass(frozen=True)
class DatasetSummary:
    """What an upload records of a dataset it has validated completely."""

    tasks: list[str]
    num_episodes: int
    num_frames: int
    fps: int
    ignored: dict[str, str]


def summarize_isolated(
    path: Path,
    schema: FeatureSchema,
    *,
    limits: ArchiveLimits,
    memory_bytes: int,
    timeout_s: float,
    workdir: Path,
) -> DatasetSummary:
    """Read and validate ``path`` against ``schema`` (as :func:`clare.data.load_dataset` does) in a
    child process that may allocate ``memory_bytes`` beyond what its interpreter and readers take,
    and run ``timeout_s``. DatasetError as the reader raises it; ``too_large`` past either bound."""
    request = {
        "path": str(path),
        "schema": schema.to_dict(),
        "limits": asdict(limits),
        "memory_bytes": int(memory_bytes),
        "workdir": str(workdir),
    }
    try:
        done = subprocess.run(
            [sys.executable, "-m", "clare.data.isolated"],
            input=json.dumps(request).encode(),
            capture_output=True,
            timeout=timeout_s,
            env={**os.environ, **_CHILD_ENV},
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise DatasetError("too_large", f"{path.name} took more than {timeout_s:g} s to read") from None
    try:
        answer = json.loads(done.stdout.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        answer = None
    if isinstance(answer, dict) and "peak_rss" in answer:
        peak = int(answer["peak_rss"])
        log.info("read %s with a peak of %.0f MiB", path.name, peak / 2**20, extra={"peak_rss": peak})
    if isinstance(answer, dict) and "summary" in answer:
        return DatasetSummary(**answer["summary"])
    if isinstance(answer, dict) and "error" in answer:
        raise DatasetError(answer["error"]["code"], answer["error"]["message"])
    stderr = done.stderr.decode(errors="replace")[-2000:]
    log.warning("the dataset reader for %s stopped (exit %s): %s", path.name, done.returncode, stderr)
    if done.returncode == -signal.SIGKILL:
        raise DatasetError("too_large", f"{path.name} needs more memory to read than is allowed")
    raise DatasetError("corrupt_file", f"{path.name} cannot be read (the reader stopped)")


def _status_bytes(field: str) -> int:
    """A size from /proc/self/status: ``VmSize`` (address space), ``VmHWM`` (peak resident set)."""
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) * 1024
    return 0


def _cap_memory(extra_bytes: int) -> int:
    """Cap this process's address space at what it maps now plus ``extra_bytes``; the cap."""
    cap = _status_bytes("VmSize") + extra_bytes
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    return cap


def _hit(cap: int, extra_bytes: int) -> bool:
    """True when the address space came near the cap (within ``_NEAR_CAP`` or a quarter of what
    reading was allowed): a reader's failure then (h5py's "filter returned failure", an unreadable
    page) was an allocation the cap refused."""
    return _status_bytes("VmPeak") >= cap - min(_NEAR_CAP, extra_bytes // 4)


def _serve(request: dict[str, Any]) -> dict[str, Any]:
    import pyarrow as pa

    from clare.data.loading import load_dataset

    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)
    cap = _cap_memory(int(request["memory_bytes"]))
    limits = ArchiveLimits(**request["limits"])
    schema = FeatureSchema.from_dict(request["schema"])
    try:
        dataset = load_dataset(
            Path(request["path"]), schema=schema, limits=limits, workdir=Path(request["workdir"])
        )
    except DatasetError as error:
        if not _hit(cap, int(request["memory_bytes"])):
            return {"error": {"code": error.code, "message": error.message}}
    except MemoryError:
        pass
    else:
        return {"summary": asdict(_summary(dataset))}
    budget = int(request["memory_bytes"])
    message = f"{Path(request['path']).name} needs more than {budget} bytes of memory to read"
    return {"error": {"code": "too_large", "message": message}}


def _summary(dataset: Any) -> DatasetSummary:
    return DatasetSummary(
        tasks=dataset.tasks,
        num_episodes=len(dataset.episodes),
        num_frames=dataset.num_frames,
        fps=dataset.fps,
        ignored=dict(dataset.ignored),
    )


def main() -> None:
    request = json.loads(sys.stdin.read())
    answer = {**_serve(request), "peak_rss": _status_bytes("VmHWM")}
    sys.stdout.write("\n" + json.dumps(answer) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
