"""The dev-corpus cache: unpacked once per tarball content, not once per copy of the file."""

from __future__ import annotations

import io
import os
import shutil
import tarfile
from pathlib import Path

import pytest

from mocap_archive import devdata


def _tarball(path: Path, text: bytes) -> None:
    with tarfile.open(path, "w:xz") as tar:
        info = tarfile.TarInfo("bvh/set/a.bvh")
        info.size = len(text)
        tar.addfile(info, io.BytesIO(text))


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("MOCAP_ARCHIVE_DATA_CACHE", str(folder))
    return folder


def test_a_copy_of_the_tarball_reuses_its_unpacked_folder(tmp_path: Path, cache: Path, monkeypatch) -> None:
    first = tmp_path / "one" / "bvh.tar.xz"
    first.parent.mkdir()
    _tarball(first, b"HIERARCHY\n")
    monkeypatch.setenv("MOCAP_ARCHIVE_DEV_DATA", str(first))
    root = devdata.dev_bvh_root()
    assert [p.name for p in devdata.dev_bvh_files()] == ["a.bvh"]

    copy = tmp_path / "two" / "bvh.tar.xz"
    copy.parent.mkdir()
    shutil.copyfile(first, copy)
    os.utime(copy, (1_000_000, 1_000_000))  # another mtime, as a fresh copy of the share gets
    monkeypatch.setenv("MOCAP_ARCHIVE_DEV_DATA", str(copy))
    assert devdata.dev_bvh_root() == root
    assert sorted(p.name for p in cache.iterdir()) == [root.parent.name]


def test_other_content_gets_its_own_folder(tmp_path: Path, cache: Path, monkeypatch) -> None:
    paths = []
    for i, text in enumerate((b"one\n", b"two\n")):
        p = tmp_path / f"{i}.tar.xz"
        _tarball(p, text)
        monkeypatch.setenv("MOCAP_ARCHIVE_DEV_DATA", str(p))
        paths.append(devdata.dev_bvh_root())
    assert paths[0] != paths[1]
    assert (paths[1] / "set" / "a.bvh").read_bytes() == b"two\n"
