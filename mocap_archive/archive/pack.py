"""Packing BVH files into an archive, and appending to one.

Files stream through in batches sized by frames x joints, so memory stays bounded however
large the library; each batch goes to :meth:`Encoder.encode_batch` (on ``device``), its coded
bytes to new shard files. A file that cannot be read or coded is reported (file, line, reason)
and skipped; identical files (same sha256) are packed once. Nothing is visible to readers
until the final manifest rename, so an interrupted pack or append leaves the archive as it was.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa

from mocap_archive import __version__
from mocap_archive.archive.index import (
    CLIP_SCHEMA,
    SKELETON_SCHEMA,
    ClipRecord,
    append_rows,
    clip_row,
    read_table,
    skeleton_row,
    write_table,
)
from mocap_archive.archive.layout import (
    INDEX_DIR,
    MANIFEST_NAME,
    Manifest,
    collect_garbage,
    commit_manifest,
    fsync_dir,
    is_layout_entry,
    new_file_name,
    now_utc,
    read_manifest,
    table_checksum,
    writer_lock,
)
from mocap_archive.archive.shards import DEFAULT_SHARD_BYTES, ShardWriter, checksum
from mocap_archive.archive.sources import SourceFile, discover
from mocap_archive.bvh import read_bvh
from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings
from mocap_archive.errors import ArchiveExistsError, BVHParseError, MocapArchiveError

__all__ = [
    "pack",
    "append",
    "PackReport",
    "PackedClip",
    "DuplicateFile",
    "FailedFile",
    "PackProgress",
    "DEFAULT_BATCH_SAMPLES",
]

#: frames x joints per encode_batch call: ~4M samples keep a batch's float64 arrays near 1 GB
DEFAULT_BATCH_SAMPLES = 1 << 22
#: clips per encode_batch call at most: a batch of tiny clips is bounded by its clip count, since
#: each parsed clip and its coded result cost far more than its samples suggest
DEFAULT_BATCH_CLIPS = 512


@dataclass(frozen=True)
class PackedClip:
    clip_id: str
    source_path: str
    frames: int
    joints: int
    bvh_bytes: int
    coded_bytes: int
    acl_raw_bytes: int
    max_error: float
    error_bound: float


@dataclass(frozen=True)
class DuplicateFile:
    """A file whose bytes equal an already packed one; not stored again."""

    source_path: str
    clip_id: str
    duplicate_of: str


@dataclass(frozen=True)
class FailedFile:
    """A file that was skipped; ``line`` is the 1-based BVH line where known."""

    source_path: str
    clip_id: str
    error: str  # exception class name
    reason: str
    line: int | None = None

    def __post_init__(self) -> None:
        # codec errors start with the clip's source path, which source_path already holds
        if self.reason.startswith(f"{self.source_path}: "):
            object.__setattr__(self, "reason", self.reason[len(self.source_path) + 2 :])


@dataclass(frozen=True)
class PackProgress:
    """Handed to ``on_progress`` after each file read and each batch: files finished (packed,
    duplicate or failed) and files read, of which those past ``files_done`` await encoding."""

    files_done: int
    files_total: int
    bytes_done: int
    bytes_total: int
    clips_packed: int
    failed: int
    files_read: int = 0


@dataclass
class PackReport:
    archive: str
    generation: int
    packed: list[PackedClip] = field(default_factory=list)
    duplicates: list[DuplicateFile] = field(default_factory=list)
    failed: list[FailedFile] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """True when no file failed (duplicates are not failures)."""
        return not self.failed

    def totals(self) -> dict[str, int | float]:
        bvh = sum(c.bvh_bytes for c in self.packed)
        coded = sum(c.coded_bytes for c in self.packed)
        acl = sum(c.acl_raw_bytes for c in self.packed)
        return {
            "clips": len(self.packed),
            "frames": sum(c.frames for c in self.packed),
            "bvh_bytes": bvh,
            "coded_bytes": coded,
            "acl_raw_bytes": acl,
            "ratio_vs_bvh": bvh / coded if coded else 0.0,
            "ratio_vs_acl_raw": acl / coded if coded else 0.0,
            "max_error": max((c.max_error for c in self.packed), default=0.0),
        }

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        d["totals"] = self.totals()
        return d


def pack(
    sources: Sequence[str | Path] | str | Path,
    out_dir: str | Path,
    *,
    settings: CodecSettings | None = None,
    device: str | None = None,
    shard_bytes: int = DEFAULT_SHARD_BYTES,
    clip_ids: Sequence[str] | None = None,
    prefix: str = "",
    source_names: bool = False,
    overwrite: bool = False,
    batch_samples: int = DEFAULT_BATCH_SAMPLES,
    on_progress: Callable[[PackProgress], None] | None = None,
) -> PackReport:
    """Pack BVH files (folders recursively, globs, single files) into a new archive at ``out_dir``.

    Refuses (:class:`ArchiveExistsError`) an existing archive unless ``overwrite``, and any
    folder holding files of its own. ``device`` None encodes with the numpy reference path;
    a Warp device name ("cpu", "cuda") with the batched kernels. ``clip_ids``, ``prefix`` and
    ``source_names`` name the clips (see :func:`mocap_archive.archive.sources.discover`).
    """
    root = Path(out_dir)
    files = discover(sources, clip_ids=clip_ids, prefix=prefix, source_names=source_names)
    _prepare_new_archive(root, overwrite)
    with writer_lock(root):
        return _Packer(
            root,
            settings or CodecSettings(),
            generation=_new_generation(root),
            created_at=now_utc().isoformat(),
            index=CLIP_SCHEMA.empty_table(),
            skeletons=SKELETON_SCHEMA.empty_table(),
        ).run(files, device=device, shard_bytes=shard_bytes, batch_samples=batch_samples, on_progress=on_progress)


def _prepare_new_archive(root: Path, overwrite: bool) -> None:
    """Refuse a target :func:`pack` must not write into, else create the folder (shared with
    :func:`mocap_archive.archive.distributed.pack_distributed`)."""
    if root.exists():
        if not root.is_dir():
            raise ArchiveExistsError(f"{root} exists and is not a folder")
        foreign = [p.name for p in root.iterdir() if not is_layout_entry(p.name)]
        if foreign:
            raise ArchiveExistsError(f"{root} holds other files ({', '.join(sorted(foreign)[:3])}); use a new folder")
        if (root / MANIFEST_NAME).exists() and not overwrite:
            raise ArchiveExistsError(f"{root} is an archive already; pass overwrite=True to replace it")
    root.mkdir(parents=True, exist_ok=True)


def _new_generation(root: Path) -> int:
    """Generation of a new archive at ``root`` (call under the writer lock)."""
    if (root / MANIFEST_NAME).exists():
        try:  # only to keep generations increasing; a damaged archive is replaced all the same
            return read_manifest(root).generation + 1
        except MocapArchiveError:
            pass
    return 1


def append(
    archive: str | Path,
    sources: Sequence[str | Path] | str | Path,
    *,
    settings: CodecSettings | None = None,
    device: str | None = None,
    shard_bytes: int = DEFAULT_SHARD_BYTES,
    clip_ids: Sequence[str] | None = None,
    prefix: str = "",
    source_names: bool = False,
    batch_samples: int = DEFAULT_BATCH_SAMPLES,
    on_progress: Callable[[PackProgress], None] | None = None,
) -> PackReport:
    """Add files to an existing archive in new shard files (committed shards are never rewritten).

    A clip id already in the archive fails that file, unless its bytes are the same (then it
    is a duplicate). ``settings`` default to the archive's own.
    """
    root = Path(archive)
    files = discover(sources, clip_ids=clip_ids, prefix=prefix, source_names=source_names)
    with writer_lock(root):
        m = read_manifest(root)
        return _Packer(
            root,
            settings or CodecSettings.from_dict(m.codec),
            generation=m.generation + 1,
            created_at=m.created_at,
            index=read_table(root / m.index, CLIP_SCHEMA, table_checksum(m, m.index)),
            skeletons=read_table(root / m.skeletons, SKELETON_SCHEMA, table_checksum(m, m.skeletons)),
            base=m,
        ).run(files, device=device, shard_bytes=shard_bytes, batch_samples=batch_samples, on_progress=on_progress)


@dataclass
class _Pending:
    """A parsed file waiting for its batch to be encoded."""

    src: SourceFile
    clip: Clip
    sha256: str
    bvh_bytes: int


class _Packer:
    """One write transaction: the state it starts from, the rows it adds, the commit."""

    def __init__(
        self,
        root: Path,
        settings: CodecSettings,
        *,
        generation: int,
        created_at: str,
        index: pa.Table,
        skeletons: pa.Table,
        base: Manifest | None = None,
    ) -> None:
        self.root = root
        self.settings = settings
        from mocap_archive.codec.encoder import Encoder  # imports Warp, which index readers never need

        self.encoder = Encoder(settings)
        self.generation = generation
        self.created_at = created_at
        self.index = index
        self.skeletons = skeletons
        self.base = base  # the committed state an append builds on; None for a new archive
        self.codec = base.codec if base else settings.to_dict()
        ids = index.column("clip_id").to_pylist()
        self.ids = set(ids)
        self.by_sha = dict(zip(index.column("source_sha256").to_pylist(), ids))
        self.skeleton_ids = set(skeletons.column("skeleton_id").to_pylist())
        self.report = PackReport(str(root), generation)
        self.rows: list[dict] = []
        self.row_tables: list[pa.Table] = []  # earlier batches' rows, columnar (~10x smaller than dicts)
        self.skeleton_rows: list[dict] = []

    def run(
        self,
        files: list[SourceFile],
        *,
        device: str | None,
        shard_bytes: int,
        batch_samples: int,
        on_progress: Callable[[PackProgress], None] | None,
    ) -> PackReport:
        start = time.perf_counter()
        sizes = [_size(f.path) for f in files]
        total = sum(sizes)
        done = done_bytes = 0

        def progress(read: int) -> None:
            if on_progress is not None:
                report = self.report
                on_progress(
                    PackProgress(done, len(files), done_bytes, total, len(report.packed), len(report.failed), read)
                )

        with ShardWriter(self.root, self.generation, shard_bytes=shard_bytes) as shards:
            for batch, consumed in self._batches(files, batch_samples, progress):
                self._encode(batch, shards, device)
                done_bytes += sum(sizes[done : done + consumed])
                done += consumed
                progress(done)
        if self.rows or self.row_tables or self.base is None:
            self._commit(shards)
        self.report.seconds = time.perf_counter() - start
        return self.report

    def _batches(
        self, files: list[SourceFile], batch_samples: int, on_read: Callable[[int], None]
    ) -> Iterator[tuple[list[_Pending], int]]:
        """Parsed files in batches of about ``batch_samples`` frames x joints, each with the
        number of input files it accounts for (duplicates and failures included); ``on_read``
        gets the count of files read after each one."""
        batch: list[_Pending] = []
        samples = consumed = 0
        for read, src in enumerate(files, 1):
            consumed += 1
            pending = self._read(src)
            on_read(read)
            if pending is None:
                continue
            batch.append(pending)
            samples += pending.clip.num_frames * pending.clip.skeleton.num_joints
            if samples >= batch_samples or len(batch) >= DEFAULT_BATCH_CLIPS:
                yield batch, consumed
                batch, samples, consumed = [], 0, 0
        if batch or consumed:
            yield batch, consumed

    def _read(self, src: SourceFile) -> _Pending | None:
        """Hash and parse one file; duplicates and failures are recorded and give None."""
        path = str(src.path)
        if src.problem is not None:  # a folder that could not be listed, a broken link, ...
            self._fail(src, "SourceError", src.problem)
            return None
        try:
            data = src.path.read_bytes()
        except OSError as exc:
            self._fail(src, "OSError", str(exc))
            return None
        sha = hashlib.sha256(data).hexdigest()
        if sha in self.by_sha:
            self.report.duplicates.append(DuplicateFile(path, src.clip_id, self.by_sha[sha]))
            return None
        if src.clip_id in self.ids:
            self._fail(src, "ClipIdCollision", f"clip id {src.clip_id!r} is taken by another clip (different bytes)")
            return None
        try:
            clip = read_bvh(data, name=path)
            self._add_skeleton(clip)
        except BVHParseError as exc:
            self._fail(src, type(exc).__name__, exc.reason, exc.line)
            return None
        except (MocapArchiveError, ValueError) as exc:  # ValueError: a hierarchy BVH cannot express
            self._fail(src, type(exc).__name__, str(exc))
            return None
        # claimed now, so a later file with the same bytes or id in this run is caught too
        self.by_sha[sha] = src.clip_id
        self.ids.add(src.clip_id)
        return _Pending(src, clip, sha, len(data))

    def _add_skeleton(self, clip: Clip) -> None:
        sk = clip.skeleton
        if sk.fingerprint not in self.skeleton_ids:
            self.skeleton_rows.append(skeleton_row(sk))
            self.skeleton_ids.add(sk.fingerprint)

    def _encode(self, batch: list[_Pending], shards: ShardWriter, device: str | None) -> None:
        if not batch:
            return
        results = self.encoder.encode_batch([p.clip for p in batch], device=device)
        packed_at = now_utc()
        start = len(self.rows)
        for p, enc in zip(batch, results):
            if isinstance(enc, MocapArchiveError):
                self._fail(p.src, type(enc).__name__, str(enc))
                del self.by_sha[p.sha256]
                self.ids.discard(p.src.clip_id)
                continue
            shard, offset = shards.write(enc.data)
            rec = ClipRecord(p.src.clip_id, str(p.src.path), p.sha256, p.bvh_bytes, shard, offset, checksum(enc.data))
            self.rows.append(clip_row(rec, p.clip, enc, self.settings, packed_at))
            self.report.packed.append(
                PackedClip(
                    p.src.clip_id, str(p.src.path), enc.frames, enc.joints, p.bvh_bytes, enc.size,
                    enc.acl_raw_bytes, enc.max_error, self.settings.error_bound,
                )
            )
        if len(self.rows) > start:  # memory per clip stays a few hundred bytes, however many clips
            self.row_tables.append(pa.Table.from_pylist(self.rows[start:], schema=CLIP_SCHEMA))
            del self.rows[start:]

    def _fail(self, src: SourceFile, error: str, reason: str, line: int | None = None) -> None:
        self.report.failed.append(FailedFile(str(src.path), src.clip_id, error, reason, line))

    def _commit(self, shards: ShardWriter) -> None:
        """Write the new index tables, then switch the manifest, then drop unreferenced files."""
        index = append_rows(pa.concat_tables([self.index, *self.row_tables]), self.rows, CLIP_SCHEMA)
        skeletons = append_rows(self.skeletons, self.skeleton_rows, SKELETON_SCHEMA)
        used = set(index.column("skeleton_id").to_pylist())  # skeletons of failed files drop out
        skeletons = skeletons.filter(pa.array([s in used for s in skeletons.column("skeleton_id").to_pylist()], pa.bool_()))
        (self.root / INDEX_DIR).mkdir(exist_ok=True)
        index_name = new_file_name(INDEX_DIR, "clips", self.generation, ".parquet")
        skeleton_name = new_file_name(INDEX_DIR, "skeletons", self.generation, ".parquet")
        checksums = {
            index_name: write_table(index, self.root / index_name),
            skeleton_name: write_table(skeletons, self.root / skeleton_name),
        }
        fsync_dir(self.root / INDEX_DIR)
        all_shards = (self.base.shards if self.base else ()) + tuple(shards.entries)
        manifest = Manifest(
            generation=self.generation,
            codec=self.codec,
            counts={
                "clips": index.num_rows,
                "frames": sum(index.column("frames").to_pylist()),
                "skeletons": skeletons.num_rows,
                "shards": len(all_shards),
                "coded_bytes": sum(index.column("coded_bytes").to_pylist()),
                "bvh_bytes": sum(index.column("bvh_bytes").to_pylist()),
            },
            shards=all_shards,
            index=index_name,
            skeletons=skeleton_name,
            created_at=self.created_at,
            updated_at=now_utc().isoformat(),
            library_version=__version__,
            extra={"checksums": checksums},
        )
        commit_manifest(self.root, manifest)
        collect_garbage(self.root, manifest)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0
