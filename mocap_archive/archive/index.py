"""The archive's two Parquet tables: one row per clip id, one row per distinct skeleton.

Both are plain Parquet with flat columns (only ``warnings`` and ``names`` are lists), so
pandas, polars and DuckDB read them directly. The clip index is small (a few hundred bytes a
clip), so each commit writes it whole under a new name rather than editing it in place.

Two columns came after the first archives of format 1, and :func:`read_table` fills them in
when it reads an older table, so every reader sees one schema:

* ``fps`` is the *nominal* rate (:func:`nominal_fps`: 120 for ``Frame Time: 0.00833333``), so
  ``fps == 120`` means what a user expects; ``fps_exact`` is ``1 / frame_time``.
* ``alias_of``: a file packed with the same bytes as a stored clip keeps its own id as an
  *alias*: a row of its own (its id and source path) pointing at the stored clip's bytes, with
  ``alias_of`` naming that clip (null on stored clips). Aliases add ids, not data.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from decimal import Decimal, InvalidOperation
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from mocap_archive.archive.layout import open_regular, writing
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
    "NULLABLE",
    "clip_row",
    "alias_row",
    "nominal_fps",
    "skeleton_row",
    "append_rows",
    "write_table",
    "read_table",
    "file_checksum",
]

CLIP_SCHEMA = pa.schema(
    [
        ("clip_id", pa.string()),
        ("alias_of", pa.string()),  # the stored clip whose bytes this id shares; null if stored
        ("source_path", pa.string()),
        ("source_sha256", pa.string()),  # of the source file's bytes
        ("shard", pa.string()),  # shard file, relative to the archive
        ("offset", pa.int64()),
        ("length", pa.int64()),
        ("checksum", pa.string()),  # blake2b-16 hex of the coded bytes
        ("frames", pa.int64()),
        ("frame_time", pa.float64()),  # seconds
        ("frame_time_text", pa.string()),  # as written in the file
        ("fps", pa.float64()),  # nominal, see nominal_fps
        ("fps_exact", pa.float64()),  # 1 / frame_time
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

#: the only columns that may hold nulls
NULLABLE = frozenset({"alias_of"})
_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)
#: the microseconds since 1970 a Python datetime can hold (years 1 to 9999)
_MIN_US = (datetime(1, 1, 1, tzinfo=timezone.utc) - _EPOCH) // timedelta(microseconds=1)
_MAX_US = (datetime(9999, 12, 31, 23, 59, 59, 999999, tzinfo=timezone.utc) - _EPOCH) // timedelta(microseconds=1)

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
        "alias_of": None,
        "source_path": rec.source_path,
        "source_sha256": rec.source_sha256,
        "shard": rec.shard,
        "offset": rec.offset,
        "length": enc.size,
        "checksum": rec.checksum,
        "frames": clip.num_frames,
        "frame_time": clip.frame_time,
        "frame_time_text": clip.frame_time_text,
        "fps": nominal_fps(clip.frame_time, clip.frame_time_text),
        "fps_exact": clip.fps,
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


def alias_row(stored: dict, clip_id: str, source_path: str, packed_at: datetime) -> dict:
    """The index row of ``clip_id``, a file with the same bytes as the ``stored`` clip's row:
    its own id and path, the stored clip's bytes and metadata."""
    return {**stored, "clip_id": clip_id, "alias_of": stored["clip_id"], "source_path": source_path, "packed_at": packed_at}


#: NTSC rates (exact value -> the name everyone uses)
_NTSC = {24000 / 1001: 23.976, 30000 / 1001: 29.97, 48000 / 1001: 47.952, 60000 / 1001: 59.94,
         120000 / 1001: 119.88, 240000 / 1001: 239.76}
#: a nominal rate is never further than this (relative) from 1 / frame_time
_NOMINAL_TOLERANCE = 0.005


