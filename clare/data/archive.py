"""Safe extraction of uploaded dataset archives (.tar, .tar.gz/.tgz, .zip).

Uploads come from outside, so every member is checked before a byte of it is written: no absolute
paths, no ``..``, no links or device files, bounded member count and size. The index is checked
first: a zip's central directory, and for a tar (which has none) its headers, listed up to the member
cap and stopped there, with the sizes they declare summed against the limits. Sizes are also counted
while streaming, not trusted from headers, so a decompression bomb is stopped as soon as it crosses a
limit. Extraction goes to a temporary directory beside ``dest`` that is renamed into place only
when everything succeeded; on any failure nothing is left behind.
"""

from __future__ import annotations

import stat
import tarfile
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from clare.data.errors import DatasetError
from clare.staging import staged_directory

_CHUNK = 1 << 20
TAR_SUFFIXES = (".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tar.xz")
ZIP_SUFFIXES = (".zip",)


@dataclass(frozen=True)
class ArchiveLimits:
    """Bounds on what one archive may unpack to.

    ``max_ratio`` compares unpacked bytes with the archive's size on disk; it is enforced only once
    more than ``ratio_grace_bytes`` have been unpacked, so small, very compressible files pass.
    """

    max_members: int = 10_000
    max_total_bytes: int = 8 << 30
    max_ratio: float = 200.0
    ratio_grace_bytes: int = 16 << 20


def archive_kind(path: Path) -> str | None:
    """``"tar"`` or ``"zip"`` by file name, else by content; None when it is neither."""
    name = path.name.lower()
    if name.endswith(ZIP_SUFFIXES):
        return "zip"
    if name.endswith(TAR_SUFFIXES):
        return "tar"
    if not path.is_file():
        return None
    if zipfile.is_zipfile(path):
        return "zip"
    try:
        return "tar" if tarfile.is_tarfile(path) else None
    except (OSError, tarfile.TarError, EOFError, zlib.error):
        return None


def safe_extract(archive_path: Path, dest: Path, limits: ArchiveLimits | None = None) -> Path:
    """Extract ``archive_path`` into the new directory ``dest`` and return it.

    Raises DatasetError ``unsafe_archive`` (bad member names, links, special files), ``too_large``
    (a limit crossed) or ``corrupt_file`` (unreadable or truncated archive).
    """
    archive_path = Path(archive_path)
    dest = Path(dest)
    limits = limits or ArchiveLimits()
    if dest.exists():
        raise FileExistsError(f"extraction target {dest} already exists")
    kind = archive_kind(archive_path)
    if kind is None:
        raise DatasetError(
            "corrupt_file", f"{archive_path.name} is not a .tar, .tar.gz, .tgz or .zip archive"
        )
    with staged_directory(dest) as staging:
        budget = _Budget(limits, archive_path.stat().st_size)
        if kind == "zip":
            _extract_zip(archive_path, staging, budget)
        else:
            _list_tar(archive_path, _Budget(limits, archive_path.stat().st_size))
            _extract_tar(archive_path, staging, budget)
    return dest


class _Budget:
    """Counts members and unpacked bytes against the limits as they stream past."""

    def __init__(self, limits: ArchiveLimits, archive_size: int) -> None:
        self.limits = limits
        self.archive_size = max(archive_size, 1)
        self.members = 0
        self.total = 0
        self.names: set[str] = set()

    def admit(self, name: str) -> PurePosixPath:
        self.members += 1
        if self.members > self.limits.max_members:
            raise DatasetError("too_large", f"archive has more than {self.limits.max_members} members")
        relative = _safe_member_path(name)
        key = relative.as_posix()
        if key in self.names:
            raise DatasetError("unsafe_archive", f"archive member {name!r} appears more than once")
        self.names.add(key)
        return relative

    def declare(self, name: str, size: int) -> None:
        """Reject a member whose header already says it does not fit."""
        if self.total + size > self.limits.max_total_bytes:
            raise DatasetError(
                "too_large",
                f"archive member {name!r} ({size} bytes) takes the archive past the "
                f"{self.limits.max_total_bytes}-byte limit",
            )

    def count(self, name: str, nbytes: int) -> None:
        self.total += nbytes
        if self.total > self.limits.max_total_bytes:
            raise DatasetError(
                "too_large",
                f"archive unpacks to more than {self.limits.max_total_bytes} bytes (stopped at {name!r})",
            )
        if self.total > self.limits.ratio_grace_bytes:
            ratio = self.total / self.archive_size
            if ratio > self.limits.max_ratio:
                raise DatasetError(
                    "too_large",
                    f"archive expands more than {self.limits.max_ratio:g}x its size "
                    f"(decompression bomb?), stopped at {name!r}",
                )


