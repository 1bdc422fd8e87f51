"""The ``mocap-archive`` command line: exit codes, --json output, get round trips, demo."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mocap_archive.bvh import read_bvh, write_bvh
from mocap_archive.cli.main import main
from mocap_archive.synthetic import synthetic_library

EPS = 0.01


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("cli") / "src"
    for clip in synthetic_library(4, seed=7, seconds=(1.0, 2.0)):
        path = folder / f"{clip.source}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bvh(clip, path)
    return folder


@pytest.fixture(scope="module")
def archive(src: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "a"
    assert main(["pack", str(src), "-o", str(out), "--shard-size", "0.01"]) == 0
    return out


def _json(capsys, argv: list[str]) -> tuple[int, object]:
    capsys.readouterr()
    code = main(argv)
    return code, json.loads(capsys.readouterr().out)


def test_pack_json_report(src: Path, tmp_path: Path, capsys) -> None:
    (src.parent / "bad").mkdir(exist_ok=True)
    bad = src.parent / "bad" / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\n")
    code, report = _json(capsys, ["pack", str(src), str(bad), "-o", str(tmp_path / "a"), "--json", "--error-bound", "0.02"])
    assert code == 1  # one file failed, the rest packed
    assert len(report["packed"]) == 4 and report["failed"][0]["clip_id"] == "broken"
    assert report["failed"][0]["line"] is not None
    assert all(c["max_error"] <= 0.02 for c in report["packed"])


def test_usage_errors_exit_2(archive: Path, src: Path, tmp_path: Path, capsys) -> None:
    assert main(["pack", str(src), "-o", str(archive)]) == 2  # exists, no --overwrite
    assert main(["query", str(archive), "--where", "frames >>> 2"]) == 2
    assert main(["get", str(archive), "no/such", "-o", str(tmp_path / "x.bvh")]) == 2
    assert main(["get", str(archive), "synthetic/walk_000", "-o", str(tmp_path / "x.txt")]) == 2
    assert main(["info", str(tmp_path / "missing")]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["pack", "--metric", "nope", str(src), "-o", str(tmp_path / "b")])
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_query_ls_info_json(archive: Path, src: Path, capsys) -> None:
    code, rows = _json(capsys, ["query", str(archive), "--where", "fps >= 60", "--columns", "clip_id,frames,fps", "--json"])
    assert code == 0
    files = {p.relative_to(src).with_suffix("").as_posix(): read_bvh(p) for p in src.rglob("*.bvh")}
    assert sorted(r["clip_id"] for r in rows) == sorted(c for c, clip in files.items() if clip.fps >= 60)
    assert all(r["frames"] == files[r["clip_id"]].num_frames for r in rows)
    code, rows = _json(capsys, ["ls", str(archive), "--json"])
    assert code == 0 and len(rows) == len(files) and "packed_at" in rows[0]
    code, info = _json(capsys, ["info", str(archive), "--json"])
    assert info["clips"] == len(files) and info["format_version"] == 1
    cid = rows[0]["clip_id"]
    code, one = _json(capsys, ["info", str(archive), cid, "--json"])
    assert one["clip_id"] == cid and len(one["joint_names"]) == one["joints"]
    assert main(["ls", str(archive)]) == 0
    assert cid in capsys.readouterr().out


def test_get_bvh_rereads_within_bound(archive: Path, src: Path, tmp_path: Path) -> None:
    path = sorted(src.rglob("*.bvh"))[0]
    cid = path.relative_to(src).with_suffix("").as_posix()
    out = tmp_path / "back.bvh"
    assert main(["get", str(archive), cid, "-o", str(out)]) == 0
    back, original = read_bvh(out), read_bvh(path)
    assert back.num_frames == original.num_frames
    assert np.linalg.norm(back.world_positions() - original.world_positions(), axis=-1).max() <= EPS
    assert main(["get", str(archive), cid, "-o", str(out)]) == 2  # exists
    assert main(["get", str(archive), cid, "-o", str(out), "--frames", "3:9", "--overwrite"]) == 0
    assert read_bvh(out).num_frames == 6


def test_get_npz(archive: Path, src: Path, tmp_path: Path) -> None:
    path = sorted(src.rglob("*.bvh"))[1]
    cid = path.relative_to(src).with_suffix("").as_posix()
    out = tmp_path / "clip.npz"
    assert main(["get", str(archive), cid, "-o", str(out)]) == 0
    data = np.load(out)
    original = read_bvh(path)
    f, j = original.num_frames, original.skeleton.num_joints
    assert data["rotations"].shape == (f, j, 4) and data["translations"].shape == (f, j, 3)
    assert np.abs(data["world_positions"] - original.world_positions()).max() <= EPS
    assert list(data["joint_names"]) == list(original.skeleton.names)
    assert data["parents"].tolist() == original.skeleton.parents.tolist()
    assert float(data["frame_time"]) == pytest.approx(original.frame_time)


def test_append_and_verify(archive: Path, src: Path, tmp_path: Path, capsys) -> None:
    extra = tmp_path / "extra" / "new.bvh"
    extra.parent.mkdir()
    write_bvh(synthetic_library(1, seed=99, seconds=(1.0, 1.5))[0], extra)
    archive = Path(shutil.copytree(archive, tmp_path / "copy"))  # the module's archive stays as packed
    code, report = _json(capsys, ["append", str(archive), str(extra), str(sorted(src.rglob("*.bvh"))[0]), "--json"])
    assert code == 0 and [c["clip_id"] for c in report["packed"]] == ["new"] and len(report["duplicates"]) == 1
    code, verified = _json(capsys, ["verify", str(archive), "--json"])
    assert code == 0 and verified["ok"] and verified["clips_checked"] == 6  # 4 + new + the duplicate's alias


def test_verify_reports_damage_exit_1(archive: Path, tmp_path: Path, capsys) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(archive, copy)
    shard = sorted((copy / "shards").iterdir())[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    code, verified = _json(capsys, ["verify", str(copy), "--json"])
    assert code == 1 and len(verified["damaged"]) == 1


def test_demo(tmp_path: Path, capsys) -> None:
    assert main(["demo", "--out", str(tmp_path), "--clips", "3"]) == 0
    out = capsys.readouterr().out
    assert "TOTAL" in out and "vs_acl_raw" in out
    assert (tmp_path / "archive" / "manifest.json").is_file()
    assert len(list((tmp_path / "roundtrip").rglob("*.bvh"))) == 1


def test_pack_with_rdoq_is_smaller_and_appends_alike(archive: Path, src: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    code, report = _json(capsys, ["pack", str(src), "-o", str(out), "--rdoq", "both", "--json"])
    assert code == 0 and len(report["packed"]) == 4
    assert all(c["max_error"] <= EPS for c in report["packed"])
    size = lambda a: sum(p.stat().st_size for p in (Path(a) / "shards").rglob("*") if p.is_file())  # noqa: E731
    assert size(out) < size(archive)
    code, verified = _json(capsys, ["verify", str(out), "--json"])
    assert code == 0 and verified["ok"]
    extra = tmp_path / "new.bvh"
    write_bvh(synthetic_library(1, seed=98, seconds=(1.0, 1.5))[0], extra)
    assert main(["append", str(out), str(extra), "--rdoq", "off"]) == 2  # the archive's own settings only
    plain = Path(shutil.copytree(archive, tmp_path / "plain"))
    assert main(["append", str(plain), str(extra), "--rdoq", "off"]) == 0  # an archive packed without it