@lru_cache(maxsize=4096)
def nominal_fps(frame_time: float, frame_time_text: str = "") -> float:
    """The frame rate a file's ``Frame Time`` stands for: the nearest whole rate, else the
    NTSC rate (23.976, 29.97, 59.94, 119.88, ...), that the written value can mean given its
    decimals (``0.00833333`` is 120, ``0.008342`` is 119.88, ``0.041667`` is 24) and that lies
    within 0.5 % of ``1 / frame_time``; otherwise ``1 / frame_time`` to 3 decimals."""
    if not (frame_time > 0 and math.isfinite(frame_time)):
        return math.nan
    exact = 1.0 / frame_time
    if not math.isfinite(exact):  # a denormal frame time
        return exact
    try:  # half a unit of the last written digit
        exponent = Decimal(frame_time_text.strip()).as_tuple().exponent
        half = 0.5 * 10.0 ** exponent if isinstance(exponent, int) else frame_time * 1e-4
    except (InvalidOperation, OverflowError):
        half = frame_time * 1e-4  # no text to go by: a tight tolerance
    slow, fast = frame_time + half, frame_time - half
    lo = max(1.0 / slow, exact * (1 - _NOMINAL_TOLERANCE)) * (1 - 1e-12)
    hi = min(1.0 / fast if fast > 0 else math.inf, exact * (1 + _NOMINAL_TOLERANCE)) * (1 + 1e-12)
    whole = float(round(exact))
    if whole >= 1 and lo <= whole <= hi:
        return whole
    for value, name in _NTSC.items():
        if lo <= value <= hi:
            return name
    return round(exact, 3)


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
    with writing(path):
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
    (archives written before checksums were recorded have none), and conformed to ``schema``:
    columns added since filled in, unknown columns, other types or nulls refused."""
    fd, _ = open_regular(path, "index table")
    try:
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read()
    except OSError as exc:
        raise CorruptArchiveError(f"{path}: unreadable index table: {exc}") from None
    finally:
        os.close(fd)
    if checksum is not None and file_checksum(data) != checksum:
        raise CorruptArchiveError(f"{path}: index table is damaged (checksum mismatch)")
    try:
        # ParquetFile.read without threads starts no Arrow worker thread (pq.read_table starts
        # two, even with use_threads=False): a worker still alive when a short command exits
        # aborted 1 run in ~60 with "terminate called without an active exception" (rc 134)
        table = pq.ParquetFile(pa.BufferReader(data)).read(use_threads=False)
        table.validate(full=True)  # e.g. invalid UTF-8 in a string column, found now, not later
    except Exception as exc:  # noqa: BLE001 - whatever pyarrow raises on damaged bytes
        raise CorruptArchiveError(f"{path}: unreadable index table: {type(exc).__name__}: {exc}") from None
    return _conform(table, schema, path)


def _conform(table: pa.Table, schema: pa.Schema, path: Path) -> pa.Table:
    if schema.equals(CLIP_SCHEMA):
        table = _upgrade_clip_table(table)
    names = table.column_names
    missing = [n for n in schema.names if n not in names]
    if missing:
        raise CorruptArchiveError(f"{path}: index table lacks columns {missing}")
    unknown = sorted(set(names) - set(schema.names))
    if unknown or len(set(names)) != len(names):
        raise CorruptArchiveError(
            f"{path}: index table has unknown or repeated columns {unknown or names} (written by a newer mocap-archive?)"
        )
    try:
        table = table.select(schema.names).cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError, ValueError) as exc:
        raise CorruptArchiveError(f"{path}: index table columns of the wrong type: {exc}") from None
    nulls = [n for n in schema.names if n not in NULLABLE and table.column(n).null_count]
    if nulls:
        raise CorruptArchiveError(f"{path}: index table has missing values in columns {nulls}")
    for f in schema:
        if pa.types.is_timestamp(f.type) and table.num_rows:
            span = pc.min_max(table.column(f.name).cast(pa.int64())).as_py()
            if span["min"] < _MIN_US or span["max"] > _MAX_US:  # would not convert to a datetime
                raise CorruptArchiveError(f"{path}: index table has dates out of range in {f.name}")
    return table


def _upgrade_clip_table(table: pa.Table) -> pa.Table:
    """An index written before ``fps_exact`` / ``alias_of``: ``fps`` held the exact rate."""
    names = table.column_names
    if "fps_exact" not in names and {"fps", "frame_time", "frame_time_text"} <= set(names):
        try:
            nominal = [
                nominal_fps(float(t), str(text)) if t is not None and text is not None else None
                for t, text in zip(table.column("frame_time").to_pylist(), table.column("frame_time_text").to_pylist())
            ]
        except (TypeError, ValueError):
            return table  # columns of the wrong type: _conform says so
        exact = table.column("fps")
        table = table.set_column(names.index("fps"), "fps", pa.array(nominal, pa.float64())).append_column("fps_exact", exact)
    if "alias_of" not in table.column_names:
        table = table.append_column("alias_of", pa.nulls(table.num_rows, pa.string()))
    return table
