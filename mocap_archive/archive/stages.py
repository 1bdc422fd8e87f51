"""The stages of a pack, shared by the local pipeline and the Ray path.

Each file goes through :func:`read_source` (read, sha256, parse: on a pool), then, in source
order, :meth:`Admission.admit` (the claim rules: duplicate, alias, id collision, failure), a
:class:`Batcher` (batches bounded by frames x joints and by clips), :func:`encode_stage`
(``Encoder.encode_batch`` on a device) and :func:`write_stage` (coded bytes to shard files,
index rows); :class:`~mocap_archive.archive.transaction.Transaction` collects the results and
commits. The local pipeline (:mod:`.pipeline`) runs encode and write on threads of this
process; a Ray encode actor (:mod:`.distributed`) runs the same two stages elsewhere.

Outcomes never depend on where or when a stage ran: files are parsed ahead of admission (a
duplicate is parsed for nothing, which keeps the read pool simple), but decided in source
order, and a claim is never taken back (a later file with the bytes of a clip that failed to
encode fails with it, see :meth:`Transaction.commit`). So every batching, pool size and worker
count gives the same archive and the same report.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import pyarrow as pa

from mocap_archive.archive.index import ClipRecord, clip_row, skeleton_row
from mocap_archive.archive.layout import now_utc
from mocap_archive.archive.report import DuplicateFile, FailedFile, PackedClip
from mocap_archive.archive.shards import ShardWriter, checksum
from mocap_archive.archive.sources import SourceFile
from mocap_archive.bvh import read_bvh
from mocap_archive.clip import Clip
from mocap_archive.errors import BVHParseError, MocapArchiveError, SettingsError

if TYPE_CHECKING:
    from mocap_archive.archive.layout import ShardEntry
    from mocap_archive.codec import Encoder

__all__ = [
    "DEFAULT_BATCH_SAMPLES",
    "DEFAULT_BATCH_CLIPS",
    "ReadFile",
    "read_source",
    "Claims",
    "Admission",
    "Batch",
    "Batcher",
    "Coded",
    "CodedBatch",
    "encode_stage",
    "BatchResult",
    "write_stage",
]

#: frames x joints per encode batch: 4M samples hold at most 4M x 6 channels x 8 bytes = 192 MiB
#: of float64 motion (CMU clips, ~1.7 channels per joint: ~55 MiB)
DEFAULT_BATCH_SAMPLES = 1 << 22
#: clips per encode batch at most: a batch of tiny clips is bounded by its clip count, since
#: each parsed clip and its coded result cost far more than its samples suggest
DEFAULT_BATCH_CLIPS = 512


# ---- read ---------------------------------------------------------------------------------


@dataclass
class ReadFile:
    """One source file read, hashed and parsed (not yet decided).

    ``sha256`` None: the file could not be read (or was a source problem), and ``failure``
    says why, whatever the claims. Otherwise ``failure`` is set when it is not a usable BVH,
    which counts only if the claim rules let the file through. ``skeleton`` is its index row;
    the Ray path ships a ReadFile without its ``clip`` (the clip travels as a Ray object of its own).
    """

    index: int
    src: SourceFile
    sha256: str | None = None
    bvh_bytes: int = 0
    frames: int = 0
    skeleton: dict | None = None
    clip: Clip | None = None
    failure: FailedFile | None = None
    seconds: dict[str, float] = field(default_factory=dict)  # "read" (with sha256) and "parse"

    @property
    def samples(self) -> int:
        """frames x joints (End Sites included), what a batch is bounded by."""
        return self.frames * self.skeleton["joints"] if self.skeleton else 0


#: skeleton rows by fingerprint: a library has few skeletons, and writing the HIERARCHY text
#: of each file's would cost Python time (the GIL, on a thread pool) for every file
_SKELETON_ROWS: dict[str, dict | ValueError] = {}
_SKELETON_ROWS_MAX = 1024


def _skeleton_row(clip: Clip) -> dict:
    key = clip.skeleton.fingerprint
    row = _SKELETON_ROWS.get(key)
    if row is None:
        try:
            row = skeleton_row(clip.skeleton)
        except ValueError as exc:  # a hierarchy BVH cannot express
            row = exc
        if len(_SKELETON_ROWS) >= _SKELETON_ROWS_MAX:
            _SKELETON_ROWS.clear()
        _SKELETON_ROWS[key] = row
    if isinstance(row, ValueError):
        raise ValueError(str(row))
    return row


def read_source(index: int, src: SourceFile) -> ReadFile:
    """Read, hash and parse one file (any thread or process: it touches no shared state but a
    cache of skeleton rows). Failures are recorded, not raised: unreadable (OSError, a source
    problem), or not a usable BVH (BVHParseError with its line; other library errors and
    ValueError, a hierarchy BVH cannot express)."""
    path = str(src.path)
    if src.problem is not None:  # a folder that could not be listed, a broken link, ...
        return ReadFile(index, src, failure=FailedFile(path, src.clip_id, "SourceError", src.problem))
    t0 = time.perf_counter()
    try:
        data = src.path.read_bytes()
    except OSError as exc:
        return ReadFile(index, src, failure=FailedFile(path, src.clip_id, "OSError", str(exc)))
    out = ReadFile(index, src, hashlib.sha256(data).hexdigest(), len(data))
    t1 = time.perf_counter()
    try:
        clip = read_bvh(data, name=path)
        out.skeleton = _skeleton_row(clip)
        out.clip, out.frames = clip, clip.num_frames
    except BVHParseError as exc:
        out.failure = FailedFile(path, src.clip_id, type(exc).__name__, exc.reason, exc.line)
    except (MocapArchiveError, ValueError) as exc:
        out.failure = FailedFile(path, src.clip_id, type(exc).__name__, str(exc))
    out.seconds = {"read": t1 - t0, "parse": time.perf_counter() - t1}
    return out


# ---- admission (source order) -------------------------------------------------------------


class Claims:
    """Which ids and bytes an archive (with the files decided so far) holds, and so what becomes
    of a file: packed, a duplicate (an alias when its id is free) or an id collision."""

    def __init__(self, index: pa.Table) -> None:
        ids = index.column("clip_id").to_pylist()
        shas = index.column("source_sha256").to_pylist()
        self.sha_of_id = dict(zip(ids, shas))
        aliases = index.column("alias_of").to_pylist()
        self.by_sha = {sha: cid for cid, sha, alias in zip(ids, shas, aliases) if alias is None}  # stored clips

    def decide(self, path: str, clip_id: str, sha: str) -> DuplicateFile | FailedFile | None:
        """None: the file is to be parsed and packed (then :meth:`claim` it)."""
        stored = self.by_sha.get(sha)
        owner = self.sha_of_id.get(clip_id)
        if owner is not None:
            if owner == sha and stored is not None:
                return DuplicateFile(path, clip_id, stored)
            held = f"; its bytes are stored as {stored!r}" if stored is not None else ""
            return FailedFile(
                path, clip_id, "ClipIdCollision", f"clip id {clip_id!r} is taken by another clip (different bytes){held}"
            )
        if stored is not None:
            self.sha_of_id[clip_id] = sha
            return DuplicateFile(path, clip_id, stored, alias=True)
        return None

    def claim(self, clip_id: str, sha: str) -> None:
        """A file that parsed: a later file with the same bytes or id in this run is caught too."""
        self.by_sha[sha] = clip_id
        self.sha_of_id[clip_id] = sha


class Admission:
    """The decisions of one write, made in source order: duplicates, failures (each with its
    file's index) and the skeleton rows that are new to the archive."""

    def __init__(self, index: pa.Table, skeletons: pa.Table) -> None:
        self.claims = Claims(index)
        self.skeleton_ids = set(skeletons.column("skeleton_id").to_pylist())
        self.skeleton_rows: list[dict] = []
        self.duplicates: list[tuple[int, DuplicateFile]] = []
        self.failed: list[tuple[int, FailedFile]] = []

    def admit(self, read: ReadFile) -> bool:
        """Decide one file (call in source order); True when it is to be encoded."""
        if read.sha256 is None:
            assert read.failure is not None
            self.failed.append((read.index, read.failure))
            return False
        outcome = self.claims.decide(str(read.src.path), read.src.clip_id, read.sha256)
        if isinstance(outcome, DuplicateFile):
            self.duplicates.append((read.index, outcome))
            return False
        if outcome is None and read.failure is not None:
            outcome = read.failure
        if isinstance(outcome, FailedFile):
            self.failed.append((read.index, outcome))
            return False
        assert read.skeleton is not None
        if read.skeleton["skeleton_id"] not in self.skeleton_ids:
            self.skeleton_rows.append(read.skeleton)
            self.skeleton_ids.add(read.skeleton["skeleton_id"])
        self.claims.claim(read.src.clip_id, read.sha256)
        return True


# ---- batches ------------------------------------------------------------------------------


@dataclass
class Batch:
    """Admitted files to encode together; ``number`` orders batches (0, 1, ...)."""

    number: int
    files: list[ReadFile]


class Batcher:
    """Groups admitted files, in order, into batches of at least ``samples`` frames x joints
    (the file that passes the bound closes its batch) or ``clips`` files."""

    def __init__(self, samples: int = DEFAULT_BATCH_SAMPLES, clips: int = DEFAULT_BATCH_CLIPS) -> None:
        if samples < 1 or clips < 1:
            raise SettingsError(f"batch samples and clips must be positive, got {samples} and {clips}")
        self.samples, self.clips = samples, clips
        self.open: list[ReadFile] = []
        self.filled = 0
        self.count = 0

    def add(self, read: ReadFile) -> Batch | None:
        """Add an admitted file; returns the batch it closes, if any."""
        self.open.append(read)
        self.filled += read.samples
        if self.filled >= self.samples or len(self.open) >= self.clips:
            return self.flush()
        return None

    def flush(self) -> Batch | None:
        """The open batch (None if empty)."""
        if not self.open:
            return None
        batch = Batch(self.count, self.open)
        self.count += 1
        self.open, self.filled = [], 0
        return batch



# ---- encode -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Coded:
    """One coded clip: its bytes and its index row, still without its place in a shard."""

    index: int
    data: bytes
    row: dict
    packed: PackedClip


@dataclass
class CodedBatch:
    """A batch after encoding: it holds no parsed motion any more, only coded bytes and rows."""

    number: int
    files: list[int]  # indices of every file of the batch
    clips: list[Coded]
    failed: list[tuple[int, FailedFile]]
    stages: dict[str, float]
    encode_seconds: float


def encode_stage(encoder: Encoder, batch: Batch, device: str | None, threads: int | None = None) -> CodedBatch:
    """``Encoder.encode_batch`` over one batch (on ``device``; None: numpy; ``threads``: its
    CPU threads), with its stage timings; a clip that fails to encode is a
    :class:`FailedFile`, the others get their row."""
    stages: dict[str, float] = {}
    t0 = time.perf_counter()
    results = encoder.encode_batch([f.clip for f in batch.files], device=device, timings=stages, threads=threads)
    seconds = time.perf_counter() - t0
    packed_at = now_utc()
    settings = encoder.settings
    clips: list[Coded] = []
    failed: list[tuple[int, FailedFile]] = []
    for f, enc in zip(batch.files, results):
        path, cid = str(f.src.path), f.src.clip_id
        if isinstance(enc, MocapArchiveError):
            failed.append((f.index, FailedFile(path, cid, type(enc).__name__, str(enc))))
            continue
        assert f.clip is not None and f.sha256 is not None
        rec = ClipRecord(cid, path, f.sha256, f.bvh_bytes, shard="", offset=0, checksum=checksum(enc.data))
        packed = PackedClip(
            cid, path, enc.frames, enc.joints, f.bvh_bytes, enc.size, enc.acl_raw_bytes, enc.max_error, settings.error_bound
        )
        clips.append(Coded(f.index, enc.data, clip_row(rec, f.clip, enc, settings, packed_at), packed))
    return CodedBatch(batch.number, [f.index for f in batch.files], clips, failed, stages, seconds)


# ---- write --------------------------------------------------------------------------------


@dataclass
class BatchResult:
    """What a batch adds to a write: its clips' rows and report entries (by file index), its
    encode failures, the shard files it wrote (Ray workers write their own; the local pipeline
    leaves this empty and lists its one writer's shards at the end), and its stage seconds."""

    number: int
    files: list[int]
    packed: list[tuple[int, dict, PackedClip]]
    failed: list[tuple[int, FailedFile]]
    stages: dict[str, float]
    encode_seconds: float
    write_seconds: float
    worker: int = 0
    shards: list[ShardEntry] = field(default_factory=list)


def write_stage(coded: CodedBatch, shards: ShardWriter, *, worker: int = 0) -> BatchResult:
    """Append a coded batch's bytes to ``shards``; each row gets its shard and offset."""
    t0 = time.perf_counter()
    packed = []
    for c in coded.clips:
        shard, offset = shards.write(c.data)
        packed.append((c.index, {**c.row, "shard": shard, "offset": offset}, c.packed))
    return BatchResult(
        coded.number, coded.files, packed, coded.failed, coded.stages, coded.encode_seconds,
        time.perf_counter() - t0, worker,
    )
