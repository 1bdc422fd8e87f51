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
interrupted write or of an earlier state, and the next writer deletes them (only files with the
names writers generate, and never one an index row names).
A write creates new files under fresh names, fsyncs them and their directories, then renames a
new manifest over the old one: whatever point a crash hits, the archive opens in its last
committed state.

Every path read from a manifest or an index row is untrusted: it must name a file directly in
the archive's own ``shards/`` or ``index/`` folder (no ``..``, no absolute path, no symlink that
resolves elsewhere), and the manifest itself is checked key by key and type by type.
"""

from __future__ import annotations

import errno
import json
import os
import re
import secrets
import stat
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from dataclasses import fields as dataclass_fields
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mocap_archive.errors import ArchiveWriteError, CorruptArchiveError, FormatVersionError, MocapArchiveError, SettingsError

if TYPE_CHECKING:
    from mocap_archive.codec.settings import CodecSettings

__all__ = [
    "codec_settings",
    "ARCHIVE_FORMAT",
    "ARCHIVE_FORMAT_VERSION",
    "MANIFEST_NAME",
    "SHARD_DIR",
    "INDEX_DIR",
    "COUNT_KEYS",
    "ArchiveNotFoundError",
    "ShardEntry",
    "Manifest",
    "read_manifest",
    "table_checksum",
    "commit_manifest",
    "new_file_name",
    "check_relative",
    "resolve_inside",
    "check_folders",
    "ensure_folder",
    "open_regular",
    "writing",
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
#: a manifest is a few hundred bytes per shard; anything near this is not one
_MAX_MANIFEST_BYTES = 256 << 20
_MAX_INT = 2**63 - 1  # what the index's int64 columns can hold
#: the ``counts`` of a manifest (clips counts every index row, aliases included; the others
#: count stored clips only: an alias adds an id, not data)
COUNT_KEYS = ("clips", "frames", "skeletons", "shards", "coded_bytes", "bvh_bytes")
#: a file an archive may name: directly in its folder, a plain name of a few safe characters
_SUFFIX = {SHARD_DIR: ".bin", INDEX_DIR: ".parquet"}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,199}")
#: the names :func:`new_file_name` makes: the only files garbage collection ever deletes
_GENERATED = re.compile(r"[a-z]+(?:-w\d{2,}-\d{5,})?-\d{6,}-\d{4,}-[0-9a-f]{8}")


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
        counts: :data:`COUNT_KEYS` of this state.
        shards: every shard file of this state.
        index, skeletons: the clip and skeleton Parquet tables of this state.
        extra: ``{"checksums": {index: blake2b, skeletons: blake2b}}`` (``{}`` in archives
            written before checksums were recorded).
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
        """Parse and check a manifest: every key present, none unknown, each of its type."""
        try:
            d = json.loads(text)
        except ValueError as exc:  # RecursionError is a RuntimeError: nesting no manifest has
            raise CorruptArchiveError(f"{where}: unreadable manifest: {exc}") from None
        except RecursionError:
            raise CorruptArchiveError(f"{where}: unreadable manifest: nested too deeply") from None
        _check_manifest(d, where)
        return cls(**{**d, "shards": tuple(ShardEntry(**s) for s in d["shards"])})


_FIELDS: dict[str, type] = {
    "generation": int, "codec": dict, "counts": dict, "shards": list, "index": str, "skeletons": str,
    "created_at": str, "updated_at": str, "library_version": str, "format": str, "format_version": int,
    "extra": dict,
}
_SHARD_FIELDS: dict[str, type] = {"file": str, "bytes": int, "clips": int}
_HEX32 = re.compile(r"[0-9a-f]{32}")


def codec_settings(manifest: Manifest) -> CodecSettings:
    """The archive's own codec settings, from its manifest (checked: an append must not code
    with settings the archive never had)."""
    from mocap_archive.codec.settings import CodecSettings  # the codec loads on first use

    unknown = sorted(set(manifest.codec) - {f.name for f in dataclass_fields(CodecSettings)})
    if unknown:
        raise CorruptArchiveError(f"manifest codec has unknown settings {unknown} (written by a newer mocap-archive?)")
    try:
        return CodecSettings.from_dict(manifest.codec)
    except (SettingsError, TypeError) as exc:
        raise CorruptArchiveError(f"manifest codec settings are invalid: {exc}") from None


def _check_keys(d: object, fields: Iterable[str], what: str, where: Path, *, optional: Iterable[str] = ()) -> None:
    if not isinstance(d, dict):
        raise CorruptArchiveError(f"{where}: {what} is not a JSON object")
    fields, optional = set(fields), set(optional)
    unknown, missing = sorted(set(d) - fields - optional), sorted(fields - set(d))
    if unknown or missing:
        parts = ([f"unknown keys {unknown}"] if unknown else []) + ([f"missing keys {missing}"] if missing else [])
        raise CorruptArchiveError(f"{where}: {what} has {' and '.join(parts)}")


def _check_type(value: object, kind: type, what: str, where: Path) -> None:
    if kind is int:
        ok = type(value) is int and 0 <= value <= _MAX_INT  # bool is not a count
    else:
        ok = isinstance(value, kind)
    if not ok:
        want = "a whole number from 0 to 2^63-1" if kind is int else f"a JSON {kind.__name__}"
        raise CorruptArchiveError(f"{where}: {what} must be {want}, got {value!r:.80}")


def _check_manifest(d: object, where: Path) -> None:
    """Refuse anything but a manifest as this library writes it (format version 1)."""
    if not isinstance(d, dict) or d.get("format") != ARCHIVE_FORMAT:
        raise CorruptArchiveError(f"{where}: not a {ARCHIVE_FORMAT} manifest")
    version = d.get("format_version")
    if type(version) is int and version > ARCHIVE_FORMAT_VERSION:
        raise FormatVersionError(
            f"{where}: archive format version {version} is newer than this reader "
            f"({ARCHIVE_FORMAT_VERSION}); upgrade mocap-archive"
        )
    _check_keys(d, _FIELDS, "the manifest", where)
    for key, kind in _FIELDS.items():
        _check_type(d[key], kind, key, where)
    if d["format_version"] != ARCHIVE_FORMAT_VERSION:
        raise CorruptArchiveError(f"{where}: unknown archive format version {d['format_version']}")
    for key, value in d["codec"].items():
        if not isinstance(value, (str, int, float, bool)):
            raise CorruptArchiveError(f"{where}: codec setting {key!r} must be a number, string or boolean")
    _check_keys(d["counts"], COUNT_KEYS, "counts", where)
    for key in COUNT_KEYS:
        _check_type(d["counts"][key], int, f"counts.{key}", where)
    files = []
    for i, s in enumerate(d["shards"]):
        _check_keys(s, _SHARD_FIELDS, f"shards[{i}]", where)
        for key, kind in _SHARD_FIELDS.items():
            _check_type(s[key], kind, f"shards[{i}].{key}", where)
        files.append(check_relative(s["file"], SHARD_DIR, f"shards[{i}].file", where))
    if len(set(files)) != len(files):
        raise CorruptArchiveError(f"{where}: a shard file is listed twice")
    if d["counts"]["shards"] != len(files):
        raise CorruptArchiveError(f"{where}: counts.shards is {d['counts']['shards']}, the manifest lists {len(files)}")
    tables = [check_relative(d[key], INDEX_DIR, key, where) for key in ("index", "skeletons")]
    if tables[0] == tables[1]:
        raise CorruptArchiveError(f"{where}: index and skeletons name the same file")
    for key in ("created_at", "updated_at"):
        try:
            datetime.fromisoformat(d[key])
        except ValueError:
            raise CorruptArchiveError(f"{where}: {key} is not a date: {d[key]!r:.80}") from None
    _check_keys(d["extra"], (), "extra", where, optional=("checksums",))
    if "checksums" in d["extra"]:  # both tables' checksums, under their exact names
        sums = d["extra"]["checksums"]
        _check_keys(sums, tables, "extra.checksums", where)
        for name in tables:
            if not isinstance(sums[name], str) or not _HEX32.fullmatch(sums[name]):
                raise CorruptArchiveError(f"{where}: extra.checksums[{name!r}] is not a blake2b-16 hex digest")


def check_relative(rel: object, folder: str, what: str, where: Path | str) -> str:
    """``rel`` if it names a file directly in the archive's ``folder`` (``shards/x.bin``,
    ``index/x.parquet``): no ``..``, no absolute path, no sub-folder, no odd characters."""
    ok = isinstance(rel, str) and rel.startswith(f"{folder}/") and rel.endswith(_SUFFIX[folder])
    if not (ok and _NAME.fullmatch(rel[len(folder) + 1 :])):
        raise CorruptArchiveError(f"{where}: {what} {rel!r:.120} is not a file of the archive's {folder}/ folder")
    return rel


def resolve_inside(root: Path, rel: str, folder: str, what: str) -> Path:
    """The real path of archive file ``rel`` (checked by :func:`check_relative`), refusing a
    symlinked file or folder that leads out of ``root/folder``."""
    check_relative(rel, folder, what, root)
    path = (root / rel).resolve()
    if path.parent != root.resolve() / folder:
        raise CorruptArchiveError(f"{root}: {what} {rel} resolves to {path}, outside the archive's {folder}/ folder")
    return path


def open_regular(path: Path, what: str) -> tuple[int, int]:
    """Open ``path`` read-only: (fd, size); refuses what is not a regular file (a device,
    a FIFO), whose "size" says nothing about how much a read returns. Callers pass real paths
    (:func:`resolve_inside`), so a symlink found there was swapped in since: not followed."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOFOLLOW", 0))
    except OSError as exc:
        raise CorruptArchiveError(f"cannot read {what} {path}: {exc.strerror}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise CorruptArchiveError(f"{what} {path} is not a regular file")
    return fd, st.st_size


def check_folders(root: Path) -> None:
    """Before writing: ``shards/`` and ``index/`` are real folders of ``root`` (created when
    missing), not symlinks, so nothing is written or deleted elsewhere."""
    for folder in (SHARD_DIR, INDEX_DIR):
        ensure_folder(root, folder)


def ensure_folder(root: Path, folder: str) -> Path:
    """``root/folder``, created if missing; refused if it is a symlink or not a folder."""
    path = root / folder
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise CorruptArchiveError(f"{path} is a symlink or not a folder; refusing to write this archive")
    with writing(path):
        path.mkdir(exist_ok=True)
    return path


@contextmanager
def writing(path: Path) -> Iterator[None]:
    """Turn an OSError while writing ``path`` (a full disk, an I/O error) into one clear
    :class:`ArchiveWriteError` naming the file."""
    try:
        yield
    except OSError as exc:
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            reason = reason[:1].lower() + reason[1:]
        raise ArchiveWriteError(f"{reason} while writing {path}") from None


def now_utc() -> datetime:
    return datetime.now(timezone.utc)


def table_checksum(manifest: Manifest, name: str) -> str | None:
    """The checksum the manifest records for index file ``name`` (None in older archives)."""
    return manifest.extra.get("checksums", {}).get(name)


def read_manifest(root: Path) -> Manifest:
    path = root / MANIFEST_NAME
    if not path.is_symlink() and not path.exists():
        raise ArchiveNotFoundError(f"no archive at {root} (no {MANIFEST_NAME})")
    if path.is_symlink():
        raise CorruptArchiveError(f"{path} is a symlink; an archive's manifest is a file of its own")
    fd, size = open_regular(path, "manifest")
    try:
        if size > _MAX_MANIFEST_BYTES:
            raise CorruptArchiveError(f"{path}: {size} bytes is not a manifest")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(_MAX_MANIFEST_BYTES + 1)
    finally:
        os.close(fd)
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

    The caller has already fsynced every file the manifest names. A failed write removes its
    temp file and raises :class:`ArchiveWriteError`; the rename is the commit.
    """
    tmp = root / f"{_TMP_PREFIX}{manifest.generation:06d}-{secrets.token_hex(4)}.tmp"
    try:
        with writing(tmp):
            with open(tmp, "x", encoding="utf-8") as f:
                f.write(manifest.to_json())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, root / MANIFEST_NAME)
    except BaseException:
        tmp.unlink(missing_ok=True)  # gone already once the rename happened
        raise
    with writing(root):
        fsync_dir(root)


@contextmanager
def writer_lock(root: Path) -> Iterator[None]:
    """Hold the archive's writer lock, so two appends cannot both commit over one state.

    An ``flock`` dies with its process, so a crashed writer never leaves a stale lock.
    """
    import fcntl

    path = root / LOCK_NAME
    try:  # never follow a planted symlink: opening it would create its target
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0), 0o644)
    except OSError as exc:
        raise ArchiveWriteError(f"cannot open the writer lock {path}: {exc.strerror}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise MocapArchiveError(f"{root}: another process is writing this archive") from None
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def is_layout_entry(name: str) -> bool:
    """Names an archive directory may hold (used to tell an archive, or its crash leftovers,
    from an unrelated folder that must not be written into)."""
    return name in (MANIFEST_NAME, SHARD_DIR, INDEX_DIR, LOCK_NAME) or name.startswith(_TMP_PREFIX)


def collect_garbage(root: Path, keep: set[str]) -> list[str]:
    """Delete the shard, index and temp-manifest files that nothing in ``keep`` names.

    ``keep`` is every file the committed state references: its manifest's shards and tables
    and every index row's shard. Only names writers generate are candidates, so a file put
    there by hand is never touched. Call only while holding the writer lock, after
    :func:`check_folders`. Returns what was removed.
    """
    removed = []
    for folder in (SHARD_DIR, INDEX_DIR):
        if not (root / folder).is_dir():
            continue
        suffix = _SUFFIX[folder]
        for p in sorted((root / folder).iterdir()):
            rel = f"{folder}/{p.name}"
            generated = p.name.endswith(suffix) and _GENERATED.fullmatch(p.name[: -len(suffix)])
            if generated and rel not in keep and (p.is_symlink() or p.is_file()):
                with writing(p):
                    p.unlink()
                removed.append(rel)
    for p in root.glob(f"{_TMP_PREFIX}*.tmp"):
        if p.is_symlink() or p.is_file():
            with writing(p):
                p.unlink()
            removed.append(p.name)
    return removed
