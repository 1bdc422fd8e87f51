"""On-disk layout of an archive and its manifest, the one file that defines the committed state.

An archive is a directory::

    manifest.json       the committed state (replaced atomically, never edited in place)
    shards/shard-<generation>-<part>-<token>.bin
                        coded clips back to back, each a self-checking MCAC container;
                        never rewritten once committed
    index/clips-<generation>-0000-<token>.parquet
                        one row per clip (see :mod:`mocap_archive.archive.index`)
    index/skeletons-<generation>-0000-<token>.parquet
                        one row per distinct skeleton
    .lock               held (flock) by the one writer at a time

Readers only ever follow ``manifest.json``; files it does not name are leftovers of an
interrupted write or of an earlier state, and the next successful commit deletes them.
A write creates new files under fresh names, fsyncs them and their directories, then renames a
new manifest over the old one: whatever point a crash hits, the archive opens in its last
committed state.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from mocap_archive.errors import CorruptArchiveError, FormatVersionError, MocapArchiveError

__all__ = [
    "ARCHIVE_FORMAT",
    "ARCHIVE_FORMAT_VERSION",
    "MANIFEST_NAME",
    "SHARD_DIR",
    "INDEX_DIR",
    "ArchiveNotFoundError",
    "ShardEntry",
    "Manifest",
    "read_manifest",
    "table_checksum",
    "commit_manifest",
    "new_file_name",
    "fsync_dir",
    "collect_garbage",
    "is_layout_entry",
    "writer_lock",
]

ARCHIVE_FORMAT = "mocap-archive"
#: archive layout versions: never renumbered, only appended
ARCHIVE_FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
SHARD_DIR = "shards"
INDEX_DIR = "index"
LOCK_NAME = ".lock"
_TMP_PREFIX = ".manifest-"


class ArchiveNotFoundError(MocapArchiveError, FileNotFoundError):
    """No archive (no ``manifest.json``) at that path."""


@dataclass(frozen=True)
class ShardEntry:
    """A committed shard: its path relative to the archive, size and clip count."""

    file: str
    bytes: int
    clips: int


@dataclass(frozen=True)
class Manifest:
    """The committed state of an archive (``manifest.json``).

    Attributes:
        generation: increases by one with every commit; new files carry it in their names.
        codec: the archive's default :class:`CodecSettings` as a dict (clips record their own).
        counts: clips, frames, skeletons, shards, coded_bytes, bvh_bytes of this state.
        shards: every shard file of this state.
        index, skeletons: the clip and skeleton Parquet tables of this state.
    """

    generation: int
    codec: dict[str, Any]
    counts: dict[str, int]
    shards: tuple[ShardEntry, ...]
    index: str
    skeletons: str
    created_at: str
    updated_at: str
    library_version: str = ""
    format: str = ARCHIVE_FORMAT
    format_version: int = ARCHIVE_FORMAT_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        d = asdict(self)
        d["shards"] = [asdict(s) for s in self.shards]
        return json.dumps(d, indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str, where: Path) -> "Manifest":
        try:
            d = json.loads(text)
            if d.get("format") != ARCHIVE_FORMAT:
                raise CorruptArchiveError(f"{where}: not a {ARCHIVE_FORMAT} manifest")
            if int(d["format_version"]) > ARCHIVE_FORMAT_VERSION:
                raise FormatVersionError(
                    f"{where}: archive format version {d['format_version']} is newer than this "
                    f"reader ({ARCHIVE_FORMAT_VERSION}); upgrade mocap-archive"
                )
            d["shards"] = tuple(ShardEntry(**s) for s in d["shards"])
            return cls(**d)
        except (ValueError, KeyError, TypeError, AttributeError) as exc:  # AttributeError: not an object
            raise CorruptArchiveError(f"{where}: unreadable manifest: {exc}") from None


def now_utc() -> datetime:
    return datetime.now(timezone.utc)


def table_checksum(manifest: Manifest, name: str) -> str | None:
    """The checksum the manifest records for index file ``name`` (None in older archives)."""
    checksums = manifest.extra.get("checksums") if isinstance(manifest.extra, dict) else None
    value = checksums.get(name) if isinstance(checksums, dict) else None
    return value if isinstance(value, str) else None


def read_manifest(root: Path) -> Manifest:
    path = root / MANIFEST_NAME
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ArchiveNotFoundError(f"no archive at {root} (no {MANIFEST_NAME})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:  # a damaged byte; not a ValueError to leak to callers
        raise CorruptArchiveError(f"{path}: unreadable manifest: {exc}") from None
    return Manifest.from_json(text, path)


def new_file_name(folder: str, stem: str, generation: int, suffix: str, *, part: int = 0) -> str:
    """A relative path no earlier or interrupted write can have used (random token); names
    sort by generation, then part."""
    return f"{folder}/{stem}-{generation:06d}-{part:04d}-{secrets.token_hex(4)}{suffix}"


def fsync_dir(path: Path) -> None:
    """Make renames and new entries in ``path`` durable (a no-op where directories cannot be opened)."""
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_manifest(root: Path, manifest: Manifest) -> None:
    """Switch the archive to ``manifest``: write a temp file, fsync, rename over, fsync the dir.

    The caller has already fsynced every file the manifest names.
    """
    tmp = root / f"{_TMP_PREFIX}{manifest.generation:06d}-{secrets.token_hex(4)}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(manifest.to_json())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, root / MANIFEST_NAME)
    fsync_dir(root)


@contextmanager
def writer_lock(root: Path) -> Iterator[None]:
    """Hold the archive's writer lock, so two appends cannot both commit over one state.

    An ``flock`` dies with its process, so a crashed writer never leaves a stale lock.
    """
    import fcntl

    with open(root / LOCK_NAME, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise MocapArchiveError(f"{root}: another process is writing this archive") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def is_layout_entry(name: str) -> bool:
    """Names an archive directory may hold (used to tell an archive, or its crash leftovers,
    from an unrelated folder that must not be written into)."""
    return name in (MANIFEST_NAME, SHARD_DIR, INDEX_DIR, LOCK_NAME) or name.startswith(_TMP_PREFIX)


def collect_garbage(root: Path, manifest: Manifest) -> list[str]:
    """Delete shard, index and temp-manifest files the committed ``manifest`` does not name.

    Call only while holding the writer lock, right after a commit. Returns what was removed.
    """
    keep = {s.file for s in manifest.shards} | {manifest.index, manifest.skeletons}
    removed = []
    for folder in (SHARD_DIR, INDEX_DIR):
        for p in sorted((root / folder).glob("*")):
            rel = f"{folder}/{p.name}"
            if p.is_file() and rel not in keep:
                p.unlink()
                removed.append(rel)
    for p in root.glob(f"{_TMP_PREFIX}*"):
        p.unlink()
        removed.append(p.name)
    return removed
