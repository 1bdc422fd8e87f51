"""Fuzzing the untrusted-input readers: BVH text, the coded-clip container, shard and index bytes.

A *crash* is any exception other than our documented ones (:class:`MocapArchiveError`
subclasses), a hang (an input taking longer than ``--hang-s``), or wrong data returned without
an error (a damaged shard or index byte that decodes to motion other than the original).

Targets (each takes mutated bytes):

* ``bvh``: :func:`mocap_archive.bvh.parse_bvh_text`; what loads must be finite and shaped
  (frames, channels).
* ``container``: :func:`mocap_archive.codec.decode` on damaged coded bytes: must refuse
  (CorruptClipError) or, if the bytes are unchanged, give the original motion.
* ``container-resealed``: as ``container`` but with the container's checksum recomputed, so
  the header/payload parsers see the damage (only "no foreign exception, no hang" is checked).
* ``shard``: a shard file of a packed archive replaced by the mutated bytes; every clip decodes
  to exactly the original motion or raises CorruptClipError.
* ``index``: the clip-index Parquet replaced; the archive refuses to open (CorruptArchiveError)
  unless the bytes are unchanged, and ``read_table`` without a checksum (older archives) raises
  only CorruptArchiveError.
* ``manifest``: a crafted ``manifest.json`` (structure-aware edits: paths with ``..``, absolute
  paths, ``/dev/zero``, other folders; lengths and counts of 2^50, -1, floats, strings; keys
  deleted, added, renamed; types changed; shard entries dropped, repeated, swapped), sometimes
  with a symlinked ``shards/`` folder, a shard symlinked to ``/dev/zero`` or a FIFO in place of
  a shard. Whatever opens must read only files inside the archive and decode each clip to its
  original motion; an ``append`` (every fourth input) must refuse or leave an archive that
  verifies, and must never change a file outside the archive or a shard the index names.
* ``index-rows``: crafted index rows (shards, offsets, lengths, frames, joints, ids, aliases,
  checksums, nulls, columns dropped, renamed, added or of another type) written as a valid
  Parquet file with a correct manifest checksum, so they reach the row checks; what decodes
  must come from a listed shard inside the archive and equal the motion of the original clip
  at that byte range; ``append`` as above.

    python benchmarks/fuzz.py --seconds 120      # writes benchmarks/results/fuzz.json + fuzz.md

The tests (tests/test_fuzz.py) drive the same targets from hypothesis with a small budget.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import platform
import random
import shutil
import signal
import struct
import sys
import tempfile
import time
import traceback
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from mocap_archive.archive import Archive, append, pack  # noqa: E402
from mocap_archive.archive.index import CLIP_SCHEMA, read_table, write_table  # noqa: E402
from mocap_archive.archive.layout import MANIFEST_NAME, SHARD_DIR, new_file_name  # noqa: E402
from mocap_archive.archive.state import state_counts  # noqa: E402
from mocap_archive.bvh import parse_bvh_text, read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, decode, encode  # noqa: E402
from mocap_archive.errors import MocapArchiveError  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"

HIERARCHY = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Spine
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tJOINT Head
\t\t{
\t\t\tOFFSET 0 5 0
\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 3 0
\t\t\t}
\t\t}
\t}
\tJOINT Leg
\t{
\t\tOFFSET 2 -8 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t}
}
MOTION
"""
COLUMNS = 15


class WrongData(Exception):
    """A reader returned data other than the truth without raising."""


class Hang(Exception):
    pass


def bvh_text(frames: int, seed: int, fmt: str = "{:.4f}", newline: str = "\n") -> bytes:
    rng = np.random.default_rng(seed)
    m = np.cumsum(rng.normal(0, 3.0, (frames, COLUMNS)), axis=0)
    rows = newline.join(" ".join(fmt.format(v) for v in r) for r in m)
    text = f"{HIERARCHY}Frames: {frames}\nFrame Time: 0.0333333\n".replace("\n", newline) + rows + newline
    return text.encode()


