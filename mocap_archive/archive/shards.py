"""Data shards: coded clips appended back to back, read back by (offset, length).

A shard has no header of its own: each clip is a self-checking MCAC container, and the index
holds a second checksum of the exact byte range, checked before anything is decoded.
Shards are written once, fsynced, and never modified; appends open new shard files.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from mocap_archive.archive.layout import SHARD_DIR, ShardEntry, fsync_dir, new_file_name
from mocap_archive.errors import CorruptClipError

__all__ = ["DEFAULT_SHARD_BYTES", "checksum", "ShardWriter", "read_range"]

DEFAULT_SHARD_BYTES = 256 << 20


def checksum(data: bytes) -> str:
    """blake2b-16 hex of a clip's coded bytes, as the index stores it."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


class ShardWriter:
    """Appends coded clips to new shard files, starting another when one would pass
    ``shard_bytes`` (a clip larger than that gets a shard of its own). ``stem`` starts the
    file names (distributed packing gives each worker its own, e.g. ``"shard-w03"``).

    Use as a context manager; :meth:`close` fsyncs the last shard and the shard folder, after
    which :attr:`entries` lists every shard written, ready for a manifest.
    """

    def __init__(
        self, root: Path, generation: int, *, shard_bytes: int = DEFAULT_SHARD_BYTES, stem: str = "shard"
    ) -> None:
        if shard_bytes < 1:
            raise ValueError(f"shard_bytes must be positive, got {shard_bytes}")
        self.root = root
        self.generation = generation
        self.shard_bytes = shard_bytes
        self.stem = stem
        self.entries: list[ShardEntry] = []
        self._file = None
        self._name = ""
        self._size = 0
        self._clips = 0
        (root / SHARD_DIR).mkdir(exist_ok=True)

    def write(self, data: bytes) -> tuple[str, int]:
        """Append one clip's bytes; returns (shard file, offset)."""
        if self._file is None or (self._size and self._size + len(data) > self.shard_bytes):
            self._finish()
            self._name = new_file_name(SHARD_DIR, self.stem, self.generation, ".bin", part=len(self.entries))
            self._file = open(self.root / self._name, "xb")
            self._size = self._clips = 0
        offset = self._size
        self._file.write(data)
        self._size += len(data)
        self._clips += 1
        return self._name, offset

    def _finish(self) -> None:
        if self._file is None:
            return
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._file = None
        self.entries.append(ShardEntry(self._name, self._size, self._clips))

    def close(self) -> None:
        self._finish()
        fsync_dir(self.root / SHARD_DIR)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is None:
            self.close()
        elif self._file is not None:
            self._file.close()  # an aborted write: the uncommitted file is garbage
            self._file = None


def read_range(path: Path, offset: int, length: int, expected: str) -> bytes:
    """Read ``length`` bytes at ``offset`` (seek + read, never the whole shard) and check them
    against the index checksum; raises :class:`CorruptClipError` on any mismatch."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read(length)
    except OSError as exc:
        raise CorruptClipError(f"cannot read {path.name}: {exc}") from None
    if len(data) != length:
        raise CorruptClipError(f"{path.name} is truncated: {len(data)} of {length} bytes at offset {offset}")
    if checksum(data) != expected:
        raise CorruptClipError(f"checksum mismatch in {path.name} at offset {offset}")
    return data
