"""The archive at its edges (issue 14): held poses keep their frames, writers refuse archives
whose manifest and index disagree and never delete what the index uses, no path read from an
archive leads out of it, the manifest is checked key by key, a full disk leaves the archive as
it was, leftovers of killed writes do not pile up, duplicates keep their ids as aliases, and
``fps == 120`` matches 120 Hz files. Where a user sees the outcome, the CLI runs in a subprocess.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mocap_archive.archive import Archive, append, pack
from mocap_archive.archive.index import nominal_fps, write_table
from mocap_archive.archive.layout import MANIFEST_NAME, new_file_name
from mocap_archive.archive.state import state_counts
from mocap_archive.bvh import read_bvh
from mocap_archive.codec import Encoder
from mocap_archive.errors import (
    ArchiveWriteError,
    CorruptArchiveError,
    CorruptClipError,
    InconsistentArchiveError,
    MocapArchiveError,
)
from mocap_archive.synthetic import tiny_rig_hierarchy

EPS = 0.01
REPO = Path(__file__).resolve().parent.parent
FORMAT1 = REPO / "tests" / "data" / "format1"
HIERARCHY = tiny_rig_hierarchy(1)  # Hips (6 channels), Spine (3), End Site: three joints
BROKEN = "HIERARCHY\nROOT Hips\n{\n"


def bvh_text(frames: int, seed: int, *, still: bool = False, frame_time: str = "0.0333333") -> str:
    rng = np.random.default_rng(seed)
    m = np.round(np.cumsum(rng.normal(0, 2.0, (frames, 9)), axis=0), 4)
    if still:
        m[:] = m[0]
    rows = "".join(" ".join(f"{v:.4f}" for v in r) + "\n" for r in m)
    return f"{HIERARCHY}Frames: {frames}\nFrame Time: {frame_time}\n{rows}"


def write_clips(folder: Path, clips: dict[str, str]) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in clips.items():
        (folder / f"{name}.bvh").write_text(text)
    return [folder / f"{name}.bvh" for name in clips]


def cli(*args: object) -> subprocess.CompletedProcess:
    """``mocap-archive ARGS`` in a subprocess, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "mocap_archive.cli.main", *map(str, args)],
        capture_output=True, text=True, timeout=300, cwd=REPO,
    )