def bvh_seeds() -> list[bytes]:
    return [bvh_text(3, 0), bvh_text(5, 1, "{:.6g}", "\r\n"), bvh_text(2, 2, "{:e}", "\r")]


# ------------------------------------------------------------------------------ targets


def target_bvh(data: bytes) -> None:
    try:
        clip = parse_bvh_text(data, "fuzz.bvh")
    except MocapArchiveError:
        return
    if clip.motion.shape != (clip.num_frames, clip.skeleton.num_channels) or not np.isfinite(clip.motion).all():
        raise WrongData(f"loaded motion of shape {clip.motion.shape}, {clip.skeleton.num_channels} channels")
    if not (clip.frame_time > 0 and np.isfinite(clip.frame_time)):
        raise WrongData(f"frame time {clip.frame_time}")


class Corpus:
    """The coded clips and the small archive the byte-level targets mutate."""

    def __init__(self, work: Path) -> None:
        self.work = work
        settings = CodecSettings(representation="local")
        self.clips = [read_bvh(bvh_text(f, s)) for f, s in ((6, 10), (2, 11), (9, 12))]
        two = CodecSettings(representation="two-angle")
        ctx = CodecSettings(coder="ctx")  # the native lane decoder reads these
        self.coded = ([encode(c, settings).data for c in self.clips] + [encode(self.clips[0], two).data]
                      + [encode(self.clips[1], ctx).data, encode(self.clips[2], ctx.with_(representation="two-angle")).data])
        self.coded_clip = self.clips + [self.clips[0], self.clips[1], self.clips[2]]
        self.truth = [decode(d, c.skeleton).rotations for d, c in zip(self.coded, self.coded_clip)]
        src = work / "src"
        src.mkdir(parents=True)
        for i, f in enumerate((4, 7, 3, 5, 6)):
            (src / f"c{i}.bvh").write_bytes(bvh_text(f, 20 + i))
        (src / "c5.bvh").write_bytes((src / "c0.bvh").read_bytes())  # a duplicate: an alias row
        self.archive = work / "archive"
        pack(src, self.archive, shard_bytes=1200)
        a = Archive.open(self.archive)
        self.manifest = a.manifest
        self.archive_truth = {cid: a.decode(cid).rotations for cid in a.clip_ids}
        self.shard_files = [s.file for s in a.manifest.shards]
        self.shard_bytes = [(self.archive / f).read_bytes() for f in self.shard_files]
        self.index_bytes = (self.archive / a.manifest.index).read_bytes()
        self.manifest_text = (self.archive / MANIFEST_NAME).read_bytes()
        rows = a.index.to_pylist()
        self.by_range = {_range(r): self.archive_truth[r["clip_id"]] for r in rows}
        self.index_rows = json.dumps([{k: _jsonable(v) for k, v in r.items()} for r in rows]).encode()
        # valid copies of the archive's files outside it: a path that escapes finds them
        self.outside = work / "outside"
        self.outside.mkdir()
        shutil.copy(self.archive / self.manifest.index, self.outside / "clips.parquet")
        shutil.copy(self.archive / self.manifest.skeletons, self.outside / "skeletons.parquet")
        shutil.copy(self.archive / self.shard_files[0], self.outside / "x.bin")
        shutil.copy(self.archive / self.shard_files[0], self.outside / "shard-000001-0000-0badf00d.bin")
        (work / "more").mkdir()
        self.more = work / "more" / "m.bvh"
        self.more.write_bytes(bvh_text(4, 99))
        self.scratch = work / "scratch"

    def _snapshot(self) -> dict[str, bytes]:
        """Every file under the work folder but the scratch archive (where writes may go)."""
        out = {}
        for dirpath, dirs, names in os.walk(self.work):
            if Path(dirpath) == self.work and "scratch" in dirs:
                dirs.remove("scratch")
            for name in names:
                path = Path(dirpath) / name
                if path.is_file() and not path.is_symlink():
                    out[str(path.relative_to(self.work))] = path.read_bytes()
        return out

    def fresh_copy(self) -> Path:
        for path in (self.scratch, self.work / "scratch-shards"):
            if path.exists():
                shutil.rmtree(path)
        shutil.copytree(self.archive, self.scratch)
        return self.scratch

    # -- targets

    def container(self, which: int, data: bytes) -> None:
        try:
            out = decode(data, self.coded_clip[which].skeleton).rotations
        except MocapArchiveError:
            return
        if data != self.coded[which] or not np.array_equal(out, self.truth[which]):
            raise WrongData("damaged coded bytes decoded without an error")

    def container_resealed(self, which: int, data: bytes) -> None:
        if len(data) >= 4:  # a version 4 container's CRC-32
            data = data[:-4] + zlib.crc32(data[:-4]).to_bytes(4, "little")
        try:
            decode(data, self.coded_clip[which].skeleton)
        except MocapArchiveError:
            return

    def shard(self, which: int, data: bytes) -> None:
        root = self.fresh_copy()
        (root / self.shard_files[which]).write_bytes(data)
        archive = Archive.open(root)
        for cid, truth in self.archive_truth.items():
            try:
                out = archive.decode(cid).rotations
            except MocapArchiveError:
                continue
            if not np.array_equal(out, truth):
                raise WrongData(f"clip {cid} decoded to other motion")

    def index(self, data: bytes) -> None:
        root = self.fresh_copy()
        path = root / self.manifest.index
        path.write_bytes(data)
        try:
            read_table(path, CLIP_SCHEMA)  # no checksum: what pyarrow sees must never leak
        except MocapArchiveError:
            pass
        try:
            archive = Archive.open(root)
        except MocapArchiveError:
            return
        if data != self.index_bytes:
            raise WrongData("an archive with a damaged index opened")
        if sorted(archive.clip_ids) != sorted(self.archive_truth):
            raise WrongData("index lists other clips")


    def manifest_target(self, data: bytes) -> None:
        root = self.fresh_copy()
        try:
            crafted = json.loads(data)
        except ValueError:
            crafted = None
        if isinstance(crafted, dict) and "__fs__" in crafted:
            _apply_fs(root, crafted.pop("__fs__"), self.shard_files)
            data = json.dumps(crafted).encode()
        (root / MANIFEST_NAME).write_bytes(data)
        damaged = self._read_all(root, same_ids=True)
        if zlib.crc32(data) % 4 == 0:
            self._append(root, damaged)

    def index_rows_target(self, data: bytes) -> None:
        root = self.fresh_copy()
        crafted = json.loads(data)
        table = _table_of(crafted["rows"])
        if table is None:
            return
        m = json.loads((root / MANIFEST_NAME).read_text())
        name = new_file_name("index", "clips", m["generation"], ".parquet", part=1)
        sums = m["extra"]["checksums"]
        del sums[m["index"]]
        try:
            sums[name] = write_table(table, root / name)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            return  # rows no Parquet file can hold (a struct without fields): no input to read
        m["index"] = name
        if crafted["fix_counts"]:
            with contextlib.suppress(Exception):  # a table too broken to count: counts stay
                m["counts"] = state_counts(table, pq.read_table(root / m["skeletons"]), tuple(m["shards"]))
        (root / MANIFEST_NAME).write_text(json.dumps(m))
        damaged = self._read_all(root, same_ids=False)
        if zlib.crc32(data) % 4 == 0:
            self._append(root, damaged)

    def _read_all(self, root: Path, *, same_ids: bool) -> set[str] | None:
        """Open, verify and decode every clip: only files inside ``root`` may be read, and
        every clip that decodes must equal the original at its byte range. Returns the ids
        verify calls damaged (None: the archive did not open)."""
        try:
            archive = Archive.open(root)
        except MocapArchiveError:
            return None
        real = root.resolve()
        for path, folder in ((archive.index_path, "index"), (archive.skeletons_path, "index")):
            if path.resolve().parent != real / folder:
                raise WrongData(f"opened {path}, outside the archive")
        if same_ids and sorted(archive.clip_ids) != sorted(self.archive_truth):
            raise WrongData("the archive lists other clips")
        report = archive.verify()
        listed = {s.file for s in archive.manifest.shards}
        for cid in archive.clip_ids:
            try:
                out = archive.decode(cid).rotations
            except MocapArchiveError:
                continue
            row = archive.row(cid)
            if row["shard"] not in listed or (root / row["shard"]).resolve().parent != real / SHARD_DIR:
                raise WrongData(f"clip {cid} decoded from {row['shard']!r}, not a listed shard inside the archive")
            truth = self.by_range.get(_range(row))
            if truth is None or not np.array_equal(out, truth):
                raise WrongData(f"clip {cid} decoded to other motion")
        return set(report.damaged)

    def _append(self, root: Path, damaged: set[str] | None) -> None:
        """A writer on the crafted archive: refuses (always, if it did not open), or commits
        an archive with no problems and no more damage; it never touches a file outside the
        archive, nor one the original index names."""
        outside, named = self._snapshot(), _files(root, self.shard_files)
        try:
            append(root, [self.more])
            committed = True
        except MocapArchiveError:
            committed = False
        if self._snapshot() != outside:
            raise WrongData("append changed or added a file outside the archive")
        if _files(root, self.shard_files) != named:
            raise WrongData("append removed or changed a shard the index names")
        if committed:
            if damaged is None:
                raise WrongData("append committed over an archive that does not open")
            report = Archive.open(root).verify()
            if report.problems or not set(report.damaged) <= damaged:
                raise WrongData(f"append left problems or more damage: {report.problems[:2]} {sorted(report.damaged)[:3]}")


