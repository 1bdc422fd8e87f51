"""Corruption: random byte flips in shards, the index tables and the manifest.

Shard damage: verify names exactly the clips whose byte ranges were hit, every other clip decodes
to the same motion as before, and decoding a damaged clip raises CorruptClipError, never wrong
motion. Index and manifest damage: a clear CorruptArchiveError on open (or a verify problem),
never a pyarrow traceback or silently wrong rows.
"""

from __future__ import annotations

import random
import shutil
from pathlib import Path

import numpy as np
import pytest

from mocap_archive.archive import Archive, pack
from mocap_archive.archive.layout import MANIFEST_NAME
from mocap_archive.errors import CorruptArchiveError, CorruptClipError, MocapArchiveError
from mocap_archive.synthetic import tiny_rig_hierarchy

HIERARCHY = tiny_rig_hierarchy(1)


@pytest.fixture(scope="module")
def archive_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("corrupt")
    rng = np.random.default_rng(0)
    for i in range(12):
        frames = int(rng.integers(10, 40))
        m = np.round(np.cumsum(rng.normal(0, 2.0, (frames, 9)), axis=0), 4)
        rows = "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in m)
        (tmp / "src").mkdir(exist_ok=True)
        (tmp / "src" / f"c{i:02d}.bvh").write_text(f"{HIERARCHY}Frames: {frames}\nFrame Time: 0.0333333\n{rows}")
    report = pack(tmp / "src", tmp / "archive", shard_bytes=1500)
    assert report.ok and len(report.packed) == 12
    assert len(Archive.open(tmp / "archive").manifest.shards) >= 3
    return tmp / "archive"


@pytest.fixture(scope="module")
def reference(archive_dir: Path) -> dict[str, np.ndarray]:
    archive = Archive.open(archive_dir)
    return {cid: archive.decode(cid).rotations for cid in archive.clip_ids}


def copy_of(archive_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(archive_dir, dst)
    return dst


def flip(path: Path, offsets: list[int], rng: random.Random) -> None:
    data = bytearray(path.read_bytes())
    for at in offsets:
        data[at] ^= rng.choice([1, 2, 4, 8, 16, 32, 64, 128, 0xFF])
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("seed", range(10))
def test_shard_flips_damage_exactly_the_hit_clips(archive_dir: Path, reference, tmp_path: Path, seed: int) -> None:
    root = copy_of(archive_dir, tmp_path)
    archive = Archive.open(root)
    rng = random.Random(seed)
    rows = archive.query(None, ["clip_id", "shard", "offset", "length"]).to_pylist()
    hits: dict[str, list[int]] = {}
    for _ in range(rng.randint(1, 4)):
        shard = rng.choice(archive.manifest.shards)
        hits.setdefault(shard.file, []).append(rng.randrange(shard.bytes))
    for file, offsets in hits.items():
        flip(root / file, offsets, rng)
    expected = {r["clip_id"] for r in rows for at in hits.get(r["shard"], []) if r["offset"] <= at < r["offset"] + r["length"]}
    report = Archive.open(root).verify()
    assert set(report.damaged) == expected and not report.problems
    damaged_archive = Archive.open(root)
    for cid in damaged_archive.clip_ids:
        if cid in expected:
            with pytest.raises(CorruptClipError):
                damaged_archive.decode(cid)
        else:
            assert np.array_equal(damaged_archive.decode(cid).rotations, reference[cid])


def test_truncated_and_missing_shards(archive_dir: Path, tmp_path: Path) -> None:
    root = copy_of(archive_dir, tmp_path)
    archive = Archive.open(root)
    first, second = archive.manifest.shards[:2]
    (root / first.file).write_bytes((root / first.file).read_bytes()[: first.bytes // 2])
    (root / second.file).unlink()
    rows = archive.query(None, ["clip_id", "shard", "offset", "length"]).to_pylist()
    lost = {r["clip_id"] for r in rows if r["shard"] == second.file}
    lost |= {r["clip_id"] for r in rows if r["shard"] == first.file and r["offset"] + r["length"] > first.bytes // 2}
    report = Archive.open(root).verify()
    assert set(report.damaged) == lost and len(report.problems) == 2
    for cid in lost:
        with pytest.raises(CorruptClipError):
            archive.decode(cid)


@pytest.mark.parametrize("table", ["index", "skeletons"])
@pytest.mark.parametrize("seed", range(8))
def test_index_flips_are_refused_on_open(archive_dir: Path, tmp_path: Path, table: str, seed: int) -> None:
    root = copy_of(archive_dir, tmp_path)
    m = Archive.open(root).manifest
    path = root / getattr(m, table)
    rng = random.Random(seed)
    flip(path, [rng.randrange(path.stat().st_size) for _ in range(rng.randint(1, 3))], rng)
    with pytest.raises(CorruptArchiveError, match="index table"):
        Archive.open(root)


@pytest.mark.parametrize("how", ["truncated", "empty", "junk", "missing"])
def test_index_file_damage_is_a_clear_error(archive_dir: Path, tmp_path: Path, how: str) -> None:
    root = copy_of(archive_dir, tmp_path)
    path = root / Archive.open(root).manifest.index
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "junk":
        path.write_bytes(random.Random(1).randbytes(len(data)))
    else:
        path.unlink()
    with pytest.raises(CorruptArchiveError):
        Archive.open(root)


def test_index_without_checksums_still_refuses_unreadable_tables(archive_dir: Path, tmp_path: Path) -> None:
    """Archives from before manifest checksums: damage pyarrow notices is still a clear error."""
    import json

    root = copy_of(archive_dir, tmp_path)
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    manifest["extra"] = {}
    (root / MANIFEST_NAME).write_text(json.dumps(manifest))
    assert len(Archive.open(root)) == 12
    path = root / manifest["index"]
    path.write_bytes(path.read_bytes()[:-20])  # footer gone
    with pytest.raises(CorruptArchiveError):
        Archive.open(root)


@pytest.mark.parametrize("seed", range(30))
def test_manifest_flips_never_give_wrong_motion(archive_dir: Path, reference, tmp_path: Path, seed: int) -> None:
    """A flipped manifest byte: refused on open, or reported by verify, or harmless (a date);
    whatever opens never decodes into motion other than the original."""
    root = copy_of(archive_dir, tmp_path)
    path = root / MANIFEST_NAME
    rng = random.Random(seed)
    flip(path, [rng.randrange(path.stat().st_size)], rng)
    try:
        archive = Archive.open(root)
    except MocapArchiveError:
        return
    report = archive.verify()
    for cid in archive.clip_ids:
        if cid in report.damaged:
            continue
        assert cid in reference and np.array_equal(archive.decode(cid).rotations, reference[cid])
