"""The local pack pipeline: overlapped and pooled, it makes the archive and report a sequential
pack makes (one reader, one batch: read everything, then encode, then write), whatever the
batch sizes, pool size or pool kind; its stages really overlap, with two batches of parsed
motion at most; a clip that fails to encode takes its copies along; stage seconds are reported.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import mocap_archive.archive.pipeline as pipeline
from mocap_archive.archive import Archive, PackReport, pack
from mocap_archive.archive.report import LANES
from mocap_archive.archive.stages import Batcher
from mocap_archive.bvh import write_bvh
from mocap_archive.codec import Encoder
from mocap_archive.errors import MocapArchiveError
from mocap_archive.synthetic import synthetic_library

BAD_BVH = "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 3 Xposition Yposition Zposition\n}\nMOTION\nFrames: 2\nFrame Time: 0.01\n1 2 3\n4 oops 6\n"
PLACE = ("shard", "offset", "packed_at")
ONE_BATCH = 1 << 40


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> list[Path]:
    """Seven clips with a broken file, a same-bytes copy (an alias), a same-id collision and a
    same-id same-bytes copy in between, so decisions and batches interleave."""
    base = tmp_path_factory.mktemp("pipeline-lib")
    src = base / "src"
    src.mkdir()
    for clip in synthetic_library(7, seed=3, seconds=(0.3, 1.0)):
        write_bvh(clip, src / f"{Path(clip.source).name}.bvh")
    files = sorted(src.glob("*.bvh"))
    (src / f"{files[1].stem}_broken.bvh").write_text(BAD_BVH)
    (src / f"{files[2].stem}_copy.bvh").write_bytes(files[2].read_bytes())
    other = base / "other"
    other.mkdir()
    (other / files[3].name).write_text(files[3].read_text() + "\n")  # clip 3's id, other bytes
    (other / files[4].name).write_bytes(files[4].read_bytes())  # clip 4's id and bytes: a plain duplicate
    return [src, other / files[3].name, other / files[4].name]


def _rows(root: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in PLACE} for r in Archive.open(root).index.to_pylist()]


def _shard_bytes(root: Path) -> bytes:
    return b"".join((root / s.file).read_bytes() for s in Archive.open(root).manifest.shards)


def _assert_same(a: PackReport, b: PackReport, ra: Path, rb: Path) -> None:
    assert (a.packed, a.duplicates, a.failed) == (b.packed, b.duplicates, b.failed)
    assert _rows(ra) == _rows(rb)
    assert pq.read_table(Archive.open(ra).skeletons_path).to_pylist() == pq.read_table(Archive.open(rb).skeletons_path).to_pylist()
    assert _shard_bytes(ra) == _shard_bytes(rb)
    ma, mb = Archive.open(ra).manifest, Archive.open(rb).manifest
    assert (ma.codec, ma.counts) == (mb.codec, mb.counts)


@pytest.fixture(scope="module")
def sequential(sources: list[Path], tmp_path_factory) -> tuple[PackReport, Path]:
    out = tmp_path_factory.mktemp("sequential") / "a"
    return pack(sources, out, read_workers=1, read_processes=False, batch_samples=ONE_BATCH), out


@pytest.mark.parametrize(
    "options",
    [
        {"read_workers": 3, "read_processes": False, "batch_samples": 1},  # a batch per clip
        {"read_workers": 2, "read_processes": False, "batch_clips": 3},
        {"read_workers": 2, "read_processes": True, "batch_clips": 4},  # parsed in other processes
    ],
    ids=["threads-clip-batches", "threads-3-clip-batches", "processes"],
)
def test_pipelined_pack_is_the_sequential_pack(sequential, sources: list[Path], tmp_path: Path, options: dict) -> None:
    ref, ref_root = sequential
    assert len(ref.packed) == 7 and [(d.clip_id, d.alias) for d in ref.duplicates] == [
        (f"{ref.packed[2].clip_id}_copy", True), (ref.packed[4].clip_id, False)
    ]
    assert [f.error for f in ref.failed] == ["BVHParseError", "ClipIdCollision"]
    report = pack(sources, tmp_path / "a", **options)
    _assert_same(ref, report, ref_root, tmp_path / "a")
    assert Archive.open(tmp_path / "a").verify().ok


def test_report_carries_stage_seconds(sequential) -> None:
    report, _ = sequential
    t = report.timings
    assert {"read", "parse", "analyse", "plan", "search", "predict", "code", "encode", "write", "commit"} <= set(t.stages)
    assert all(v >= 0 for v in t.stages.values()) and t.stages["encode"] > 0
    assert set(t.lanes) == set(LANES) and t.limiting in LANES
    assert t.lanes[t.limiting] == max(t.lanes.values())
    d = report.to_dict()["timings"]
    assert d["limiting"] == t.limiting and d["stages"] == t.stages


def test_a_clip_that_fails_to_encode_takes_its_copies_along(sources: list[Path], tmp_path: Path, monkeypatch) -> None:
    files = sorted(sources[0].glob("*.bvh"))
    broken = next(f for f in files if f.stem.endswith("_broken"))
    victim = next(f for f in files if (f.parent / f"{f.stem}_copy.bvh").exists())
    real = Encoder.encode_batch

    def failing(self, clips, **kw):
        out = real(self, clips, **kw)
        return [MocapArchiveError("cannot meet the bound") if c.source == str(victim) else r for c, r in zip(clips, out)]

    monkeypatch.setattr(Encoder, "encode_batch", failing)
    twice = [*files, victim]  # the victim again under its own id: a same-id, same-bytes copy
    ids = [f.stem for f in files] + [victim.stem]
    reports = []
    for k, options in enumerate(({"read_workers": 1, "batch_samples": ONE_BATCH}, {"read_workers": 2, "batch_clips": 1})):
        reports.append(pack(twice, tmp_path / f"a{k}", clip_ids=ids, read_processes=False, **options))
    a, b = reports
    assert (a.packed, a.duplicates, a.failed) == (b.packed, b.duplicates, b.failed)
    failed = [(f.clip_id, f.error) for f in a.failed]
    assert failed == [
        (broken.stem, "BVHParseError"), (victim.stem, "MocapArchiveError"), (f"{victim.stem}_copy", "MocapArchiveError"),
        (victim.stem, "MocapArchiveError"),
    ]
    assert all(f"same bytes as {victim.stem!r}" in f.reason for f in a.failed[2:])
    assert not a.duplicates and victim.stem not in Archive.open(tmp_path / "a0")
    assert _rows(tmp_path / "a0") == _rows(tmp_path / "a1")


@pytest.mark.parametrize("depth", [1, 2], ids=["one-encode", "two-encodes"])
def test_stages_overlap_with_two_batches_of_motion_at_most(
    sources: list[Path], tmp_path: Path, monkeypatch, sequential, depth: int
) -> None:
    """Encoding and writing slowed down: batch k+1 is read while k encodes, k is written while
    k+depth encodes, and no more than depth + 1 closed batches wait for or are in encoding; with a
    GPU's two encodes at once (depth 2) consecutive encodes overlap, the lane's busy time
    counts overlapping encodes once, and the archive is the sequential pack's."""
    monkeypatch.setattr(pipeline, "encode_depth", lambda device: depth)
    events: list[tuple[str, int]] = []
    lock = threading.Lock()

    def log(what: str, n: int) -> None:
        with lock:
            events.append((what, n))

    def wrap(name: str, what: str, number, pause: float) -> None:
        real = getattr(pipeline, name)

        def slow(*args):
            log(f"{what}-start", number(args))
            time.sleep(pause)
            out = real(*args)
            log(f"{what}-end", number(args))
            return out

        monkeypatch.setattr(pipeline, name, slow)

    wrap("read_source", "read", lambda a: a[0], 0.0)
    wrap("encode_stage", "encode", lambda a: a[1].number, 0.3)
    wrap("write_stage", "write", lambda a: a[0].number, 0.2)
    real_flush = Batcher.flush

    def flush(self):
        batch = real_flush(self)
        if batch is not None:
            log("close", batch.number)
        return batch

    monkeypatch.setattr(Batcher, "flush", flush)
    files = [f for f in sorted(sources[0].glob("*.bvh")) if not f.stem.endswith("_copy")][:7]
    report = pack(files, tmp_path / "a", read_workers=2, read_processes=False, batch_clips=1)
    n = len(report.packed)
    assert n == 6 and len(report.failed) == 1  # one of the seven is the broken file

    at = {e: i for i, e in enumerate(events)}
    assert sorted(k for what, k in events if what == "close") == list(range(n))
    # k written while k+depth encodes
    assert all(at[("write-start", k)] < at[("encode-end", k + depth)] for k in range(n - depth))
    assert all(at[("encode-start", k + 1)] < at[("write-end", k)] for k in range(n - 1))
    # files read while the first batch encodes
    assert any(at[("encode-start", 0)] < at[("read-start", i)] < at[("encode-end", 0)] for i in range(2, 7))
    alive = 0
    for what, _ in events:
        alive += {"close": 1, "encode-end": -1}.get(what, 0)
        assert alive <= depth + 1
    running = peak = 0
    for what, _ in events:
        running += {"encode-start": 1, "encode-end": -1}.get(what, 0)
        peak = max(peak, running)
    assert peak == depth  # two encodes at once on a GPU, never more
    busy = report.timings.lanes["encode"]
    assert 0.3 * n / depth <= busy <= (0.3 + 5.0) * n / depth  # each encode sleeps 0.3 s
    ref, ref_root = sequential
    if depth == 2:  # the same clips in the same order as the sequential pack, less the copies
        full = pack(sources, tmp_path / "b", read_workers=2, read_processes=False, batch_clips=1)
        _assert_same(ref, full, ref_root, tmp_path / "b")