def _files(root: Path, names: list[str]) -> list[tuple]:
    """What each of ``names`` is on disk: (symlink target or None, bytes of a regular file)."""
    out = []
    for name in names:
        path = root / name
        link = os.readlink(path) if path.is_symlink() else None
        out.append((link, path.read_bytes() if link is None and path.is_file() else None))
    return out


def _range(row: dict) -> tuple:
    return row["shard"], row["offset"], row["length"], row["checksum"]


def _jsonable(value: object) -> object:
    return value.isoformat() if isinstance(value, datetime) else value


def _table_of(rows: object) -> pa.Table | None:
    """Crafted rows as a Parquet-ready table: each column of its index type where the values
    allow, else of the type pyarrow infers, else as strings (wrong types reach the reader)."""
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        return None
    names = list(dict.fromkeys(k for r in rows for k in r))
    columns = {}
    for name in names:
        values = [r.get(name) for r in rows]
        if name == "packed_at":
            values = [_date(v) for v in values]
        kind = CLIP_SCHEMA.field(name).type if name in CLIP_SCHEMA.names else None
        for attempt in (kind, None, "str"):
            try:
                if attempt == "str":
                    columns[name] = pa.array([None if v is None else str(v) for v in values], pa.string())
                else:
                    columns[name] = pa.array(values, attempt)
                break
            except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError, OverflowError):
                continue
    return pa.table(columns) if columns else None


