"""The archive's two Parquet tables: one row per clip, one row per distinct skeleton.

Both are plain Parquet with flat columns (only ``warnings`` and ``names`` are lists), so
pandas, polars and DuckDB read them directly. The clip index is small (a few hundred bytes a
clip), so each commit writes it whole under a new name rather than editing it in place.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.parquet as pq

from mocap_archive.bvh import hierarchy_text
from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings
from mocap_archive.codec.format import REPRESENTATION_IDS, unpack_container
from mocap_archive.errors import CorruptArchiveError
from mocap_archive.skeleton import Skeleton

if TYPE_CHECKING:
    from mocap_archive.codec import EncodedClip

__all__ = [
    "CLIP_SCHEMA",
    "SKELETON_SCHEMA",
    "ClipRecord",
    "clip_row",
    "skeleton_row",
    "append_rows",
    "write_table",
    "read_table",
    "file_checksum",
]

CLIP_SCHEMA = pa.schema(
    [
        ("clip_id", pa.string()),
        ("source_path", pa.string()),
        ("source_sha256", pa.string()),  # of the source file's bytes
        ("shard", pa.string()),  # shard file, relative to the archive
        ("offset", pa.int64()),
        ("length", pa.int64()),
        ("checksum", pa.string()),  # blake2b-16 hex of the coded bytes
        ("frames", pa.int64()),
        ("frame_time", pa.float64()),  # seconds
        ("frame_time_text", pa.string()),  # as written in the file
        ("fps", pa.float64()),
        ("joints", pa.int32()),  # End Sites included
        ("skeleton_id", pa.string()),  # Skeleton.fingerprint
        ("duration", pa.float64()),  # seconds
        ("error_bound", pa.float64()),  # in the clip's length unit
        ("metric", pa.string()),
        ("representation", pa.string()),
        ("predictor", pa.string()),
        ("max_error", pa.float64()),  # of the bounded metric
        ("max_position_error", pa.float64()),
        ("mean_position_error", pa.float64()),
        ("coded_bytes", pa.int64()),
        ("bvh_bytes", pa.int64()),
        ("acl_raw_bytes", pa.int64()),
        ("warnings", pa.list_(pa.string())),
        ("packed_at", pa.timestamp("us", tz="UTC")),
    ]
)

SKELETON_SCHEMA = pa.schema(
    [
        ("skeleton_id", pa.string()),
        ("hierarchy_text", pa.string()),  # BVH HIERARCHY section, reads back exactly
        ("joints", pa.int32()),
        ("names", pa.list_(pa.string())),
    ]
)


@dataclass(frozen=True)
class ClipRecord:
    """Where one clip's coded bytes went, with what the index says about its source."""

    clip_id: str
    source_path: str
    source_sha256: str
    bvh_bytes: int
    shard: str
    offset: int
    checksum: str


_REPRESENTATION_NAMES = {v: k for k, v in REPRESENTATION_IDS.items()}


def clip_row(
    rec: ClipRecord, clip: Clip, enc: EncodedClip, settings: CodecSettings, packed_at: datetime
) -> dict:
    """The index row of a packed clip; ``representation`` is the one the coded bytes use
    (with ``representation="auto"`` the encoder picks per clip)."""
    representation = _REPRESENTATION_NAMES[unpack_container(enc.data).representation_id]
    return {
        "clip_id": rec.clip_id,
        "source_path": rec.source_path,
        "source_sha256": rec.source_sha256,
        "shard": rec.shard,
        "offset": rec.offset,
        "length": enc.size,
        "checksum": rec.checksum,
        "frames": clip.num_frames,
        "frame_time": clip.frame_time,
        "frame_time_text": clip.frame_time_text,
        "fps": clip.fps,
        "joints": clip.skeleton.num_joints,
        "skeleton_id": clip.skeleton.fingerprint,
        "duration": clip.duration,
        "error_bound": settings.error_bound,
        "metric": settings.metric,
        "representation": representation,
        "predictor": settings.predictor,
        "max_error": enc.max_error,
        "max_position_error": enc.max_position_error,
        "mean_position_error": enc.mean_position_error,
        "coded_bytes": enc.size,
        "bvh_bytes": rec.bvh_bytes,
        "acl_raw_bytes": enc.acl_raw_bytes,
        "warnings": list(clip.warnings),
        "packed_at": packed_at,
    }


def skeleton_row(skeleton: Skeleton) -> dict:
    return {
        "skeleton_id": skeleton.fingerprint,
        "hierarchy_text": hierarchy_text(skeleton),
        "joints": skeleton.num_joints,
        "names": list(skeleton.names),
    }


def append_rows(table: pa.Table, rows: Sequence[dict], schema: pa.Schema) -> pa.Table:
    """``table`` followed by ``rows`` (dicts keyed by column)."""
    if not rows:
        return table
    return pa.concat_tables([table, pa.Table.from_pylist(list(rows), schema=schema)])


def write_table(table: pa.Table, path: Path) -> str:
    """Write a Parquet file and fsync it (it must be durable before a manifest names it);
    returns the file's :func:`file_checksum`, which the manifest records."""
    pq.write_table(table, path, compression="zstd")
    with open(path, "rb+") as f:
        os.fsync(f.fileno())
        f.seek(0)
        return file_checksum(f.read())


def file_checksum(data: bytes) -> str:
    """blake2b-16 hex of a whole index file: Parquet does not check its pages, so a flipped
    byte could otherwise read back as a wrong offset, id or frame count."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def read_table(path: Path, schema: pa.Schema, checksum: str | None = None) -> pa.Table:
    """Read an index table, checked against the manifest's ``checksum`` of it when given
    (archives written before checksums were recorded have none)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CorruptArchiveError(f"{path}: unreadable index table: {exc}") from None
    if checksum is not None and file_checksum(data) != checksum:
        raise CorruptArchiveError(f"{path}: index table is damaged (checksum mismatch)")
    try:
        # ParquetFile.read without threads starts no Arrow worker thread (pq.read_table starts
        # two, even with use_threads=False): a worker still alive when a short command exits
        # aborted 1 run in ~60 with "terminate called without an active exception" (rc 134)
        table = pq.ParquetFile(pa.BufferReader(data)).read(use_threads=False)
        table.validate(full=True)  # e.g. invalid UTF-8 in a string column, found now, not later
        missing = [n for n in schema.names if n not in table.column_names]
    except Exception as exc:  # noqa: BLE001 - whatever pyarrow raises on damaged bytes
        raise CorruptArchiveError(f"{path}: unreadable index table: {type(exc).__name__}: {exc}") from None
    if missing:
        raise CorruptArchiveError(f"{path}: index table lacks columns {missing}")
    return table
