"""One error hierarchy for the whole library.

Callers catch :class:`MocapArchiveError` to handle any failure of ours; the subclasses tell
misuse (bad settings), bad input files, and damaged archives apart, because each needs a
different reaction (fix the call, skip the file, restore from backup).
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "MocapArchiveError",
    "BVHParseError",
    "SettingsError",
    "CorruptClipError",
    "CorruptArchiveError",
    "FormatVersionError",
    "ClipNotFoundError",
    "ArchiveExistsError",
    "InconsistentArchiveError",
    "ArchiveWriteError",
]


class MocapArchiveError(Exception):
    """Base class of every error this package raises on purpose."""


class BVHParseError(MocapArchiveError, ValueError):
    """A BVH file that cannot be read; names the file and, where known, the 1-based line."""

    def __init__(self, path: str | Path | None, line: int | None, reason: str) -> None:
        self.path = str(path) if path is not None else "<bvh>"
        self.line = line
        self.reason = reason
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {reason}")


class SettingsError(MocapArchiveError, ValueError):
    """Codec or archive settings that make no sense (negative error bound, unknown predictor, ...)."""


class CorruptClipError(MocapArchiveError):
    """Coded clip bytes failed their checksum or do not parse: never decoded into wrong motion."""


class CorruptArchiveError(MocapArchiveError):
    """An archive's manifest, index or shard is damaged or inconsistent."""


class FormatVersionError(MocapArchiveError):
    """Data written by a newer (or unknown) format version than this reader understands."""


class ClipNotFoundError(MocapArchiveError, KeyError):
    """No clip with that id in the archive."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "clip not found"


class ArchiveExistsError(MocapArchiveError, FileExistsError):
    """Refusing to overwrite an existing archive (safe default)."""


class InconsistentArchiveError(CorruptArchiveError):
    """The manifest and the index disagree (a shard missing, a count off, a row naming a file
    the manifest does not list); writers refuse such an archive rather than risk deleting data."""


class ArchiveWriteError(MocapArchiveError):
    """Writing an archive failed (no space left, an I/O error); names the file. The files of
    that write are removed, so the archive stays in its last committed state."""
