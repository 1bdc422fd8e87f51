"""Data shards: coded clips appended back to back, read back by (offset, length).

A shard has no header of its own: each clip is a self-checking MCAC container, and the index
holds a second checksum of the exact byte range, checked before anything is decoded.
Shards are written once, fsynced, and never modified; appends open new shard files.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from mocap_archive.archive.layout import (
    SHARD_DIR,
    ShardEntry,
    ensure_folder,
    fsync_dir,
    new_file_name,
    open_regular,
    writing,
)
from mocap_archive.errors import CorruptArchiveError, CorruptClipError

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
    which :attr:`entries` lists every shard written, ready for a manifest. A failed write
    (:class:`ArchiveWriteError`, naming the file) or any exception inside the ``with`` removes
    every file this writer made.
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
        self._made: list[Path] = []
        ensure_folder(root, SHARD_DIR)

    def write(self, data: bytes) -> tuple[str, int]:
        """Append one clip's bytes; returns (shard file, offset)."""
        if self._file is None or (self._size and self._size + len(data) > self.shard_bytes):
            self._finish()
            self._name = new_file_name(SHARD_DIR, self.stem, self.generation, ".bin", part=len(self.entries))
            path = self.root / self._name
            with writing(path):
                self._file = open(path, "xb")
            self._made.append(path)
            self._size = self._clips = 0
        offset = self._size
        with writing(self.root / self._name):
            self._file.write(data)
        self._size += len(data)
        self._clips += 1
        return self._name, offset

    def _finish(self) -> None:
        if self._file is None:
            return
        f, self._file = self._file, None
        with writing(self.root / self._name):
            try:
                f.flush()
                os.fsync(f.fileno())
            finally:
                f.close()
        self.entries.append(ShardEntry(self._name, self._size, self._clips))

    def close(self) -> None:
        self._finish()
        with writing(self.root / SHARD_DIR):
            fsync_dir(self.root / SHARD_DIR)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is None:
            try:
                self.close()
            except BaseException:
                self._remove()
                raise
        else:
            self._remove()

    def _remove(self) -> None:
        """An aborted write: every file it made is garbage."""
        if self._file is not None:
            self._file.close()
            self._file = None
        for path in self._made:
            path.unlink(missing_ok=True)


def read_range(path: Path, offset: int, length: int, expected: str) -> bytes:
    """Read ``length`` bytes at ``offset`` (one pread, never the whole shard) and check them
    against the index checksum; raises :class:`CorruptClipError` on any mismatch. The range is
    checked against the file's real size first, so a wrong length never allocates more than
    the file holds."""
    if offset < 0 or length < 1:
        raise CorruptClipError(f"bad byte range in {path.name}: offset {offset}, length {length}")
    try:
        fd, size = open_regular(path, "shard")
    except CorruptArchiveError as exc:
        raise CorruptClipError(str(exc)) from None
    try:
        if offset + length > size:
            raise CorruptClipError(
                f"{path.name} is truncated: {size} bytes, the clip needs {length} bytes at offset {offset}"
            )
        try:
            data = os.pread(fd, length, offset)
        except OSError as exc:
            raise CorruptClipError(f"cannot read {path.name}: {exc}") from None
    finally:
        os.close(fd)
    if len(data) != length:
        raise CorruptClipError(f"{path.name} is truncated: {len(data)} of {length} bytes at offset {offset}")
    if checksum(data) != expected:
        raise CorruptClipError(f"checksum mismatch in {path.name} at offset {offset}")
    return data