def _date(value: object) -> object:
    try:
        return datetime.fromisoformat(value) if isinstance(value, str) else value
    except ValueError:
        return value


def _apply_fs(root: Path, op: object, shard_files: list[str]) -> None:
    """File-system edits that travel with a crafted manifest."""
    if op == "symlink-shards":
        real = root.parent / "scratch-shards"
        shutil.rmtree(real, ignore_errors=True)
        shutil.move(root / "shards", real)
        (root / "shards").symlink_to(real)
    elif op == "zero-shard":
        (root / shard_files[0]).unlink()
        (root / shard_files[0]).symlink_to("/dev/zero")
    elif op == "fifo-shard":
        (root / shard_files[-1]).unlink()
        os.mkfifo(root / shard_files[-1])
    elif op == "symlink-manifest":
        (root / "index" / "m.json").write_text("{}")
        (root / MANIFEST_NAME).unlink()
        (root / MANIFEST_NAME).symlink_to(root / "index" / "m.json")


# ------------------------------------------------------------------------------ mutation


INTERESTING = [b"{", b"}", b"\n", b"\r", b" ", b"\t", b"-", b"e", b"e308", b"nan", b"inf", b"0", b"9" * 20,
               b"\x00", b"\xff", b"JOINT", b"End Site", b"MOTION", b"CHANNELS 3", b"Frames: 0", b"1e-320"]


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One to four random edits: bit flips, byte sets, deletions, insertions, duplications,
    interesting tokens, truncation, 32-bit field overwrites (lengths, frame counts)."""
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        n = len(buf)
        op = rng.randrange(9)
        at = rng.randrange(n + 1) if n else 0
        if op == 0 and n:
            buf[min(at, n - 1)] ^= 1 << rng.randrange(8)
        elif op == 1 and n:
            buf[min(at, n - 1)] = rng.randrange(256)
        elif op == 2:
            del buf[at : at + rng.randint(1, 16)]
        elif op == 3:
            buf[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 4 and n:
            start = rng.randrange(n)
            buf[at:at] = buf[start : start + rng.randint(1, 64)]
        elif op == 5:
            buf[at : at + rng.randint(0, 3)] = rng.choice(INTERESTING)
        elif op == 6:
            del buf[at:]
        elif op == 7 and n >= 4:
            at = min(at, n - 4)
            buf[at : at + 4] = struct.pack("<I", rng.choice([0, 1, 2, 255, 65535, 2**31 - 1, 2**32 - 1, rng.randrange(2**32)]))
        elif op == 8 and n:
            buf[min(at, n - 1)] ^= 0xFF
    return bytes(buf)


PATHS = ["../outside/clips.parquet", "{outside}/clips.parquet", "/etc/passwd", "/dev/zero",
         "index/../../outside/clips.parquet", "shards/../../outside/x.bin", "../outside/x.bin",
         "{outside}/x.bin", "shards/", "", ".", "..", "shards/sub/x.bin", "index/clips.parquet",
         "shards\\x.bin", "shards/x.bin\x00", "shards/.hidden.bin", "index/", "shards/x.parquet",
         "index/x.bin", "shards/shard-000001-0000-0badf00d.bin", "SHARDS/x.bin", "shards//x.bin",
         "shards/" + "a" * 300 + ".bin"]
NUMBERS = [0, 1, -1, 2, 2**31, 2**32, 2**50, 2**63 - 1, 2**63, 2**64, 6 << 30, 1.5, -0.0,
           float("nan"), float("inf"), True, False, None, "3", [], {}]
FS_OPS = ["symlink-shards", "zero-shard", "fifo-shard", "symlink-manifest"]


def _pool(rng: random.Random, extra: list) -> object:
    return rng.choice(PATHS + NUMBERS + extra)


def _leaves(node: object, path: tuple = ()) -> Iterator[tuple]:
    """Paths to every value of a JSON tree (containers included)."""
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))


def _at(node: object, path: tuple) -> object:
    for key in path:
        node = node[key]
    return node


def mutate_manifest(data: bytes, rng: random.Random, outside: str = "") -> bytes:
    """One to three structure-aware edits of a manifest's JSON (or, one time in eight, the
    byte mutator), sometimes with a file-system edit (``__fs__``) for the target to apply."""
    if rng.random() < 0.125:
        return mutate(data, rng)
    d = json.loads(data)
    names = [s["file"] for s in d["shards"]] + [d["index"], d["skeletons"]]
    for _ in range(rng.randint(1, 3)):
        path = rng.choice(list(_leaves(d)))
        parent = _at(d, path[:-1]) if path else None
        op = rng.randrange(8)
        if op <= 2 and path:  # a new value
            parent[path[-1]] = _pool(rng, names)
        elif op == 3 and path and isinstance(parent, dict):  # delete a key
            del parent[path[-1]]
        elif op == 4 and isinstance(_at(d, path), dict):  # add or rename a key
            node = _at(d, path)
            if node and rng.random() < 0.5:
                key = rng.choice(list(node))
                node[rng.choice([key + "x", key.upper(), key[:-1], "checksum"])] = node.pop(key)
            else:
                node[rng.choice(["extra", "surprise", "index", "file", "bytes"])] = _pool(rng, names)
        elif op == 5 and d.get("shards") and isinstance(d["shards"], list):  # shard entries
            shards = d["shards"]
            choice = rng.randrange(3)
            if choice == 0:
                shards.append(dict(rng.choice(shards)) if isinstance(shards[0], dict) else 1)
            elif choice == 1:
                shards.pop(rng.randrange(len(shards)))
            elif len(shards) > 1 and all(isinstance(s, dict) and "file" in s for s in shards):
                a, b = rng.sample(range(len(shards)), 2)
                shards[a]["file"], shards[b]["file"] = shards[b]["file"], shards[a]["file"]
        elif op == 6 and path:  # another type
            value = parent[path[-1]]
            parent[path[-1]] = rng.choice([[value], str(value), {"v": value}])
        elif op == 7 and path and isinstance(_at(d, path), (int, float)) and not isinstance(_at(d, path), bool):
            parent[path[-1]] = _at(d, path) + rng.choice([-1, 1, 2**40])
    if rng.random() < 0.15:
        d["__fs__"] = rng.choice(FS_OPS)
    text = json.dumps(d, indent=rng.choice([None, 2]))
    return text.replace("{outside}", outside).encode()


_ROW_VALUES = {
    "shard": PATHS,
    "clip_id": ["", "c0", "c1", "x/../y", "c5", None],
    "alias_of": ["c0", "c1", "c5", "nope", "", None],
    "checksum": ["", "0" * 32, None],
    "skeleton_id": ["", "0" * 64, None],
}


def mutate_rows(data: bytes, rng: random.Random, outside: str = "") -> bytes:
    """One to three edits of the index rows (cells, whole columns, rows), and whether the
    target recomputes the manifest's counts."""
    rows = json.loads(data)
    columns = list(rows[0])
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(7)
        col = rng.choice(columns)
        if op <= 2:  # one cell
            row = rng.choice(rows)
            pool = _ROW_VALUES.get(col, []) + [r[col] for r in rows if col in r]
            row[col] = rng.choice(pool + NUMBERS) if rng.random() < 0.7 else rng.choice(NUMBERS)
            if isinstance(row[col], str):
                row[col] = row[col].replace("{outside}", outside)
        elif op == 3 and len(rows) > 1:  # two rows swap a value
            a, b = rng.sample(rows, 2)
            if col in a and col in b:
                a[col], b[col] = b[col], a[col]
        elif op == 4:  # a row more or fewer
            if rng.random() < 0.5:
                rows.append(dict(rng.choice(rows)))
            elif len(rows) > 1:
                rows.pop(rng.randrange(len(rows)))
        elif op == 5:  # a column dropped, renamed or added
            choice = rng.randrange(3)
            for r in rows:
                if choice == 0:
                    r.pop(col, None)
                elif choice == 1 and col in r:
                    r[col + "_x"] = r.pop(col)
                else:
                    r["surprise"] = 1
        else:  # a whole column of another type
            for r in rows:
                if col in r and r[col] is not None:
                    r[col] = str(r[col]) if not isinstance(r[col], str) else len(r[col])
    return json.dumps({"rows": rows, "fix_counts": rng.random() < 0.7}).encode()


