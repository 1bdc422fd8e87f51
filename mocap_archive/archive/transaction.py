"""One write transaction (a pack, an append, a Ray pack): decisions and batch results in,
progress out, then one commit, or an abort that leaves the archive as it was.

Whoever runs the stages (:mod:`.pipeline` on threads here, :mod:`.distributed` on Ray
actors) feeds a :class:`Transaction`: :meth:`~Transaction.admit` each file read, in source
order, and :meth:`~Transaction.add` each batch's :class:`~.stages.BatchResult`, in any order;
:meth:`~Transaction.commit` then writes the index tables and switches the manifest. The
report lists files in source order (packed clips, duplicates, failures), so it does not depend
on batch sizes, pools or worker counts.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from mocap_archive import __version__
from mocap_archive.archive.index import CLIP_SCHEMA, SKELETON_SCHEMA, alias_row, append_rows, write_table
from mocap_archive.archive.layout import (
    INDEX_DIR,
    Manifest,
    ShardEntry,
    collect_garbage,
    commit_manifest,
    fsync_dir,
    new_file_name,
    now_utc,
    writing,
)
from mocap_archive.archive.report import DuplicateFile, FailedFile, PackedClip, PackProgress, PackReport
from mocap_archive.archive.sources import SourceFile
from mocap_archive.archive.stages import Admission, BatchResult, ReadFile
from mocap_archive.archive.state import State, abort_write, state_counts
from mocap_archive.codec.settings import CodecSettings
from mocap_archive.errors import ArchiveWriteError

__all__ = ["Transaction", "file_size"]


def file_size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


class Transaction:
    """One write of ``root`` (the caller holds its writer lock and ran ``begin_write``).

    ``start``: the state the new one extends (empty for a pack); ``committed``: the state on
    disk (the old archive a pack replaces); ``created``: this write made the folder; ``files``:
    the sources, in order, for progress (sizes) and the report.
    """

    def __init__(
        self,
        root: Path,
        settings: CodecSettings,
        *,
        start: State,
        committed: State,
        files: Sequence[SourceFile],
        created: bool = False,
        on_progress: Callable[[PackProgress], None] | None = None,
    ) -> None:
        self.root = root
        self.settings = settings
        self.start = start
        self.committed = committed
        self.created = created
        self.generation = committed.manifest.generation + 1 if committed.manifest else 1
        self.codec = start.manifest.codec if start.manifest else settings.to_dict()
        self.admission = Admission(start.index, start.skeletons)
        self.report = PackReport(str(root), self.generation)
        self.timings = self.report.timings
        self.sizes = [file_size(f.path) for f in files]
        self.on_progress = on_progress
        self._tables: dict[int, pa.Table] = {}  # each batch's rows, columnar (~10x smaller than dicts)
        self._packed: dict[int, list[PackedClip]] = {}
        self._encode_failed: list[tuple[int, FailedFile]] = []
        self._read = self._done = self._done_bytes = self._clips = 0
        self._bytes_total = sum(self.sizes)
        self._started = time.perf_counter()

    @contextmanager
    def aborting(self) -> Iterator[None]:
        """Run the write; if anything fails, remove what it made (:func:`state.abort_write`)."""
        try:
            yield
        except BaseException as exc:
            as_was = abort_write(self.root, self.committed, self.generation, created=self.created)
            if isinstance(exc, ArchiveWriteError):
                outcome = f"{self.root} was left as it was" if as_was else "its new state was committed"
                raise ArchiveWriteError(f"{exc}; {outcome}") from None
            raise

    # -- feeding it

    def admit(self, read: ReadFile) -> bool:
        """Decide one file read (call in source order); True when it is to be encoded. A file
        that is not is finished, and reported as such."""
        t0 = time.perf_counter()
        admitted = self.admission.admit(read)
        self.timings.add(read.seconds)
        self._read += 1
        self._finish([] if admitted else [read.index])
        self.timings.busy("admit", time.perf_counter() - t0)
        return admitted

    def add(self, result: BatchResult) -> None:
        """A batch encoded and written (batches in any order, each once)."""
        if result.number in self._tables:
            raise ValueError(f"batch {result.number} was added twice")
        self._tables[result.number] = pa.Table.from_pylist([row for _, row, _ in result.packed], schema=CLIP_SCHEMA)
        self._packed[result.number] = [clip for _, _, clip in result.packed]
        self._encode_failed += result.failed
        self._clips += len(result.packed)
        self.timings.add({**result.stages, "encode": result.encode_seconds, "write": result.write_seconds})
        self._finish(result.files)

    def _finish(self, indices: list[int]) -> None:
        self._done += len(indices)
        self._done_bytes += sum(self.sizes[i] for i in indices)
        if self.on_progress is not None:
            failed = len(self.admission.failed) + len(self._encode_failed)
            self.on_progress(
                PackProgress(
                    self._done, len(self.sizes), self._done_bytes, self._bytes_total, self._clips, failed, self._read
                )
            )

    def progress(self) -> None:
        """Report the state as it is (after the last file read, when no batch finished it)."""
        self._finish([])

    # -- the end

    def commit(self, shards: Sequence[ShardEntry]) -> PackReport:
        """Put the report in source order, then, when there is anything to commit (always for a
        new archive), write the index tables, switch the manifest and drop unreferenced files.
        ``shards``: every shard file this write made."""
        report = self.report
        failed = self.admission.failed + self._encode_failed
        lost = {f.clip_id: f for _, f in self._encode_failed}
        duplicates = []
        for i, d in self.admission.duplicates:  # a copy of a clip that failed to encode fails with it
            if d.duplicate_of in lost:
                f = lost[d.duplicate_of]
                reason = f"same bytes as {d.duplicate_of!r}: {f.reason}"
                failed.append((i, FailedFile(d.source_path, d.clip_id, f.error, reason, f.line)))
            else:
                duplicates.append(d)
        report.failed = [f for _, f in sorted(failed, key=lambda kf: kf[0])]
        report.duplicates = duplicates
        report.packed = [clip for b in sorted(self._packed) for clip in self._packed[b]]
        rows = [self._tables[b] for b in sorted(self._tables)]
        aliases = [d for d in duplicates if d.alias]
        if any(t.num_rows for t in rows) or self.start.manifest is None or aliases:
            t0 = time.perf_counter()
            self._write(rows, aliases, shards)
            self.timings.add({"commit": time.perf_counter() - t0})
            self.timings.busy("commit", time.perf_counter() - t0)
        report.seconds = time.perf_counter() - self._started
        return report

    def _write(self, rows: list[pa.Table], aliases: list[DuplicateFile], shards: Sequence[ShardEntry]) -> None:
        index = pa.concat_tables([self.start.index, *rows])
        index = append_rows(index, self._alias_rows(index, aliases), CLIP_SCHEMA)
        skeletons = append_rows(self.start.skeletons, self.admission.skeleton_rows, SKELETON_SCHEMA)
        used = pc.is_in(skeletons.column("skeleton_id"), value_set=index.column("skeleton_id").combine_chunks())
        skeletons = skeletons.filter(used)  # skeletons of failed files drop out
        index_name = new_file_name(INDEX_DIR, "clips", self.generation, ".parquet")
        skeleton_name = new_file_name(INDEX_DIR, "skeletons", self.generation, ".parquet")
        checksums = {
            index_name: write_table(index, self.root / index_name),
            skeleton_name: write_table(skeletons, self.root / skeleton_name),
        }
        with writing(self.root / INDEX_DIR):
            fsync_dir(self.root / INDEX_DIR)
        base = self.start.manifest
        all_shards = (base.shards if base else ()) + tuple(shards)
        manifest = Manifest(
            generation=self.generation,
            codec=self.codec,
            counts=state_counts(index, skeletons, all_shards),
            shards=all_shards,
            index=index_name,
            skeletons=skeleton_name,
            created_at=base.created_at if base else now_utc().isoformat(),
            updated_at=now_utc().isoformat(),
            library_version=__version__,
            extra={"checksums": checksums},
        )
        commit_manifest(self.root, manifest)
        try:
            collect_garbage(self.root, State(manifest, index, skeletons).referenced())
        except ArchiveWriteError:
            pass  # committed; what is left is unreferenced, and the next writer deletes it

    @staticmethod
    def _alias_rows(index: pa.Table, aliases: list[DuplicateFile]) -> list[dict]:
        """One row per alias, pointing at its stored clip's bytes (in ``index``: the archive's
        rows and this write's)."""
        if not aliases:
            return []
        wanted = pa.array(sorted({d.duplicate_of for d in aliases}), pa.string())
        stored_rows = pc.and_(pc.is_in(index.column("clip_id"), value_set=wanted), pc.is_null(index.column("alias_of")))
        hits = index.filter(stored_rows)
        stored = {r["clip_id"]: r for r in hits.to_pylist()}
        packed_at = now_utc()
        return [alias_row(stored[d.duplicate_of], d.clip_id, d.source_path, packed_at) for d in aliases]