def one_line_error(result: subprocess.CompletedProcess) -> str:
    """The CLI failed with exit code 1 and one error line, no traceback."""
    assert result.returncode == 1, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    errors = [ln for ln in result.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1, result.stderr
    return errors[0]


def manifest_of(root: Path) -> dict:
    return json.loads((root / MANIFEST_NAME).read_text())


def write_manifest(root: Path, m: dict) -> None:
    (root / MANIFEST_NAME).write_text(json.dumps(m, indent=2))


def rewrite_index(root: Path, edit: Callable[[list[dict]], list[dict]], *, fix_counts: bool = True) -> None:
    """Replace the committed index by ``edit`` of its rows, under a new name with a correct
    manifest checksum (and counts), so only what ``edit`` changed is wrong."""
    m = manifest_of(root)
    table = pq.read_table(root / m["index"])
    new = pa.Table.from_pylist(edit(table.to_pylist()), schema=table.schema)
    name = new_file_name("index", "clips", m["generation"], ".parquet", part=1)
    sums = m["extra"]["checksums"]
    del sums[m["index"]]
    sums[name] = write_table(new, root / name)
    m["index"] = name
    if fix_counts:
        m["counts"] = state_counts(new, pq.read_table(root / m["skeletons"]), tuple(m["shards"]))
    write_manifest(root, m)


def files_under(root: Path) -> dict[str, bytes]:
    """Every regular file below ``root`` (symlinks not followed), with its bytes."""
    out = {}
    for dirpath, _, names in os.walk(root):
        for name in names:
            p = Path(dirpath) / name
            if p.is_file() and not p.is_symlink():
                out[str(p.relative_to(root))] = p.read_bytes()
    return out


def fresh_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> Path:
    """A held pose (250 identical frames), a T-pose (3 identical frames), a 120 Hz walk and a
    copy of it under another name, and two 30 Hz clips."""
    src = tmp_path_factory.mktemp("edges") / "src"
    walk = bvh_text(40, 1, frame_time="0.00833333")
    write_clips(src, {
        "held": bvh_text(250, 2, still=True),
        "tpose": bvh_text(3, 3, still=True),
        "walk120": walk,
        "walk120_copy": walk,
        "run": bvh_text(30, 4),
        "jump": bvh_text(25, 5),
    })
    return src


@pytest.fixture(scope="module")
def packed(sources: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("edges-archive") / "a.mca"
    report = pack(sources, out, shard_bytes=700)
    assert report.ok and len(report.packed) == 5
    assert len(Archive.open(out).manifest.shards) >= 3
    return out


@pytest.fixture
def archive(packed: Path, tmp_path: Path) -> Path:
    """A private copy of the packed archive."""
    return fresh_copy(packed, tmp_path / "copy.mca")


@pytest.fixture(scope="module")
def more(tmp_path_factory) -> Path:
    return write_clips(tmp_path_factory.mktemp("more") / "more", {"extra": bvh_text(12, 9)})[0]


# ---------------------------------------------------------------------- 0: frames of held poses


def test_held_poses_decode_to_every_frame(packed: Path, sources: Path, tmp_path: Path) -> None:
    archive = Archive.open(packed)
    for cid, frames in (("held", 250), ("tpose", 3)):
        original = read_bvh(sources / f"{cid}.bvh")
        assert archive.row(cid)["frames"] == frames
        decoded = archive.decode(cid)
        assert decoded.rotations.shape == (frames, 3, 4) and decoded.translations.shape == (frames, 3, 3)
        err = np.linalg.norm(decoded.world_positions() - original.world_positions(), axis=-1).max()
        assert err <= EPS
        assert archive.decode(cid, slice(1, 3)).num_frames == 2
        assert archive.get_clip(cid).num_frames == frames
        assert [d.num_frames for _, d in archive.decode_many([cid, "run"]).items()] == [frames, 30]
    assert archive.verify().ok


def test_held_pose_from_an_archive_written_before_the_fix(tmp_path: Path) -> None:
    """The bug was in the decoder: older archives hold the right frame count and decode fully now."""
    archive = Archive.open(fresh_copy(FORMAT1 / "archive", tmp_path / "old"))
    assert archive.decode("still").num_frames == archive.row("still")["frames"] == 3


def test_cli_get_writes_every_frame_of_a_held_pose(packed: Path, tmp_path: Path) -> None:
    out = tmp_path / "held.bvh"
    result = cli("get", packed, "held", "-o", out)
    assert result.returncode == 0, result.stderr
    assert "Frames: 250" in out.read_text() and read_bvh(out).num_frames == 250
    npz = tmp_path / "tpose.npz"
    result = cli("get", packed, "tpose", "-o", npz, "--frames", "0:3")
    assert result.returncode == 0, result.stderr
    data = np.load(npz)
    assert data["rotations"].shape == (3, 3, 4) and data["world_positions"].shape == (3, 3, 3)


@pytest.mark.parametrize("column, delta", [("frames", 1), ("frames", -1), ("joints", 1)])
def test_verify_checks_frames_and_joints_against_the_index(archive: Path, column: str, delta: int) -> None:
    def edit(rows: list[dict]) -> list[dict]:
        for r in rows:
            if r["clip_id"] in ("run", "held"):
                r[column] += delta
        return rows

    rewrite_index(archive, edit)
    report = Archive.open(archive).verify()
    assert set(report.damaged) == {"run", "held"} and not report.problems
    assert all(column[:-1] in reason for reason in report.damaged.values()), report.damaged
    with pytest.raises(CorruptClipError, match="index row says"):
        Archive.open(archive).decode("held")


# ---------------------------------------------------------------------- 1: manifest vs index


def _retype_one_shard(archive: Path) -> str:
    """Change one character of the first shard's name in the manifest; returns the real name."""
    m = manifest_of(archive)
    real = m["shards"][0]["file"]
    last = real[-5]
    m["shards"][0]["file"] = real[:-5] + ("0" if last != "0" else "1") + ".bin"
    write_manifest(archive, m)
    return real


def test_cli_append_refuses_a_manifest_that_disagrees_with_the_index(archive: Path, more: Path, sources: Path) -> None:
    real = _retype_one_shard(archive)
    before = files_under(archive)
    verify = cli("verify", archive)
    assert verify.returncode == 1 and "missing" in verify.stderr
    line = one_line_error(cli("append", archive, more))
    assert "disagree" in line and "verify" in line
    line = one_line_error(cli("pack", sources, "-o", archive, "--overwrite"))
    assert "disagree" in line
    after = files_under(archive)
    assert after.keys() >= before.keys() - {".lock"} and all(after[k] == v for k, v in before.items())
    assert real in after  # the shard the index uses is still there, byte for byte


@pytest.mark.parametrize(
    "edit",
    [
        "shard bytes", "shard clips", "counts.frames", "counts.coded_bytes", "counts.bvh_bytes",
        "drop a shard", "swap shard names",
    ],
)
def test_writers_refuse_every_disagreement_and_delete_nothing(archive: Path, more: Path, edit: str) -> None:
    m = manifest_of(archive)
    if edit == "shard bytes":
        m["shards"][1]["bytes"] += 1
    elif edit == "shard clips":
        m["shards"][1]["clips"] += 1
    elif edit.startswith("counts."):
        m["counts"][edit.split(".")[1]] += 1
    elif edit == "drop a shard":
        del m["shards"][-1]
        m["counts"]["shards"] -= 1
    else:
        m["shards"][0]["file"], m["shards"][1]["file"] = m["shards"][1]["file"], m["shards"][0]["file"]
    write_manifest(archive, m)
    before = files_under(archive)
    assert Archive.open(archive).verify().problems
    with pytest.raises(InconsistentArchiveError, match="disagree"):
        append(archive, [more])
    with pytest.raises(InconsistentArchiveError):
        pack([more], archive, overwrite=True)
    after = files_under(archive)
    assert all(after[k] == v for k, v in before.items())


def test_rows_naming_a_shard_the_manifest_does_not_list(archive: Path, more: Path) -> None:
    """The same disagreement seen from the index: those clips are damaged, the writers refuse."""
    m = manifest_of(archive)
    hidden = m["shards"][-1]["file"]
    m["shards"] = m["shards"][:-1]
    m["counts"]["shards"] -= 1
    write_manifest(archive, m)
    archive_ = Archive.open(archive)
    rows = archive_.query(None, ["clip_id", "shard"]).to_pylist()
    lost = {r["clip_id"] for r in rows if r["shard"] == hidden}
    report = archive_.verify()
    assert set(report.damaged) == lost and any("does not list" in p for p in report.problems)
    with pytest.raises(InconsistentArchiveError):
        append(archive, [more])
    assert (archive / hidden).is_file()


# ---------------------------------------------------------------------- 2: paths stay inside


@pytest.fixture
def outside(tmp_path: Path, packed: Path) -> Path:
    """A folder next to the archive with valid copies of its files (and of a leftover-looking
    shard), so a path that escapes would find something readable, or deletable."""
    out = tmp_path / "outside"
    out.mkdir()
    m = manifest_of(packed)
    shutil.copy(packed / m["shards"][0]["file"], out / "x.bin")
    shutil.copy(packed / m["index"], out / "clips.parquet")
    shutil.copy(packed / m["skeletons"], out / "s.parquet")
    (out / "shard-000001-0000-0badf00d.bin").write_bytes(b"keep me")
    return out


@pytest.mark.parametrize(
    "key, value",
    [
        ("index", "../outside/clips.parquet"),
        ("index", "{outside}/clips.parquet"),
        ("index", "index/../../outside/clips.parquet"),
        ("index", "/etc/passwd"),
        ("skeletons", "../outside/s.parquet"),
        ("shard", "../outside/x.bin"),
        ("shard", "{outside}/x.bin"),
        ("shard", "shards/../../outside/x.bin"),
        ("shard", "/dev/zero"),
    ],
)
def test_manifest_paths_must_stay_inside(archive: Path, outside: Path, key: str, value: str) -> None:
    value = value.format(outside=outside)
    m = manifest_of(archive)
    if key == "shard":
        m["shards"][0]["file"] = value
    else:
        m["extra"]["checksums"][value] = m["extra"]["checksums"].pop(m[key])  # only the path is wrong
        m[key] = value
    write_manifest(archive, m)
    with pytest.raises(CorruptArchiveError, match="not a file of the archive"):
        Archive.open(archive)


@pytest.mark.parametrize("shard", ["../outside/x.bin", "{outside}/x.bin", "/dev/zero", "shards/../../outside/x.bin"])
def test_index_row_paths_must_stay_inside(archive: Path, outside: Path, more: Path, shard: str) -> None:
    shard = shard.format(outside=outside)
    first = manifest_of(archive)["shards"][0]["file"]

    def edit(rows: list[dict]) -> list[dict]:
        for r in rows:
            if r["shard"] == first and r["offset"] == 0:
                r["shard"] = shard
        return rows

    rewrite_index(archive, edit)
    a = Archive.open(archive)
    (victim,) = [r["clip_id"] for r in a.query(None, ["clip_id", "shard"]).to_pylist() if r["shard"] == shard]
    with pytest.raises(CorruptClipError, match="not one the manifest lists"):
        a.decode(victim)
    report = a.verify()
    assert victim in report.damaged and report.problems
    before = files_under(outside)
    with pytest.raises(InconsistentArchiveError):
        append(archive, [more])
    assert files_under(outside) == before


def test_symlinked_shard_folder_is_neither_read_nor_written(archive: Path, outside: Path, more: Path) -> None:
    real = outside / "shards"
    shutil.move(archive / "shards", real)
    (archive / "shards").symlink_to(real)
    shutil.copy(outside / "shard-000001-0000-0badf00d.bin", real)  # looks like a leftover
    before = files_under(outside)
    a = Archive.open(archive)
    with pytest.raises(CorruptClipError, match="outside"):
        a.decode("run")
    assert set(a.verify().damaged) == set(a.clip_ids)
    line = one_line_error(cli("append", archive, more))
    assert "symlink" in line
    assert files_under(outside) == before


def test_lengths_are_checked_against_the_real_file(archive: Path) -> None:
    """A shard symlinked to /dev/zero, and a length of 2^50: clean errors, nothing allocated."""
    m = manifest_of(archive)
    zero = "shards/shard-000009-0000-00000000.bin"
    (archive / zero).symlink_to("/dev/zero")
    m["shards"].append({"file": zero, "bytes": 6 << 30, "clips": 1})
    m["shards"][0]["bytes"] = 2**50
    m["counts"]["shards"] += 1
    write_manifest(archive, m)
    first = m["shards"][0]["file"]

    def edit(rows: list[dict]) -> list[dict]:
        huge = next(r for r in rows if r["shard"] == first and r["offset"] == 0)
        huge["length"] = 2**50
        next(r for r in rows if r is not huge).update(shard=zero, offset=0, length=6 << 30)
        return rows

    rewrite_index(archive, edit, fix_counts=False)
    a = Archive.open(archive)
    lengths = {r["clip_id"]: r["length"] for r in a.query(None, ["clip_id", "length"]).to_pylist()}
    (huge_id,) = [cid for cid, n in lengths.items() if n == 2**50]
    (zero_id,) = [cid for cid, n in lengths.items() if n == 6 << 30]
    with pytest.raises(CorruptClipError, match="outside"):
        a.decode(zero_id)
    with pytest.raises(CorruptClipError, match="truncated"):
        a.decode(huge_id)
    report = a.verify()
    assert {zero_id, huge_id} <= set(report.damaged)


def test_special_files_never_block_or_leak(archive: Path) -> None:
    """A FIFO in place of a shard, a manifest that is a symlink: errors, not hangs."""
    a = Archive.open(archive)
    shard = a.row("run")["shard"]
    (archive / shard).unlink()
    os.mkfifo(archive / shard)
    old = signal.signal(signal.SIGALRM, lambda *_: pytest.fail("a read blocked on a FIFO"))
    signal.alarm(20)
    try:
        with pytest.raises(CorruptClipError, match="not a regular file"):
            Archive.open(archive).decode("run")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    (archive / "real-manifest.json").write_text((archive / MANIFEST_NAME).read_text())
    (archive / MANIFEST_NAME).unlink()
    (archive / MANIFEST_NAME).symlink_to(archive / "real-manifest.json")
    with pytest.raises(CorruptArchiveError, match="symlink"):
        Archive.open(archive)


# ---------------------------------------------------------------------- 3: the manifest, strictly


def test_renamed_checksum_key_does_not_switch_the_check_off(archive: Path) -> None:
    m = manifest_of(archive)
    sums = m["extra"]["checksums"]
    sums[m["skeletons"] + "x"] = sums.pop(m["skeletons"])
    write_manifest(archive, m)
    with pytest.raises(CorruptArchiveError, match="checksums"):
        Archive.open(archive)


@pytest.mark.parametrize(
    "path, value",
    [
        (("surprise",), 1),
        (("updated_at",), None),  # None: delete the key
        (("generation",), "2"),
        (("generation",), True),
        (("generation",), -1),
        (("counts", "clips"), 6.0),
        (("counts", "extra"), 1),
        (("counts", "frames"), None),
        (("shards", 0, "bytes"), 1.5),
        (("shards", 0, "more"), 1),
        (("shards", 0, "file"), 7),
        (("format_version",), 2.0),
        (("extra", "notes"), "x"),
        (("extra", "checksums"), []),
        (("codec",), ["zstd"]),
        (("codec", "error_bound"), {"v": 1}),
        (("created_at",), "yesterday"),
        (("index",), 3),
    ],
)
def test_manifest_fields_are_checked(archive: Path, path: tuple, value: object) -> None:
    m = manifest_of(archive)
    target = m
    for key in path[:-1]:
        target = target[key]
    if value is None:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    write_manifest(archive, m)
    with pytest.raises(CorruptArchiveError):
        Archive.open(archive)


def test_archives_written_before_these_changes_still_work(tmp_path: Path, more: Path) -> None:
    root = fresh_copy(FORMAT1 / "archive", tmp_path / "old")
    src = FORMAT1 / "src"
    a = Archive.open(root)
    assert sorted(a.clip_ids) == ["copy", "pose30", "still"]
    assert a.query("fps == 120", ["clip_id"]).column("clip_id").to_pylist() == ["copy"]
    assert a.row("copy")["fps_exact"] == pytest.approx(1 / 0.00833333)
    assert a.query("alias_of is null").num_rows == 3 and a.verify().ok
    for cid in a.clip_ids:
        err = np.linalg.norm(a.decode(cid).world_positions() - read_bvh(src / f"{cid}.bvh").world_positions(), axis=-1)
        assert err.max() <= EPS
    report = append(root, [src / "walk120.bvh", more])  # walk120 was skipped as a duplicate back then
    assert [c.clip_id for c in report.packed] == ["extra"]
    assert [(d.clip_id, d.duplicate_of, d.alias) for d in report.duplicates] == [("walk120", "copy", True)]
    b = Archive.open(root)
    assert sorted(b.clip_ids) == ["copy", "extra", "pose30", "still", "walk120"] and b.verify().ok
    np.testing.assert_array_equal(b.decode("walk120").rotations, b.decode("copy").rotations)


# ---------------------------------------------------------------------- 4: a full disk


class _FullDisk(Exception):
    pass


def _enospc(path: object = "") -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


class _FillingFile:
    """A file object whose writes fail with ENOSPC after ``room`` bytes (the rest is lost)."""

    def __init__(self, f, room: int) -> None:
        self._f, self._room = f, room

    def write(self, data) -> int:
        if len(data) > self._room:
            self._f.write(data[: self._room])
            self._room = 0
            raise _enospc()
        self._room -= len(data)
        return self._f.write(data)

    def __getattr__(self, name: str):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


def _inject_full_disk(monkeypatch, where: str) -> str:
    """Make the disk fill up at one write site; returns what the error must name."""
    import pyarrow.parquet

    import mocap_archive.archive.layout as layout
    import mocap_archive.archive.shards as shards

    real_open = open
    if where == "shard":
        monkeypatch.setattr(shards, "open", lambda p, mode="r", *a, **k: _FillingFile(real_open(p, mode, *a, **k), 50),
                            raising=False)
        return "shards/shard-"
    if where == "fsync":
        monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(_enospc()))
        return "shards/shard-"
    if where == "parquet":
        real = pyarrow.parquet.write_table

        def half(table, path, **kw) -> None:
            real(table, path, **kw)
            data = Path(path).read_bytes()
            Path(path).write_bytes(data[: len(data) // 2])
            raise _enospc(path)

        monkeypatch.setattr(pyarrow.parquet, "write_table", half)
        return "index/clips-"
    assert where == "manifest"
    monkeypatch.setattr(layout, "open", lambda p, mode="r", *a, **k: _FillingFile(real_open(p, mode, *a, **k), 10),
                        raising=False)
    return ".manifest-"


@pytest.mark.parametrize("where", ["shard", "fsync", "parquet", "manifest"])
def test_full_disk_during_append_leaves_the_archive_as_it_was(archive: Path, more: Path, monkeypatch, where: str) -> None:
    before = files_under(archive)
    names = _inject_full_disk(monkeypatch, where)
    with pytest.raises(ArchiveWriteError, match=rf"^no space left on device while writing \S*{names}.*left as it was"):
        append(archive, [more])
    monkeypatch.undo()
    after = files_under(archive)
    assert after.keys() - {".lock"} == before.keys() - {".lock"}  # every partial file removed
    assert all(after[k] == v for k, v in before.items())
    assert Archive.open(archive).verify().ok


@pytest.mark.parametrize("where", ["shard", "parquet", "manifest"])
def test_full_disk_during_a_first_pack_leaves_nothing(sources: Path, tmp_path: Path, monkeypatch, where: str) -> None:
    out = tmp_path / "new.mca"
    _inject_full_disk(monkeypatch, where)
    with pytest.raises(ArchiveWriteError, match="no space left on device"):
        pack(sources, out)
    assert not out.exists()


_FILL_DRIVER = r"""
import contextlib, io, json, os, shutil, subprocess, sys
mnt, archive, more = sys.argv[1:]
subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "none", mnt], check=True)
from mocap_archive.cli.main import main
from mocap_archive.archive import Archive
page = os.statvfs(mnt).f_frsize
results = []
for free in range(0, 12):
    for p in os.listdir(mnt):
        shutil.rmtree(os.path.join(mnt, p)) if os.path.isdir(os.path.join(mnt, p)) else os.unlink(os.path.join(mnt, p))
    root = os.path.join(mnt, "a")
    shutil.copytree(archive, root)
    st = os.statvfs(mnt)
    with open(os.path.join(mnt, "fill"), "wb") as f:
        f.write(b"\0" * (st.f_bavail * st.f_frsize - free * page))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            code = main(["append", root, more])
        except BaseException as exc:
            code = repr(exc)
    a = Archive.open(root)
    named = {s.file for s in a.manifest.shards} | {a.manifest.index, a.manifest.skeletons}
    stray = sorted(f"{d}/{n}" for d in ("shards", "index") for n in os.listdir(os.path.join(root, d)) if f"{d}/{n}" not in named)
    stray += [n for n in os.listdir(root) if n.startswith(".manifest-")]
    results.append({"free": free, "code": code, "stderr": err.getvalue(), "clips": len(a), "ok": a.verify().ok, "stray": stray})
print(json.dumps(results))
"""


def _can_mount_tmpfs(tmp_path: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=64k none {tmp_path}"],
                           capture_output=True)
    return probe.returncode == 0


@pytest.mark.slow
def test_cli_append_on_a_really_full_disk(packed: Path, more: Path, tmp_path: Path) -> None:
    """A tiny tmpfs (in a user and mount namespace), filled to leave 0..11 pages: every append
    either commits or fails with one line naming the file, and the archive stays whole."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if not _can_mount_tmpfs(mnt):
        pytest.skip("cannot mount a tmpfs in a user namespace here (unshare -rm)")
    run = subprocess.run(["unshare", "-rm", sys.executable, "-c", _FILL_DRIVER, str(mnt), str(packed), str(more)],
                         capture_output=True, text=True, timeout=600, cwd=REPO)
    assert run.returncode == 0, run.stderr[-3000:]
    results = json.loads(run.stdout.strip().splitlines()[-1])
    failed_on = set()
    for r in results:
        assert r["ok"] and r["stray"] == [], r
        if r["code"] == 0:
            assert r["clips"] == 7, r
            continue
        assert r["code"] == 1 and r["clips"] == 6, r
        (line,) = [ln for ln in r["stderr"].splitlines() if "error:" in ln]
        assert "no space left on device while writing" in line.lower() and "left as it was" in line, line
        failed_on.add(Path(line.split(" while writing ")[1].split(";")[0]).name.split("-")[0])
    assert results[0]["code"] == 1 and results[-1]["code"] == 0, results
    print(f"\nfull-disk appends (free pages, exit code): {[(r['free'], r['code']) for r in results]}; "
          f"failed writing {sorted(failed_on)}")
    assert {"shard", "clips", ".manifest"} <= failed_on, failed_on


# ---------------------------------------------------------------------- 8: leftovers


def test_leftovers_are_cleared_by_the_next_writer_even_without_a_commit(archive: Path, tmp_path: Path) -> None:
    leftovers = [
        archive / "shards" / "shard-000009-0000-deadbeef.bin",
        archive / "shards" / "shard-w01-00003-000009-0000-deadbeef.bin",
        archive / "index" / "clips-000009-0000-deadbeef.parquet",
        archive / ".manifest-000009-deadbeef.tmp",
    ]
    for p in leftovers:
        p.write_bytes(b"half a write")
    mine = [archive / "shards" / "notes.bin", archive / "shards" / "README.txt", archive / "index" / "mine.parquet"]
    for p in mine:
        p.write_bytes(b"put here by hand")
    broken = write_clips(tmp_path / "bad", {"broken": BROKEN})
    report = append(archive, broken)  # nothing to commit: every file fails
    assert [f.clip_id for f in report.failed] == ["broken"] and Archive.open(archive).manifest.generation == 1
    assert not any(p.exists() for p in leftovers)
    assert all(p.exists() for p in mine)  # not a name writers make: never deleted


# ---------------------------------------------------------------------- 11: duplicates as aliases


def test_duplicates_keep_their_ids_as_aliases(packed: Path, sources: Path, tmp_path: Path) -> None:
    a = Archive.open(packed)
    row = a.row("walk120_copy")
    assert row["alias_of"] == "walk120" and row["source_path"] == str(sources / "walk120_copy.bvh")
    assert a.query("alias_of == 'walk120'", ["clip_id"]).column("clip_id").to_pylist() == ["walk120_copy"]
    np.testing.assert_array_equal(a.decode("walk120_copy").rotations, a.decode("walk120").rotations)
    stored = a.query("alias_of is null")
    assert a.manifest.counts == {**a.manifest.counts, "clips": 6, "frames": sum(stored.column("frames").to_pylist())}
    assert sum(s.clips for s in a.manifest.shards) == 5 and a.info()["aliases"] == 1
    report = a.verify()
    assert report.ok and report.clips_checked == 6


def test_cli_get_and_ls_by_an_alias(packed: Path, tmp_path: Path) -> None:
    out = tmp_path / "copy.bvh"
    result = cli("get", packed, "walk120_copy", "-o", out)
    assert result.returncode == 0, result.stderr
    assert read_bvh(out).num_frames == 40
    result = cli("ls", packed, "--columns", "clip_id,alias_of", "--json")
    assert result.returncode == 0, result.stderr
    assert {r["clip_id"]: r["alias_of"] for r in json.loads(result.stdout)}["walk120_copy"] == "walk120"


def test_alias_rules_on_append(archive: Path, sources: Path, tmp_path: Path, monkeypatch) -> None:
    walk = (sources / "walk120.bvh").read_bytes()
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "walk120.bvh").write_bytes(walk)  # same id, same bytes: already there
    (tmp_path / "x" / "again.bvh").write_bytes(walk)  # a new id for stored bytes: an alias
    (tmp_path / "x" / "run.bvh").write_bytes(walk)  # 'run' holds other motion: a collision
    report = append(archive, [tmp_path / "x" / n for n in ("walk120.bvh", "again.bvh", "run.bvh")])
    assert [(d.clip_id, d.duplicate_of, d.alias) for d in report.duplicates] == [
        ("walk120", "walk120", False), ("again", "walk120", True)
    ]
    (fail,) = report.failed
    assert fail.clip_id == "run" and fail.error == "ClipIdCollision" and "stored as 'walk120'" in fail.reason
    a = Archive.open(archive)
    assert a.row("again")["alias_of"] == "walk120" and a.verify().ok
    # a copy of a file that fails to encode fails with it, and leaves no alias behind
    (tmp_path / "y").mkdir()
    for name in ("new", "new_copy"):
        (tmp_path / "y" / f"{name}.bvh").write_text(bvh_text(20, 77))
    real = Encoder.encode_batch
    monkeypatch.setattr(Encoder, "encode_batch", lambda self, clips, **kw: [MocapArchiveError("cannot meet the bound")
                                                                           for _ in real(self, clips, **kw)])
    report = append(archive, tmp_path / "y")
    assert [(f.clip_id, f.error) for f in report.failed] == [("new", "MocapArchiveError"), ("new_copy", "MocapArchiveError")]
    assert "same bytes as 'new'" in report.failed[1].reason and not report.duplicates
    assert "new_copy" not in Archive.open(archive)


# ---------------------------------------------------------------------- fps


@pytest.mark.parametrize(
    "text, fps",
    [
        ("0.00833333", 120.0), ("0.008333", 120.0), (".0083333", 120.0), ("0.0083", 120.0),
        ("8.333333e-03", 120.0), ("0.008342", 119.88), ("0.0333333", 30.0), ("0.033333", 30.0),
        ("0.0333667", 29.97), ("0.041667", 24.0), ("0.0416833", 23.99), ("0.04", 25.0), ("0.5", 2.0), ("1", 1.0),
        ("0.03", 33.333), ("0.016666666666666666", 60.0), ("0.0166833", 59.94), ("5e-324", float("inf")),
    ],
)
def test_nominal_fps(text: str, fps: float) -> None:
    assert nominal_fps(float(text), text) == fps
    assert np.isnan(nominal_fps(0.0, "0")) and np.isnan(nominal_fps(float("nan"), "nan"))


def test_query_fps_uses_the_nominal_rate(packed: Path) -> None:
    a = Archive.open(packed)
    assert sorted(a.query("fps == 120", ["clip_id"]).column("clip_id").to_pylist()) == ["walk120", "walk120_copy"]
    assert a.query("fps = 120").num_rows == 2  # '=' is a synonym of '=='
    assert a.query("fps == 30").num_rows == 4
    row = a.row("walk120")
    assert row["fps_exact"] == 1 / row["frame_time"] and row["frame_time_text"] == "0.00833333"


def test_cli_query_where_fps_equals_120(packed: Path) -> None:
    result = cli("query", packed, "--where", "fps == 120 and alias_of is null", "--columns", "clip_id,fps", "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == [{"clip_id": "walk120", "fps": 120.0}]


@pytest.mark.realdata
def test_real_120hz_files_match_fps_120(dev_root: Path, tmp_path: Path) -> None:
    cmu = sorted((dev_root / "cmu-cgspeed-120hz").rglob("*.bvh"))[:2]
    ntsc = [p for p in sorted(dev_root.rglob("*.bvh")) if b"Frame Time: 0.008342" in p.read_bytes()[:100000]][:1]
    pack(cmu + ntsc, tmp_path / "a", clip_ids=[f"c{i}" for i in range(len(cmu))] + ["ntsc"] * len(ntsc))
    a = Archive.open(tmp_path / "a")
    assert sorted(a.query("fps == 120", ["clip_id"]).column("clip_id").to_pylist()) == ["c0", "c1"]
    if ntsc:
        assert a.query("fps == 119.88", ["clip_id"]).column("clip_id").to_pylist() == ["ntsc"]


def test_a_shard_swapped_for_a_symlink_after_a_read_is_not_followed(archive: Path, outside: Path) -> None:
    """The reader checks each shard's real path once; a shard replaced by a symlink to a file
    outside the archive afterwards is refused, not read."""
    a = Archive.open(archive)
    a.decode("run")
    shard = archive / a.row("run")["shard"]
    target = outside / "elsewhere.bin"
    shutil.copy(shard, target)
    shard.unlink()
    shard.symlink_to(target)
    with pytest.raises(CorruptClipError, match="cannot read|outside"):
        a.decode("run")