# ------------------------------------------------------------------------------ runner


@contextlib.contextmanager
def alarm(seconds: float) -> Iterator[None]:
    def fire(*_: object) -> None:
        raise Hang(f"no result within {seconds}s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def crash_of(fn: Callable[[bytes], None], data: bytes, hang_s: float) -> str | None:
    """None when ``fn`` behaves; else a one-line description of the crash."""
    try:
        with alarm(hang_s):
            fn(data)
    except MocapArchiveError:
        return None  # targets swallow these; one escaping is still documented behaviour
    except (Hang, WrongData) as exc:
        return f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        return f"{type(exc).__name__}: {str(exc)[:120]} at {Path(frame.filename).name}:{frame.lineno}"
    return None


@dataclass
class TargetStats:
    inputs: int = 0
    seconds: float = 0.0
    crashes: int = 0
    kinds: dict[str, int] = field(default_factory=dict)
    examples: list[dict] = field(default_factory=list)


Mutator = Callable[[bytes, random.Random], bytes]


def targets(corpus: Corpus) -> dict[str, tuple[list[bytes], Callable[[int, bytes], None], Mutator]]:
    """name -> (seed inputs, fn(seed index, data), mutator(seed, rng))."""
    outside = str(corpus.outside)
    return {
        "bvh": (bvh_seeds(), lambda i, d: target_bvh(d), mutate),
        "container": (corpus.coded, corpus.container, mutate),
        "container-resealed": (corpus.coded, corpus.container_resealed, mutate),
        "shard": (corpus.shard_bytes, corpus.shard, mutate),
        "index": ([corpus.index_bytes], lambda i, d: corpus.index(d), mutate),
        "manifest": ([corpus.manifest_text], lambda i, d: corpus.manifest_target(d),
                     lambda d, rng: mutate_manifest(d, rng, outside)),
        "index-rows": ([corpus.index_rows], lambda i, d: corpus.index_rows_target(d),
                       lambda d, rng: mutate_rows(d, rng, outside)),
    }


def run(seconds: float, seed: int, hang_s: float, only: list[str] | None = None) -> dict:
    rng = random.Random(seed)
    with tempfile.TemporaryDirectory(prefix="mocap-fuzz-") as tmp:
        corpus = Corpus(Path(tmp))
        table = targets(corpus)
        stats = {name: TargetStats() for name in table if not only or name in only}
        share = seconds / len(stats)
        for name, (seeds, fn, mutator) in table.items():
            if only and name not in only:
                continue
            st = stats[name]
            start = time.perf_counter()
            while time.perf_counter() - start < share:
                which = rng.randrange(len(seeds))
                data = mutator(seeds[which], rng)
                st.inputs += 1
                crash = crash_of(lambda d: fn(which, d), data, hang_s)
                if crash is not None:
                    st.crashes += 1
                    kind = crash.split(" at ")[-1] if " at " in crash else crash.split(":")[0]
                    st.kinds[kind] = st.kinds.get(kind, 0) + 1
                    if len(st.examples) < 5:
                        st.examples.append({"crash": crash, "seed_input": which,
                                            "input_b64": base64.b64encode(data[:4096]).decode()})
            st.seconds = time.perf_counter() - start
    return {name: vars(s) for name, s in stats.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="total time, split over the targets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hang-s", type=float, default=10.0, help="an input taking longer is a hang")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--targets", metavar="A,B", help="only these targets (default all)")
    args = parser.parse_args()
    t = time.perf_counter()
    stats = run(args.seconds, args.seed, args.hang_s, args.targets.split(",") if args.targets else None)
    total = time.perf_counter() - t
    record = {
        "benchmark": "fuzz",
        "command": " ".join(sys.argv),
        "seconds": total,
        "seed": args.seed,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "inputs": sum(s["inputs"] for s in stats.values()),
        "crashes": sum(s["crashes"] for s in stats.values()),
        "targets": stats,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fuzz.json").write_text(json.dumps(record, indent=2) + "\n")
    lines = [
        "# Fuzzing the readers (random mutations of valid inputs)",
        "",
        f"`{record['command']}`: {total:.0f} s, {record['inputs']:,} inputs, {record['crashes']} crashes "
        "(an exception other than MocapArchiveError, a hang, or wrong data without an error).",
        "",
        "| target | inputs | seconds | inputs/s | crashes | kinds |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for name, s in stats.items():
        kinds = "; ".join(f"{k} x{v}" for k, v in s["kinds"].items()) or "-"
        lines.append(f"| {name} | {s['inputs']:,} | {s['seconds']:.1f} | {s['inputs'] / max(s['seconds'], 1e-9):.0f} | "
                     f"{s['crashes']} | {kinds} |")
    (args.out / "fuzz.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
