"""Packing BVH files into an archive, and appending to one.

Files stream through in batches sized by frames x joints, so memory stays bounded however
large the library; each batch goes to :meth:`Encoder.encode_batch` (on ``device``), its coded
bytes to new shard files. A file that cannot be read or coded is reported (file, line, reason)
and skipped; identical files (same sha256) are stored once, and a copy under another id keeps
that id as an alias of the stored clip. Nothing is visible to readers until the final manifest
rename, so an interrupted pack or append leaves the archive as it was; a write that fails (a
full disk) removes what it wrote and raises :class:`ArchiveWriteError`.

Every writer starts with :func:`state.begin_write` (the committed state must be consistent,
its unreferenced leftovers are deleted) and ends with a commit or :func:`state.abort_write`.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Protocol

import pyarrow as pa
import pyarrow.compute as pc

from mocap_archive import __version__
from mocap_archive.archive.index import (
    CLIP_SCHEMA,
    SKELETON_SCHEMA,
    ClipRecord,
    alias_row,
    append_rows,
    clip_row,
    skeleton_row,
    write_table,
)
from mocap_archive.archive.layout import (
    INDEX_DIR,
    MANIFEST_NAME,
    Manifest,
    ShardEntry,
    collect_garbage,
    commit_manifest,
    fsync_dir,
    is_layout_entry,
    new_file_name,
    now_utc,
    read_manifest,
    writer_lock,
    writing,
)
from mocap_archive.archive.shards import DEFAULT_SHARD_BYTES, ShardWriter, checksum
from mocap_archive.archive.sources import SourceFile, discover
from mocap_archive.archive.state import State, abort_write, begin_write, state_counts
from mocap_archive.bvh import read_bvh
from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings
from mocap_archive.errors import (
    ArchiveExistsError,
    ArchiveWriteError,
    BVHParseError,
    CorruptArchiveError,
    MocapArchiveError,
    SettingsError,
)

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
    """A file whose bytes equal the stored clip ``duplicate_of``; not stored again. ``alias``:
    its own id was free and now names that clip too (False: the id was that clip's already)."""

    source_path: str
    clip_id: str
    duplicate_of: str
    alias: bool = False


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
    created = _prepare_new_archive(root, overwrite)
    with writer_lock(root):
        committed = begin_write(root, archive_required=False)
        return _Packer(
            root,
            settings or CodecSettings(),
            start=State.empty(),
            committed=committed,
            created=created,
        ).run(files, device=device, shard_bytes=shard_bytes, batch_samples=batch_samples, on_progress=on_progress)


def _prepare_new_archive(root: Path, overwrite: bool) -> bool:
    """Refuse a target :func:`pack` must not write into, else create the folder (shared with
    :func:`mocap_archive.archive.distributed.pack_distributed`); True if it created it."""
    if root.exists():
        if not root.is_dir():
            raise ArchiveExistsError(f"{root} exists and is not a folder")
        foreign = [p.name for p in root.iterdir() if not is_layout_entry(p.name)]
        if foreign:
            raise ArchiveExistsError(f"{root} holds other files ({', '.join(sorted(foreign)[:3])}); use a new folder")
        if (root / MANIFEST_NAME).exists() and not overwrite:
            raise ArchiveExistsError(f"{root} is an archive already; pass overwrite=True to replace it")
        return False
    with writing(root):
        root.mkdir(parents=True)
    return True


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
    read_manifest(root)  # no archive there: say so before taking its lock
    with writer_lock(root):
        committed = begin_write(root, archive_required=True)
        return _Packer(
            root,
            settings or _archive_settings(committed.manifest),
            start=committed,
            committed=committed,
        ).run(files, device=device, shard_bytes=shard_bytes, batch_samples=batch_samples, on_progress=on_progress)


def _archive_settings(manifest: Manifest) -> CodecSettings:
    """The archive's own codec settings, from its manifest (checked: an append must not code
    with settings the archive never had)."""
    unknown = sorted(set(manifest.codec) - {f.name for f in fields(CodecSettings)})
    if unknown:
        raise CorruptArchiveError(f"manifest codec has unknown settings {unknown} (written by a newer mocap-archive?)")
    try:
        return CodecSettings.from_dict(manifest.codec)
    except (SettingsError, TypeError) as exc:
        raise CorruptArchiveError(f"manifest codec settings are invalid: {exc}") from None


class _Claims:
    """Which ids and bytes an archive (with the files decided so far) holds, and so what becomes
    of a file: packed, a duplicate (an alias when its id is free) or an id collision. One rule
    for :func:`pack`, :func:`append` and the Ray driver."""

    def __init__(self, index: pa.Table) -> None:
        ids = index.column("clip_id").to_pylist()
        shas = index.column("source_sha256").to_pylist()
        self.sha_of_id = dict(zip(ids, shas))
        aliases = index.column("alias_of").to_pylist()
        self.by_sha = {sha: cid for cid, sha, alias in zip(ids, shas, aliases) if alias is None}  # stored clips

    def decide(self, path: str, clip_id: str, sha: str) -> "DuplicateFile | FailedFile | None":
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

    def release(self, clip_id: str, sha: str) -> None:
        """A claimed file that failed to encode."""
        self.by_sha.pop(sha, None)
        self.sha_of_id.pop(clip_id, None)


class _Shards(Protocol):
    entries: list[ShardEntry]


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
        start: State,
        committed: State,
        created: bool = False,
    ) -> None:
        """``start``: the state the new one extends (empty for a pack); ``committed``: the state
        on disk (the old archive a pack replaces); ``created``: this write made the folder."""
        self.root = root
        self.settings = settings
        from mocap_archive.codec.encoder import Encoder  # imports Warp, which index readers never need

        self.encoder = Encoder(settings)
        self.committed = committed
        self.created = created
        self.generation = committed.manifest.generation + 1 if committed.manifest else 1
        self.created_at = start.manifest.created_at if start.manifest else now_utc().isoformat()
        self.base = start.manifest  # the committed state an append builds on; None for a pack
        self.index = start.index
        self.skeletons = start.skeletons
        self.codec = self.base.codec if self.base else settings.to_dict()
        self.claims = _Claims(start.index)
        self.skeleton_ids = set(start.skeletons.column("skeleton_id").to_pylist())
        self.report = PackReport(str(root), self.generation)
        self.rows: list[dict] = []
        self.row_tables: list[pa.Table] = []  # earlier batches' rows, columnar (~10x smaller than dicts)
        self.skeleton_rows: list[dict] = []

    @contextmanager
    def transaction(self) -> Iterator[None]:
        """Run the write; if anything fails, remove what it made (:func:`state.abort_write`)."""
        try:
            yield
        except BaseException as exc:
            as_was = abort_write(self.root, self.committed, self.generation, created=self.created)
            if isinstance(exc, ArchiveWriteError):
                outcome = f"{self.root} was left as it was" if as_was else "its new state was committed"
                raise ArchiveWriteError(f"{exc}; {outcome}") from None
            raise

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

        with self.transaction():
            with ShardWriter(self.root, self.generation, shard_bytes=shard_bytes) as shards:
                for batch, consumed in self._batches(files, batch_samples, progress):
                    self._encode(batch, shards, device)
                    done_bytes += sum(sizes[done : done + consumed])
                    done += consumed
                    progress(done)
            if self.rows or self.row_tables or self.base is None or any(d.alias for d in self.report.duplicates):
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
        outcome = self.claims.decide(path, src.clip_id, sha)
        if isinstance(outcome, DuplicateFile):
            self.report.duplicates.append(outcome)
            return None
        if isinstance(outcome, FailedFile):
            self.report.failed.append(outcome)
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
        self.claims.claim(src.clip_id, sha)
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
                self.claims.release(p.src.clip_id, p.sha256)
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

    def _commit(self, shards: _Shards) -> None:
        """Write the new index tables, then switch the manifest, then drop unreferenced files."""
        index = append_rows(pa.concat_tables([self.index, *self.row_tables]), self._new_rows(), CLIP_SCHEMA)
        skeletons = append_rows(self.skeletons, self.skeleton_rows, SKELETON_SCHEMA)
        used = set(index.column("skeleton_id").to_pylist())  # skeletons of failed files drop out
        skeletons = skeletons.filter(pa.array([s in used for s in skeletons.column("skeleton_id").to_pylist()], pa.bool_()))
        index_name = new_file_name(INDEX_DIR, "clips", self.generation, ".parquet")
        skeleton_name = new_file_name(INDEX_DIR, "skeletons", self.generation, ".parquet")
        checksums = {
            index_name: write_table(index, self.root / index_name),
            skeleton_name: write_table(skeletons, self.root / skeleton_name),
        }
        with writing(self.root / INDEX_DIR):
            fsync_dir(self.root / INDEX_DIR)
        all_shards = (self.base.shards if self.base else ()) + tuple(shards.entries)
        manifest = Manifest(
            generation=self.generation,
            codec=self.codec,
            counts=state_counts(index, skeletons, all_shards),
            shards=all_shards,
            index=index_name,
            skeletons=skeleton_name,
            created_at=self.created_at,
            updated_at=now_utc().isoformat(),
            library_version=__version__,
            extra={"checksums": checksums},
        )
        commit_manifest(self.root, manifest)
        try:
            collect_garbage(self.root, State(manifest, index, skeletons).referenced())
        except ArchiveWriteError:
            pass  # committed; what is left is unreferenced, and the next writer deletes it

    def _new_rows(self) -> list[dict]:
        """This run's rows (dicts) and one row per alias, pointing at its stored clip's bytes.
        An alias whose clip failed to encode fails with it."""
        aliases = [d for d in self.report.duplicates if d.alias]
        if not aliases:
            return self.rows
        wanted = pa.array(sorted({d.duplicate_of for d in aliases}), pa.string())
        stored = {r["clip_id"]: r for r in self.rows if r["clip_id"] in set(wanted.to_pylist())}
        for table in (self.index, *self.row_tables):
            hits = table.filter(pc.and_(pc.is_in(table.column("clip_id"), value_set=wanted), pc.is_null(table.column("alias_of"))))
            stored.update((r["clip_id"], r) for r in hits.to_pylist())
        failed = {f.clip_id: f for f in self.report.failed}
        packed_at = now_utc()
        rows = list(self.rows)
        for d in aliases:
            if d.duplicate_of in stored:
                rows.append(alias_row(stored[d.duplicate_of], d.clip_id, d.source_path, packed_at))
                continue
            self.report.duplicates.remove(d)
            f = failed[d.duplicate_of]
            self.report.failed.append(
                FailedFile(d.source_path, d.clip_id, f.error, f"same bytes as {d.duplicate_of!r}: {f.reason}", f.line)
            )
        return rows


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0
