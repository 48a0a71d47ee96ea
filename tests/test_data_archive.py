from __future__ import annotations

import io
import stat
import tarfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import pytest

from clare.data import DatasetError
from clare.data.archive import ArchiveLimits, safe_extract

Maker = Callable[[Path, list[tuple[str, bytes]]], Path]
FILES = {"dataset/meta/info.json": b'{"fps": 10}', "dataset/data/chunk-000/file-000.parquet": b"x" * 3000}


def make_tar(path: Path, members: list[tarfile.TarInfo | tuple[str, bytes]], mode: str = "w:gz") -> Path:
    with tarfile.open(path, mode) as archive:
        for member in members:
            if isinstance(member, tarfile.TarInfo):
                archive.addfile(member)
            else:
                name, data = member
                info = tarfile.TarInfo(name)
                info.size = len(data)
                archive.addfile(info, io.BytesIO(data))
    return path


def make_zip(path: Path, members: list[zipfile.ZipInfo | tuple[str, bytes]]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for member in members:
            if isinstance(member, zipfile.ZipInfo):
                archive.writestr(member, b"target")
            else:
                archive.writestr(*member)
    return path


def _link(name: str, kind: bytes, target: str = "../../etc/passwd") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = target
    return info


def _fails(
    archive: Path, tmp_path: Path, code: str, *fragments: str, limits: ArchiveLimits | None = None
) -> None:
    dest = tmp_path / "out" / "content"
    with pytest.raises(DatasetError) as caught:
        safe_extract(archive, dest, limits)
    assert caught.value.code == code, caught.value
    for fragment in fragments:
        assert fragment in str(caught.value), (fragment, str(caught.value))
    # nothing is left behind: no target, no partial staging directory
    assert not dest.exists()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.parametrize(
    "name,mode", [("a.tar.gz", "w:gz"), ("a.tgz", "w:gz"), ("a.tar", "w"), ("a.bin", "w:gz")]
)
def test_tar_extracts(tmp_path: Path, name: str, mode: str) -> None:
    archive = make_tar(tmp_path / name, list(FILES.items()), mode)
    dest = safe_extract(archive, tmp_path / "out")
    for member, data in FILES.items():
        assert (dest / member).read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, "out"])


def test_zip_extracts(tmp_path: Path) -> None:
    archive = make_zip(tmp_path / "a.zip", [*FILES.items(), ("dataset/empty/", b"")])
    dest = safe_extract(archive, tmp_path / "out")
    for member, data in FILES.items():
        assert (dest / member).read_bytes() == data
    assert (dest / "dataset/empty").is_dir()


def test_existing_destination_is_refused(tmp_path: Path) -> None:
    archive = make_tar(tmp_path / "a.tar.gz", list(FILES.items()))
    (tmp_path / "out").mkdir()
    with pytest.raises(FileExistsError):
        safe_extract(archive, tmp_path / "out")


@pytest.mark.parametrize("member", ["../evil.txt", "dataset/../../evil.txt", "..\\..\\evil.txt"])
def test_path_traversal_in_tar_and_zip(tmp_path: Path, member: str) -> None:
    # a harmless member first, so the failure has something to clean up
    members = [("dataset/meta/info.json", b"{}"), (member, b"owned")]
    _fails(make_tar(tmp_path / "a.tar.gz", members), tmp_path, "unsafe_archive", repr(member), "outside")
    _fails(make_zip(tmp_path / "a.zip", members), tmp_path, "unsafe_archive", repr(member), "outside")
    assert not (tmp_path / "evil.txt").exists()


def test_absolute_paths(tmp_path: Path) -> None:
    members = [("dataset/a", b"1"), ("/tmp/evil.txt", b"owned")]
    _fails(make_tar(tmp_path / "a.tar.gz", members), tmp_path, "unsafe_archive", "/tmp/evil.txt", "absolute")
    _fails(make_zip(tmp_path / "a.zip", members), tmp_path, "unsafe_archive", "/tmp/evil.txt", "absolute")
    _fails(make_tar(tmp_path / "w.tar", [("C:/evil.txt", b"x")], "w"), tmp_path, "unsafe_archive", "absolute")


@pytest.mark.parametrize("kind,word", [(tarfile.SYMTYPE, "link"), (tarfile.LNKTYPE, "link")])
def test_links_in_tar(tmp_path: Path, kind: bytes, word: str) -> None:
    members = [("dataset/a", b"1"), _link("dataset/passwd", kind)]
    _fails(make_tar(tmp_path / "a.tar.gz", members), tmp_path, "unsafe_archive", "dataset/passwd", word)


