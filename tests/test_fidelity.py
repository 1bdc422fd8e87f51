"""Archived clips measured against their source files (``Archive.check_sources``, ``verify --sources``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from mocap_archive.archive.pack import pack
from mocap_archive.archive.reader import Archive
from mocap_archive.cli.main import main
from mocap_archive.codec import CodecSettings
from mocap_archive.synthetic import synthetic_humanoid

from conftest import write_library


@pytest.fixture()
def library(tmp_path: Path, warp_cpu) -> tuple[Path, Path]:
    """Three clips of one skeleton and length (so one can stand in for another), packed."""
    clips = [synthetic_humanoid(seed=k, frames=60, fps=30.0) for k in range(3)]
    for k, c in enumerate(clips):
        c.source = f"take{k}"
    src = write_library(tmp_path / "src", clips)
    out = tmp_path / "arc"
    pack(src, out, settings=CodecSettings(metric="shell"), device=warp_cpu)
    return src, out


def test_every_clip_is_measured_against_its_file_and_found_by_hash_when_moved(library, tmp_path: Path) -> None:
    src, out = library
    seen: list[int] = []
    report = Archive.open(out).check_sources(on_progress=lambda r, done: seen.append(done))
    assert report.ok and report.checked == report.clips == 3 and seen == [1, 2, 3]
    assert 0.0 < report.worst_ratio <= 1.0  # the archive's metric (shell) and bound, re-measured
    moved = tmp_path / "elsewhere"
    shutil.move(src, moved)
    gone = Archive.open(out).check_sources()
    assert not gone.ok and gone.checked == 0 and len(gone.unchecked) == 3
    found = Archive.open(out).check_sources(moved)
    assert found.ok and found.checked == 3 and found.worst_ratio == report.worst_ratio


def test_a_clip_coded_from_other_motion_is_over_its_bound(library, monkeypatch: pytest.MonkeyPatch) -> None:
    """What ``verify`` cannot see: an intact clip that decodes to another clip's motion (as GPU
    packs whose groups in flight shared one gather buffer could write)."""
    _, out = library
    real = Archive.decode
    monkeypatch.setattr(Archive, "decode", lambda self, cid, frames=None: real(self, "take2" if cid == "take0" else cid))
    archive = Archive.open(out)
    assert archive.verify().ok
    report = archive.check_sources()
    assert not report.ok and list(report.over_bound) == ["take0"] and report.checked == 3
    err, bound = report.over_bound["take0"]
    assert err > bound == archive.row("take0")["error_bound"]


def test_verify_sources_on_the_command_line(library, capsys: pytest.CaptureFixture[str]) -> None:
    src, out = library
    assert main(["verify", str(out), "--sources"]) == 0
    assert "3 of 3 stored clips measured against their sources, 0 over their bound" in capsys.readouterr().err
    (src / "take1.bvh").write_text((src / "take1.bvh").read_text().replace("Frame Time", "Frame  Time"))
    assert main(["verify", str(out), "--sources", str(src)]) == 1  # no file has take1's SHA-256 any more
    err = capsys.readouterr().err
    assert "not checked: take1" in err and "2 of 3 stored clips" in err
