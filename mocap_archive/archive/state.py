"""An archive's committed state as a whole: read it, check that its parts agree, start and abort writes.

Readers decode a clip from its index row alone, so a reader only needs each row it uses to be
sound. A writer needs more: its garbage collection deletes every file the committed state does
not reference, so if the manifest and the index disagree (one character of a shard name changed
in ``manifest.json``) an ordinary append would delete a shard the index still uses. So every
writer, right after taking the lock, runs :func:`begin_write`: the state must pass
:func:`state_problems` (the very checks ``verify`` reports), then what no committed file
references (leftovers of killed writes) is deleted, so orphans never accumulate. A write that
fails runs :func:`abort_write`, which removes what it made.
"""

from __future__ import annotations

import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from mocap_archive.archive.index import CLIP_SCHEMA, SKELETON_SCHEMA, read_table
from mocap_archive.archive.layout import (
    COUNT_KEYS,
    INDEX_DIR,
    LOCK_NAME,
    MANIFEST_NAME,
    SHARD_DIR,
    Manifest,
    ShardEntry,
    check_folders,
    collect_garbage,
    read_manifest,
    resolve_inside,
    table_checksum,
)
from mocap_archive.errors import CorruptArchiveError, InconsistentArchiveError, MocapArchiveError

__all__ = ["State", "read_state", "read_tables", "state_counts", "state_problems", "begin_write", "abort_write"]


@dataclass(frozen=True)
class State:
    """A manifest and the two tables it names (``manifest`` None: no archive there yet)."""

    manifest: Manifest | None
    index: pa.Table
    skeletons: pa.Table

    @classmethod
    def empty(cls) -> "State":
        return cls(None, CLIP_SCHEMA.empty_table(), SKELETON_SCHEMA.empty_table())

    def referenced(self) -> set[str]:
        """Every file this state names: its manifest's shards and tables, every row's shard."""
        if self.manifest is None:
            return set()
        m = self.manifest
        rows = self.index.column("shard").unique().to_pylist()
        return {s.file for s in m.shards} | {m.index, m.skeletons} | set(rows)


def read_state(root: Path) -> State:
    """The committed state: the manifest, then the tables it names."""
    return read_tables(root, read_manifest(root))


def read_tables(root: Path, m: Manifest) -> State:
    """``m`` with the two tables it names (inside ``index/``, checked against its checksums)."""
    index = read_table(resolve_inside(root, m.index, INDEX_DIR, "index"), CLIP_SCHEMA, table_checksum(m, m.index))
    skeletons = read_table(
        resolve_inside(root, m.skeletons, INDEX_DIR, "skeletons"), SKELETON_SCHEMA, table_checksum(m, m.skeletons)
    )
    return State(m, index, skeletons)


def _stored(index: pa.Table) -> pa.Table:
    return index.filter(pc.is_null(index.column("alias_of")))


def _total(table: pa.Table, column: str) -> int:
    return int(pc.sum(table.column(column)).as_py() or 0)


def state_counts(index: pa.Table, skeletons: pa.Table, shards: tuple[ShardEntry, ...]) -> dict[str, int]:
    """The manifest's ``counts`` of a state (see :data:`layout.COUNT_KEYS`)."""
    stored = _stored(index)
    return {
        "clips": index.num_rows,
        "frames": _total(stored, "frames"),
        "skeletons": skeletons.num_rows,
        "shards": len(shards),
        "coded_bytes": _total(stored, "coded_bytes"),
        "bvh_bytes": _total(stored, "bvh_bytes"),
    }