def _safe_member_path(name: str) -> PurePosixPath:
    """The member's path relative to the extraction root, or DatasetError if it could escape."""
    if not name or "\x00" in name:
        raise DatasetError("unsafe_archive", f"archive member has an invalid name {name!r}")
    normalised = name.replace("\\", "/")
    path = PurePosixPath(normalised)
    if path.is_absolute() or (normalised[:1].isalpha() and normalised[1:2] == ":"):
        raise DatasetError("unsafe_archive", f"archive member {name!r} has an absolute path")
    if ".." in path.parts:
        raise DatasetError("unsafe_archive", f"archive member {name!r} points outside the archive ('..')")
    parts = [part for part in path.parts if part not in ("", ".")]
    if not parts:
        raise DatasetError("unsafe_archive", f"archive member {name!r} has an empty path")
    return PurePosixPath(*parts)


def _copy_stream(source: BinaryIO, target: Path, name: str, budget: _Budget) -> None:
    with open(target, "wb") as out:
        while chunk := source.read(_CHUNK):
            budget.count(name, len(chunk))
            out.write(chunk)


def _extract_zip(archive_path: Path, root: Path, budget: _Budget) -> None:
    try:
        with zipfile.ZipFile(archive_path) as archive:
            members = archive.infolist()
            plan = []
            declared = 0
            for info in members:
                relative = budget.admit(info.filename)
                mode = info.external_attr >> 16
                if stat.S_ISLNK(mode):
                    raise DatasetError(
                        "unsafe_archive", f"archive member {info.filename!r} is a symbolic link"
                    )
                if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
                    raise DatasetError(
                        "unsafe_archive", f"archive member {info.filename!r} is a special file"
                    )
                if info.flag_bits & 0x1:
                    raise DatasetError("corrupt_file", f"archive member {info.filename!r} is encrypted")
                declared += info.file_size
                if info.file_size > budget.limits.ratio_grace_bytes:
                    ratio = info.file_size / max(info.compress_size, 1)
                    if ratio > budget.limits.max_ratio:
                        raise DatasetError(
                            "too_large",
                            f"archive member {info.filename!r} expands {ratio:.0f}x "
                            f"(limit {budget.limits.max_ratio:g}x; decompression bomb?)",
                        )
                plan.append((info, relative))
            if declared > budget.limits.max_total_bytes:
                raise DatasetError(
                    "too_large",
                    f"archive declares {declared} unpacked bytes (limit {budget.limits.max_total_bytes})",
                )
            for info, relative in plan:
                target = root.joinpath(*relative.parts)
                if info.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                with archive.open(info) as source:
                    _copy_stream(source, target, info.filename, budget)
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, OSError) as error:
        raise DatasetError(
            "corrupt_file", f"{archive_path.name} is not a readable zip archive: {error}"
        ) from None


def _tar_members(archive: tarfile.TarFile) -> Iterator[tarfile.TarInfo]:
    while (member := archive.next()) is not None:
        yield member


def _list_tar(archive_path: Path, budget: _Budget) -> None:
    """The tar's headers, before anything is extracted: at most the member cap of them (the listing
    stops at the cap) and declared sizes that fit the size and ratio limits. Skipping a member's
    data decompresses it, but a member whose header already says it does not fit stops the listing."""
    declared = 0
    try:
        with tarfile.open(archive_path, mode="r|*") as archive:
            for member in _tar_members(archive):
                budget.admit(member.name)
                declared += max(member.size, 0)
                if declared > budget.limits.max_total_bytes:
                    raise DatasetError(
                        "too_large",
                        f"archive declares more than {budget.limits.max_total_bytes} unpacked bytes "
                        f"(reached at member {member.name!r})",
                    )
                if declared > budget.limits.ratio_grace_bytes:
                    ratio = declared / budget.archive_size
                    if ratio > budget.limits.max_ratio:
                        raise DatasetError(
                            "too_large",
                            f"archive declares {declared} unpacked bytes, {ratio:.0f}x its size (limit "
                            f"{budget.limits.max_ratio:g}x; decompression bomb?), at member {member.name!r}",
                        )
    except (tarfile.TarError, zlib.error, EOFError, OSError) as error:
        raise DatasetError(
            "corrupt_file", f"{archive_path.name} is not a readable tar archive: {error}"
        ) from None


def _extract_tar(archive_path: Path, root: Path, budget: _Budget) -> None:
    try:
        with tarfile.open(archive_path, mode="r|*") as archive:
            for member in _tar_members(archive):
                relative = budget.admit(member.name)
                if member.issym() or member.islnk():
                    raise DatasetError(
                        "unsafe_archive", f"archive member {member.name!r} is a link to {member.linkname!r}"
                    )
                if not (member.isreg() or member.isdir()):
                    raise DatasetError(
                        "unsafe_archive", f"archive member {member.name!r} is a device, fifo or special file"
                    )
                target = root.joinpath(*relative.parts)
                if member.isdir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                budget.declare(member.name, member.size)
                target.parent.mkdir(parents=True, exist_ok=True)
                source = archive.extractfile(member)
                if source is None:
                    raise DatasetError("corrupt_file", f"archive member {member.name!r} cannot be read")
                _copy_stream(source, target, member.name, budget)
                if target.stat().st_size != member.size:
                    raise DatasetError("corrupt_file", f"archive member {member.name!r} is truncated")
    except (tarfile.TarError, zlib.error, EOFError, OSError) as error:
        raise DatasetError(
            "corrupt_file", f"{archive_path.name} is not a readable tar archive: {error}"
        ) from None
