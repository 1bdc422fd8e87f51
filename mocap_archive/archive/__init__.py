"""Archives of coded clips: a manifest, append-only data shards and a Parquet index.

``pack(sources, out_dir)`` builds one, ``append(archive, sources)`` adds to it, and
``Archive.open(path)`` queries the index and decodes clips by id. See
:mod:`mocap_archive.archive.layout` for the files and the crash-safety rules.
"""

from mocap_archive.archive.index import CLIP_SCHEMA, SKELETON_SCHEMA
from mocap_archive.archive.layout import ARCHIVE_FORMAT_VERSION, ArchiveNotFoundError, Manifest
from mocap_archive.archive.pack import (
    DuplicateFile,
    FailedFile,
    PackedClip,
    PackProgress,
    PackReport,
    append,
    pack,
)
from mocap_archive.archive.query import QuerySyntaxError
from mocap_archive.archive.reader import Archive, VerifyReport
from mocap_archive.archive.shards import DEFAULT_SHARD_BYTES

__all__ = [
    "Archive",
    "VerifyReport",
    "pack",
    "append",
    "PackReport",
    "PackedClip",
    "DuplicateFile",
    "FailedFile",
    "PackProgress",
    "Manifest",
    "ArchiveNotFoundError",
    "QuerySyntaxError",
    "CLIP_SCHEMA",
    "SKELETON_SCHEMA",
    "ARCHIVE_FORMAT_VERSION",
    "DEFAULT_SHARD_BYTES",
]