@pytest.mark.parametrize("kind", [tarfile.CHRTYPE, tarfile.BLKTYPE, tarfile.FIFOTYPE])
def test_devices_in_tar(tmp_path: Path, kind: bytes) -> None:
    _fails(
        make_tar(tmp_path / "a.tar", [_link("dataset/dev", kind, "")], "w"),
        tmp_path,
        "unsafe_archive",
        "special",
    )


def test_symlink_in_zip(tmp_path: Path) -> None:
    link = zipfile.ZipInfo("dataset/passwd")
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    _fails(
        make_zip(tmp_path / "a.zip", [("dataset/a", b"1"), link]), tmp_path, "unsafe_archive", "symbolic link"
    )


def test_duplicate_members(tmp_path: Path) -> None:
    members = [("dataset/a", b"1"), ("dataset/./a", b"2")]
    _fails(make_tar(tmp_path / "a.tar", members, "w"), tmp_path, "unsafe_archive", "more than once")


def test_zip_bomb_is_stopped_by_the_ratio_limit(tmp_path: Path) -> None:
    archive = make_zip(tmp_path / "bomb.zip", [("dataset/zeros.bin", bytes(4 << 20))])
    limits = ArchiveLimits(max_ratio=50, ratio_grace_bytes=1 << 20)
    _fails(archive, tmp_path, "too_large", "dataset/zeros.bin", "decompression bomb", limits=limits)


def test_gzip_bomb_is_stopped_while_streaming(tmp_path: Path) -> None:
    archive = make_tar(tmp_path / "bomb.tar.gz", [("dataset/a", b"1"), ("dataset/zeros.bin", bytes(4 << 20))])
    limits = ArchiveLimits(max_ratio=50, ratio_grace_bytes=1 << 20)
    _fails(archive, tmp_path, "too_large", "dataset/zeros.bin", "decompression bomb", limits=limits)


@pytest.mark.parametrize("maker", [make_tar, make_zip])
def test_total_size_limit(tmp_path: Path, maker: Maker) -> None:
    suffix = ".tar.gz" if maker is make_tar else ".zip"
    archive = maker(tmp_path / f"big{suffix}", [("dataset/a", b"1" * 600), ("dataset/b", b"2" * 600)])
    _fails(archive, tmp_path, "too_large", "1000", limits=ArchiveLimits(max_total_bytes=1000))


@pytest.mark.parametrize("maker", [make_tar, make_zip])
def test_member_count_limit(tmp_path: Path, maker: Maker) -> None:
    suffix = ".tar.gz" if maker is make_tar else ".zip"
    archive = maker(tmp_path / f"many{suffix}", [(f"dataset/{i}", b"x") for i in range(5)])
    _fails(archive, tmp_path, "too_large", "more than 3 members", limits=ArchiveLimits(max_members=3))


@pytest.mark.parametrize("name", ["cut.tar.gz", "cut.zip"])
def test_truncated_archive(tmp_path: Path, name: str) -> None:
    members = [("dataset/a", bytes(range(256)) * 200), ("dataset/b", bytes(range(256)) * 200)]
    whole = (make_tar if name.endswith(".tar.gz") else make_zip)(tmp_path / f"whole-{name}", members)
    cut = tmp_path / name
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
    _fails(cut, tmp_path, "corrupt_file", name)


def test_not_an_archive(tmp_path: Path) -> None:
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"hello, not an archive")
    _fails(junk, tmp_path, "corrupt_file", "junk.bin")


def test_a_tar_past_the_member_cap_is_refused_from_its_headers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A tar has no index: its headers are listed up to the default cap (10,000) and the listing
    stops there, before anything is extracted (99,990 empty members took 21-34 s to extract)."""
    import clare.data.archive as archive_module

    members = [(f"dataset/{i}", b"") for i in range(10_005)]
    archive = make_tar(tmp_path / "many.tar.gz", members)

    def no_extraction(*_args: object) -> None:
        raise AssertionError("extraction started")

    monkeypatch.setattr(archive_module, "_extract_tar", no_extraction)
    _fails(archive, tmp_path, "too_large", "more than 10000 members")


def test_a_tar_declaring_more_than_the_limit_is_refused_before_extraction(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import clare.data.archive as archive_module

    members = [("dataset/zeros.bin", bytes(5000)), ("dataset/meta/info.json", b"{}")]
    archive = make_tar(tmp_path / "big.tar", members, mode="w")
    monkeypatch.setattr(archive_module, "_extract_tar", lambda *_: pytest.fail("extraction started"))
    _fails(archive, tmp_path, "too_large", "4000", limits=ArchiveLimits(max_total_bytes=4000))