def state_problems(root: Path, state: State) -> list[str]:
    """Where the manifest, the index and the files disagree (empty when they agree): shard
    files missing or of another size, rows naming shards the manifest does not list, byte
    ranges outside their shard, per-shard clip counts and sizes, the manifest's counts, ids,
    skeletons and aliases. ``verify`` reports these; writers refuse to start on any."""
    m = state.manifest
    assert m is not None
    problems: list[str] = []
    entries = {s.file: s for s in m.shards}
    for s in m.shards:
        try:
            path = resolve_inside(root, s.file, SHARD_DIR, "shard")
        except CorruptArchiveError as exc:
            problems.append(str(exc))
            continue
        size = path.stat().st_size if path.is_file() else None
        if size != s.bytes:
            problems.append(f"{s.file}: {'missing' if size is None else f'{size} bytes'}, manifest says {s.bytes}")
    cols = {c: state.index.column(c).to_pylist() for c in ("clip_id", "alias_of", "shard", "offset", "length", "checksum")}
    rows = [dict(zip(cols, values)) for values in zip(*cols.values())]
    unlisted = Counter(r["shard"] for r in rows if r["shard"] not in entries)
    for shard, n in sorted(unlisted.items()):
        problems.append(f"{n} clips name shard {shard!r:.120}, which the manifest does not list")
    outside = [r["clip_id"] for r in rows if r["shard"] in entries and not _in_range(r, entries[r["shard"]])]
    if outside:
        problems.append(f"{len(outside)} clips have byte ranges outside their shard (first: {outside[0]!r})")
    clips, used = Counter(), Counter()
    for r in rows:
        if r["alias_of"] is None:
            clips[r["shard"]] += 1
            used[r["shard"]] += r["length"]
    for s in m.shards:
        if (clips[s.file], used[s.file]) != (s.clips, s.bytes):
            problems.append(
                f"{s.file}: the index puts {clips[s.file]} clips ({used[s.file]} bytes) in it, "
                f"the manifest says {s.clips} clips ({s.bytes} bytes)"
            )
    repeated = [cid for cid, n in Counter(cols["clip_id"]).items() if n > 1]
    if repeated:
        problems.append(f"{len(repeated)} clip ids appear more than once (first: {repeated[0]!r})")
    stored = {r["clip_id"]: r for r in rows if r["alias_of"] is None}
    keys = ("shard", "offset", "length", "checksum")
    bad_aliases = [
        r["clip_id"] for r in rows
        if r["alias_of"] is not None
        and (r["alias_of"] not in stored or any(r[k] != stored[r["alias_of"]][k] for k in keys))
    ]
    if bad_aliases:
        problems.append(f"{len(bad_aliases)} aliases do not point at the bytes of a stored clip (first: {bad_aliases[0]!r})")
    known = set(state.skeletons.column("skeleton_id").to_pylist())
    orphans = set(state.index.column("skeleton_id").to_pylist()) - known
    if orphans:
        problems.append(f"{len(orphans)} skeletons named by clips are not in the skeleton table")
    expected = state_counts(state.index, state.skeletons, m.shards)
    for key in COUNT_KEYS:
        if m.counts[key] != expected[key]:
            problems.append(f"manifest counts.{key} is {m.counts[key]}, the index gives {expected[key]}")
    return problems


def _in_range(row: dict, entry: ShardEntry) -> bool:
    return 0 <= row["offset"] and 0 < row["length"] and row["offset"] + row["length"] <= entry.bytes


def begin_write(root: Path, *, archive_required: bool) -> State:
    """Start a write on ``root`` (the caller holds the writer lock): check the folders and the
    committed state, refusing (:class:`InconsistentArchiveError`) one whose parts disagree,
    then delete what that state does not reference. Returns the state (empty for a new archive
    unless ``archive_required``, when a missing archive raises ``ArchiveNotFoundError``)."""
    check_folders(root)
    if archive_required or (root / MANIFEST_NAME).exists() or (root / MANIFEST_NAME).is_symlink():
        try:
            state = read_state(root)
        except CorruptArchiveError as exc:
            raise CorruptArchiveError(f"refusing to write a damaged archive: {exc}") from None
        problems = state_problems(root, state)
        if problems:
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            raise InconsistentArchiveError(
                f"{root}: refusing to write: its manifest and index disagree: {problems[0]}{more}; "
                "`mocap-archive verify` lists the problems"
            )
    else:
        state = State.empty()
    collect_garbage(root, state.referenced())
    return state


def abort_write(root: Path, committed: State, generation: int, *, created: bool) -> bool:
    """After a write of ``generation`` failed: delete what it made (whatever ``committed``, the
    state it started from, does not reference) and, if it ``created`` the folder for a new
    archive, the folder. Returns False when its commit had already landed (the manifest on disk
    is its own): then nothing is deleted."""
    try:
        on_disk = read_manifest(root)
    except MocapArchiveError:
        on_disk = None
    if on_disk is not None and on_disk.generation == generation:
        return False
    try:
        collect_garbage(root, committed.referenced())
        if created and committed.manifest is None and on_disk is None:
            for folder in (SHARD_DIR, INDEX_DIR):
                if (root / folder).is_dir() and not any((root / folder).iterdir()):
                    (root / folder).rmdir()
            (root / LOCK_NAME).unlink(missing_ok=True)
            if not any(root.iterdir()):
                shutil.rmtree(root)
    except OSError:
        pass  # best effort: what is left is unreferenced, and the next writer deletes it
    return True
