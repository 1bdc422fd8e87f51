"""Packing BVH files into an archive, and appending to one.

Files stream through the pipeline of :mod:`mocap_archive.archive.pipeline` (read and parse on
a pool over all cores, admission in source order, batches sized by frames x joints encoded by
:meth:`Encoder.encode_batch` on ``device``, coded bytes to new shard files, all overlapped),
so memory stays bounded however large the library. A file that cannot be read or coded is
reported (file, line, reason) and skipped; identical files (same sha256) are stored once, and
a copy under another id keeps that id as an alias of the stored clip. Nothing is visible to
readers until the final manifest rename, so an interrupted pack or append leaves the archive
as it was; a write that fails (a full disk) removes what it wrote and raises
:class:`ArchiveWriteError`.

Every writer starts with :func:`state.begin_write` (the committed state must be consistent,
its unreferenced leftovers are deleted) and ends with a commit or :func:`state.abort_write`
(:class:`~mocap_archive.archive.transaction.Transaction`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from mocap_archive.archive.layout import (
    MANIFEST_NAME, Manifest, codec_settings, is_layout_entry, read_manifest, writer_lock, writing,
)
from mocap_archive.archive.pipeline import run_pipeline
from mocap_archive.archive.report import (
    DuplicateFile,
    EncodeWorker,
    FailedFile,
    PackedClip,
    PackProgress,
    PackReport,
    StageTimes,
)
from mocap_archive.archive.shards import DEFAULT_SHARD_BYTES
from mocap_archive.archive.sources import SourceFile, discover
from mocap_archive.archive.stages import DEFAULT_BATCH_CLIPS, DEFAULT_BATCH_SAMPLES, Batcher
from mocap_archive.archive.state import State, begin_write
from mocap_archive.archive.transaction import Transaction
from mocap_archive.codec import CodecSettings
from mocap_archive.errors import ArchiveExistsError, SettingsError

__all__ = [
    "pack",
    "append",
    "prepare_new_archive",
    "PackReport",
    "PackedClip",
    "DuplicateFile",
    "FailedFile",
    "PackProgress",
    "StageTimes",
    "DEFAULT_BATCH_SAMPLES",
    "DEFAULT_BATCH_CLIPS",
]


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
    batch_clips: int = DEFAULT_BATCH_CLIPS,
    read_workers: int | None = None,
    read_processes: bool | None = None,
    on_progress: Callable[[PackProgress], None] | None = None,
) -> PackReport:
    """Pack BVH files (folders recursively, globs, single files) into a new archive at ``out_dir``.

    Refuses (:class:`ArchiveExistsError`) an existing archive unless ``overwrite``, and any
    folder holding files of its own. ``device`` None encodes with the numpy reference path;
    a Warp device name ("cpu", "cuda") with the batched kernels. ``clip_ids``, ``prefix`` and
    ``source_names`` name the clips (see :func:`mocap_archive.archive.sources.discover`).
    ``batch_samples`` (frames x joints) and ``batch_clips`` bound one encode batch;
    ``read_workers`` (default every core) and ``read_processes`` (None: decided by
    :func:`mocap_archive.archive.pipeline.use_processes`) shape the read pool. The report
    lists files in source order, the same whatever the batch sizes and pools.
    """
    root = Path(out_dir)
    files = discover(sources, clip_ids=clip_ids, prefix=prefix, source_names=source_names)
    created = prepare_new_archive(root, overwrite)
    with writer_lock(root):
        committed = begin_write(root, archive_required=False)
        txn = Transaction(
            root, settings or CodecSettings(), start=State.empty(), committed=committed, files=files, created=created,
            on_progress=on_progress,
        )
        return _run(txn, files, device, shard_bytes, Batcher(batch_samples, batch_clips), read_workers, read_processes)


def prepare_new_archive(root: Path, overwrite: bool) -> bool:
    """Refuse a target a new pack (local or Ray) must not write into, else create the folder;
    True if it created it."""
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
    batch_clips: int = DEFAULT_BATCH_CLIPS,
    read_workers: int | None = None,
    read_processes: bool | None = None,
    on_progress: Callable[[PackProgress], None] | None = None,
) -> PackReport:
    """Add files to an existing archive in new shard files (committed shards are never rewritten).

    A clip id already in the archive fails that file, unless its bytes are the same (then it
    is a duplicate). ``settings`` default to the archive's own; the other arguments are
    :func:`pack`'s.
    """
    root = Path(archive)
    files = discover(sources, clip_ids=clip_ids, prefix=prefix, source_names=source_names)
    read_manifest(root)  # no archive there: say so before taking its lock
    with writer_lock(root):
        committed = begin_write(root, archive_required=True)
        assert committed.manifest is not None
        txn = Transaction(
            root, settings or codec_settings(committed.manifest), start=committed, committed=committed, files=files,
            on_progress=on_progress,
        )
        return _run(txn, files, device, shard_bytes, Batcher(batch_samples, batch_clips), read_workers, read_processes)


def _run(
    txn: Transaction,
    files: list[SourceFile],
    device: str | None,
    shard_bytes: int,
    batcher: Batcher,
    read_workers: int | None,
    read_processes: bool | None,
) -> PackReport:
    """The local write: the pipeline, then the commit (or, on any failure, the abort)."""
    from mocap_archive.codec.encoder import Encoder  # imports Warp, which index readers never need

    with txn.aborting():
        shards = run_pipeline(
            txn, files, Encoder(txn.settings), device=device, shard_bytes=shard_bytes, batcher=batcher,
            read_workers=read_workers, read_processes=read_processes,
        )
        txn.report.workers = [EncodeWorker(0, None if device is None else str(device), pid=os.getpid())]
        return txn.commit(shards)

