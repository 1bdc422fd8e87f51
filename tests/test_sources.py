"""Finding the files of a pack: stable ids, prefixes, clashes, and nothing skipped silently."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from mocap_archive.archive.sources import discover
from mocap_archive.errors import SettingsError


def touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("HIERARCHY\n")
    return path


def ids(found) -> list[str]:
    return [f.clip_id for f in found]


def test_ids_come_from_paths_with_prefixes(tmp_path: Path) -> None:
    touch(tmp_path / "col" / "a" / "take.bvh")
    touch(tmp_path / "col" / "a" / "x" / "Walk.BVH")
    touch(tmp_path / "col" / "b" / "take.bvh")
    a, b = tmp_path / "col" / "a", tmp_path / "col" / "b"
    assert ids(discover(a)) == ["take", "x/Walk"]
    assert ids(discover(a, prefix="/lib/")) == ["lib/take", "lib/x/Walk"]
    assert ids(discover([a, b], source_names=True)) == ["a/take", "a/x/Walk", "b/take"]
    assert ids(discover([a / "take.bvh", b / "take.bvh"], source_names=True, prefix="p")) == ["p/a/take", "p/b/take"]
    assert ids(discover([a, a / "take.bvh"])) == ["take", "x/Walk"]  # one file twice under one id: once
    assert ids(discover([a, b])) == ["take", "x/Walk", "take"]  # two files: the packer decides


def test_nothing_to_pack_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    (tmp_path / "empty" / "readme.txt").write_text("")
    with pytest.raises(SettingsError, match="no BVH files in"):
        discover(tmp_path / "empty")
    with pytest.raises(SettingsError, match="no BVH files match"):
        discover(str(tmp_path / "*.bvh"))
    with pytest.raises(SettingsError, match="source not found"):
        discover(tmp_path / "missing")


def test_unlistable_folders_loops_and_broken_links_are_reported(tmp_path: Path, monkeypatch) -> None:
    lib = tmp_path / "lib"
    touch(lib / "ok.bvh")
    touch(lib / "locked" / "hidden.bvh")
    (lib / "sub").mkdir()
    (lib / "sub" / "up").symlink_to(lib)  # a loop back to an ancestor
    (lib / "linked").symlink_to(tmp_path / "other")  # a link to a folder elsewhere: followed
    touch(tmp_path / "other" / "far.bvh")
    (lib / "dead.bvh").symlink_to(tmp_path / "nothing.bvh")

    real_scandir = os.scandir

    def scandir(path):  # root reads any folder, so refuse this one the way chmod 000 would
        if Path(path) == lib / "locked":
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path)

    monkeypatch.setattr(os, "scandir", scandir)
    found = {f.clip_id: f.problem for f in discover(lib)}
    assert found["ok"] is None and found["linked/far"] is None
    assert found["locked"] == "cannot list folder: Permission denied"
    assert found["sub/up"].startswith("symlink loop")
    assert found["dead"] == "broken symlink"
    assert "locked/hidden" not in found

    lonely = tmp_path / "lonely"
    (lonely / "locked").mkdir(parents=True)
    monkeypatch.setattr(os, "scandir", lambda p: (_ for _ in ()).throw(PermissionError(13, "Permission denied")))
    with pytest.raises(SettingsError, match="nothing to pack: .*Permission denied"):
        discover(lonely)
