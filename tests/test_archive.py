"""Archive: pack, query, decode within the bound, append, duplicates, damage, crash safety."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mocap_archive.archive import Archive, ArchiveNotFoundError, QuerySyntaxError, append, pack
from mocap_archive.archive.layout import MANIFEST_NAME
from mocap_archive.archive.query import parse_where
from mocap_archive.bvh import read_bvh, write_bvh
from mocap_archive.codec import CodecSettings
from mocap_archive.errors import ArchiveExistsError, CorruptClipError
from mocap_archive.synthetic import synthetic_library

EPS = 0.01
BAD_BVH = "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 3 Xposition Yposition Zposition\n}\nMOTION\nFrames: 2\nFrame Time: 0.01\n1 2 3\n4 oops 6\n"


def _max_world_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=-1).max())


@pytest.fixture(scope="module")
def library(tmp_path_factory) -> Path:
    """Eight synthetic BVH files under ``src/synthetic/`` (ids ``synthetic/<style>_<i>``)."""
    src = tmp_path_factory.mktemp("lib") / "src"
    for clip in synthetic_library(8, seed=3, seconds=(1.0, 3.0)):
        path = src / f"{clip.source}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bvh(clip, path)
    return src


@pytest.fixture(scope="module")
def packed(library: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("arc") / "archive"
    report = pack(library, out, shard_bytes=16 << 10)  # small shards: several files
    assert report.ok and len(report.packed) == 8
    return out


def _files(library: Path) -> dict[str, Path]:
    return {p.relative_to(library).with_suffix("").as_posix(): p for p in library.rglob("*.bvh")}


def test_decode_each_clip_within_bound(packed: Path, library: Path) -> None:
    archive = Archive.open(packed)
    files = _files(library)
    assert sorted(archive.clip_ids) == sorted(files)
    assert len(archive.manifest.shards) > 1
    for clip_id, path in files.items():
        original = read_bvh(path)
        decoded = archive.decode(clip_id)
        assert decoded.num_frames == original.num_frames
        assert _max_world_error(decoded.world_positions(), original.world_positions()) <= EPS


def test_index_rows_match_the_files(packed: Path, library: Path) -> None:
    archive = Archive.open(packed)
    for clip_id, path in _files(library).items():
        clip = read_bvh(path)
        row = archive.row(clip_id)
        assert row["frames"] == clip.num_frames
        assert row["fps"] == pytest.approx(clip.fps)
        assert row["frame_time_text"] == clip.frame_time_text
        assert row["joints"] == clip.skeleton.num_joints
        assert row["skeleton_id"] == clip.skeleton.fingerprint
        assert row["bvh_bytes"] == path.stat().st_size
        assert row["max_error"] <= EPS and row["error_bound"] == EPS
    skeletons = pq.read_table(archive.skeletons_path)
    assert skeletons.num_rows == len(set(archive.index.column("skeleton_id").to_pylist()))


def test_query_expressions(packed: Path, library: Path) -> None:
    archive = Archive.open(packed)
    clips = {cid: read_bvh(p) for cid, p in _files(library).items()}
    got = archive.query("frames > 100 and fps == 60", ["clip_id"]).column("clip_id").to_pylist()
    assert sorted(got) == sorted(c for c, clip in clips.items() if clip.num_frames > 100 and clip.fps == 60)
    walk = archive.query("clip_id LIKE 'synthetic/walk%'").column("clip_id").to_pylist()
    assert sorted(walk) == sorted(c for c in clips if c.startswith("synthetic/walk"))
    assert archive.query("startswith(clip_id, 'synthetic/walk')").num_rows == len(walk)
    rest = archive.query("not (clip_id like 'synthetic/walk%') or fps in (30, 120)")
    assert rest.num_rows == sum(not c.startswith("synthetic/walk") or clip.fps in (30, 120) for c, clip in clips.items())
    assert archive.query("bvh_bytes / coded_bytes > 1").num_rows == len(clips)
    assert archive.query(None, ["clip_id", "frames"]).column_names == ["clip_id", "frames"]


@pytest.mark.parametrize(
    "bad", ["frames >", "nosuch > 1", "frames > 1 and", "__import__('os')", "frames = 'x' ;", "clip_id like 3"]
)
def test_query_rejects_bad_expressions(packed: Path, bad: str) -> None:
    with pytest.raises(QuerySyntaxError):
        Archive.open(packed).query(bad)


def test_query_quotes_and_escapes() -> None:
    expr = parse_where("clip_id == 'it''s' or clip_id == \"a\"", ["clip_id"])
    assert "it's" in str(expr)


def test_decode_frame_range_and_get_clip(packed: Path) -> None:
    archive = Archive.open(packed)
    cid = archive.clip_ids[0]
    full = archive.decode(cid)
    part = archive.decode(cid, slice(5, 15))
    np.testing.assert_allclose(part.rotations, full.rotations[5:15])
    clip = archive.get_clip(cid)
    assert clip.num_frames == full.num_frames and clip.skeleton.fingerprint == full.skeleton.fingerprint


def test_refuses_to_overwrite(packed: Path, library: Path, tmp_path: Path) -> None:
    with pytest.raises(ArchiveExistsError):
        pack(library, packed)
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(ArchiveExistsError):
        pack(library, tmp_path, overwrite=True)
    with pytest.raises(ArchiveNotFoundError):
        Archive.open(tmp_path)


def test_overwrite_replaces_and_collects_old_files(library: Path, tmp_path: Path) -> None:
    out = tmp_path / "a"
    pack(library, out)
    old = set((out / "shards").iterdir())
    report = pack(sorted(library.rglob("*.bvh"))[:2], out, overwrite=True)
    archive = Archive.open(out)
    assert len(archive) == 2 and len(report.packed) == 2
    assert not old & set((out / "shards").iterdir())


def test_duplicates_and_bad_file_in_batch(library: Path, tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    first = sorted(library.rglob("*.bvh"))[0]
    (src / "a.bvh").write_bytes(first.read_bytes())
    (src / "b.BVH").write_bytes(first.read_bytes())  # same bytes, upper-case extension
    (src / "broken.bvh").write_text(BAD_BVH)
    (src / "c.bvh").write_bytes(sorted(library.rglob("*.bvh"))[1].read_bytes())
    report = pack(src, tmp_path / "out")
    assert [c.clip_id for c in report.packed] == ["a", "c"]
    assert [(d.clip_id, d.duplicate_of, d.alias) for d in report.duplicates] == [("b", "a", True)]
    (fail,) = report.failed
    assert fail.clip_id == "broken" and fail.line == 11 and fail.error == "BVHParseError"
    assert not report.ok
    archive = Archive.open(tmp_path / "out")
    assert archive.clip_ids == ["a", "c", "b"]  # b: an alias of a, stored once
    assert archive.row("b")["alias_of"] == "a" and archive.row("b")["source_path"] == str(src / "b.BVH")
    assert len(archive.manifest.shards) == 1 and archive.manifest.shards[0].clips == 2
    np.testing.assert_array_equal(archive.decode("b").rotations, archive.decode("a").rotations)


def test_append_reopen_and_collisions(library: Path, tmp_path: Path) -> None:
    files = sorted(library.rglob("*.bvh"))
    out = tmp_path / "a"
    pack(files[:3], out)
    shards_before = {p.name: p.read_bytes() for p in (out / "shards").iterdir()}
    report = append(out, files[3:5] + files[:1])  # two new, one duplicate of a packed file
    assert len(report.packed) == 2 and len(report.duplicates) == 1 and report.ok
    archive = Archive.open(out)
    assert len(archive) == 5 and archive.manifest.generation == 2
    for name, data in shards_before.items():  # committed shards are never rewritten
        assert (out / "shards" / name).read_bytes() == data
    assert len(list((out / "index").iterdir())) == 2  # old index collected
    for path in files[:5]:
        decoded = archive.decode(path.stem)
        assert _max_world_error(decoded.world_positions(), read_bvh(path).world_positions()) <= EPS
    # same id, different bytes: that file fails, nothing else changes
    other = tmp_path / "other" / f"{files[0].stem}.bvh"
    other.parent.mkdir()
    other.write_bytes(files[6].read_bytes())
    clash = append(out, [other])
    assert [f.error for f in clash.failed] == ["ClipIdCollision"]
    assert len(Archive.open(out)) == 5


def test_verify_names_exactly_the_damaged_clip(packed: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(packed, copy)
    archive = Archive.open(copy)
    victim = archive.clip_ids[3]
    row = archive.row(victim)
    shard = copy / row["shard"]
    data = bytearray(shard.read_bytes())
    data[row["offset"] + row["length"] // 2] ^= 0x40
    shard.write_bytes(bytes(data))
    report = Archive.open(copy).verify()
    assert list(report.damaged) == [victim] and report.clips_checked == 8
    with pytest.raises(CorruptClipError):
        archive.decode(victim)
    for cid in archive.clip_ids:
        if cid != victim:
            archive.decode(cid)


def test_crash_leftovers_are_ignored_then_collected(library: Path, tmp_path: Path) -> None:
    files = sorted(library.rglob("*.bvh"))
    out = tmp_path / "a"
    pack(files[:2], out)
    committed = (out / MANIFEST_NAME).read_text()
    # an append that died: half a shard, half an index, an unrenamed manifest naming them
    (out / "shards" / "shard-000002-0000-deadbeef.bin").write_bytes(b"MCAC\x01half")
    (out / "index" / "clips-000002-0000-deadbeef.parquet").write_bytes(b"PAR1trunc")
    stray = json.loads(committed) | {"generation": 2, "index": "index/clips-000002-0000-deadbeef.parquet"}
    (out / ".manifest-000002-deadbeef.tmp").write_text(json.dumps(stray)[:40])
    archive = Archive.open(out)
    assert archive.manifest.generation == 1 and len(archive) == 2 and archive.verify().ok
    append(out, files[2:3])
    leftovers = [p for p in out.rglob("*deadbeef*")]
    assert leftovers == [] and len(Archive.open(out)) == 3


def test_codec_settings_recorded(library: Path, tmp_path: Path) -> None:
    settings = CodecSettings(error_bound=0.05, metric="shell", representation="two-angle")
    pack(sorted(library.rglob("*.bvh"))[:2], tmp_path / "a", settings=settings)
    archive = Archive.open(tmp_path / "a")
    assert archive.manifest.codec == settings.to_dict()
    rows = archive.query(None, ["error_bound", "metric", "representation", "max_error"]).to_pylist()
    assert all(r == {**r, "error_bound": 0.05, "metric": "shell", "representation": "two-angle"} for r in rows)
    assert all(r["max_error"] <= 0.05 for r in rows)


def test_progress_and_explicit_ids(library: Path, tmp_path: Path) -> None:
    files = sorted(library.rglob("*.bvh"))[:3]
    seen = []
    report = pack(files, tmp_path / "a", clip_ids=["x/1", "x/2", "x/3"], batch_samples=1, on_progress=seen.append)
    assert [c.clip_id for c in report.packed] == ["x/1", "x/2", "x/3"]
    # one report per file read, in order, and one per batch (here one file each) encoded and
    # written; reading runs ahead of encoding, so the two kinds interleave as they happen
    assert len(seen) == 6
    read, done = [p.files_read for p in seen], [p.files_done for p in seen]
    assert read == sorted(read) and sorted(set(read)) == [1, 2, 3]
    assert done == sorted(done) and sorted(set(done)) == [0, 1, 2, 3]
    assert all(p.files_done <= p.files_read for p in seen)
    assert (seen[-1].files_done, seen[-1].clips_packed) == (3, 3) and seen[-1].bytes_done == seen[-1].bytes_total


@pytest.mark.realdata
def test_real_clips_within_bound(dev_root: Path, tmp_path: Path) -> None:
    """A sample of real files: every one packs, decodes within the bound, and the index agrees."""
    cmu = sorted((dev_root / "cmu-cgspeed-120hz").rglob("*.bvh"))[:2]
    bandai = sorted((dev_root / "bandai-namco-1").rglob("*.bvh"))[::3][:12]
    report = pack(cmu + bandai, tmp_path / "a")
    assert report.ok and len(report.packed) == len(cmu) + len(bandai)
    archive = Archive.open(tmp_path / "a")
    for path in cmu + bandai:
        original = read_bvh(path)
        row = archive.row(path.stem)
        assert (row["frames"], row["fps"]) == (original.num_frames, pytest.approx(original.fps))
        decoded = archive.decode(path.stem)
        assert _max_world_error(decoded.world_positions(), original.world_positions()) <= EPS
    assert archive.query("fps > 100").num_rows == len(cmu)
