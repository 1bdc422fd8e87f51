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
from mocap_archive.errors import ArchiveWriteError, CorruptArchiveError, InconsistentArchiveError, MocapArchiveError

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


def _stored(index: pa.Table, columns: list[str]) -> pa.Table:
    """``columns`` of the rows that hold bytes (not aliases); selected first, since filtering
    every column of a large index costs far more."""
    return index.select([*columns, "alias_of"]).filter(pc.is_null(index.column("alias_of")))


def _total(table: pa.Table, column: str) -> int:
    return int(pc.sum(table.column(column)).as_py() or 0)


def state_counts(index: pa.Table, skeletons: pa.Table, shards: tuple[ShardEntry, ...]) -> dict[str, int]:
    """The manifest's ``counts`` of a state (see :data:`layout.COUNT_KEYS`)."""
    stored = _stored(index, ["frames", "coded_bytes", "bvh_bytes"])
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
    for s in m.shards:
        try:
            path = resolve_inside(root, s.file, SHARD_DIR, "shard")
        except CorruptArchiveError as exc:
            problems.append(str(exc))
            continue
        size = path.stat().st_size if path.is_file() else None
        if size != s.bytes:
            problems.append(f"{s.file}: {'missing' if size is None else f'{size} bytes'}, manifest says {s.bytes}")
    index = state.index
    listed = pa.array([s.file for s in m.shards], pa.string())
    at = pc.index_in(index.column("shard"), value_set=listed)  # null: a shard the manifest does not list
    unlisted = pc.value_counts(pc.filter(index.column("shard"), pc.is_null(at))).to_pylist()
    for item in sorted(unlisted, key=lambda v: v["values"]):
        problems.append(f"{item['counts']} clips name shard {item['values']!r:.120}, which the manifest does not list")
    size = pc.take(pa.array([s.bytes for s in m.shards], pa.int64()), at)
    offset, length = index.column("offset"), index.column("length")
    # offset + length <= size, written so that no sum can overflow (size - length wraps only
    # where length < 1 already makes the range bad)
    bad = pc.or_(
        pc.or_(pc.less(offset, 0), pc.less(length, 1)),
        pc.or_(pc.greater(length, size), pc.greater(offset, pc.subtract(size, length))),
    )
    outside = pc.filter(index.column("clip_id"), pc.and_(pc.is_valid(at), pc.fill_null(bad, False)))
    if len(outside):
        problems.append(f"{len(outside)} clips have byte ranges outside their shard (first: {outside[0].as_py()!r})")
    keys = ["shard", "offset", "length", "checksum"]
    stored = _stored(index, ["clip_id", *keys])
    # group_by and join without threads: Arrow's worker pool, alive when a short command
    # exits, can abort it (the other compute calls here run on the calling thread)
    per_shard = stored.group_by("shard", use_threads=False).aggregate([("clip_id", "count"), ("length", "sum")])
    per_shard = {r["shard"]: (r["clip_id_count"], r["length_sum"]) for r in per_shard.to_pylist()}
    for s in m.shards:
        clips, used = per_shard.get(s.file, (0, 0))
        if (clips, used) != (s.clips, s.bytes):
            problems.append(
                f"{s.file}: the index puts {clips} clips ({used} bytes) in it, "
                f"the manifest says {s.clips} clips ({s.bytes} bytes)"
            )
    ids = index.column("clip_id")
    if pc.count_distinct(ids).as_py() != len(ids):
        repeated = [v["values"] for v in pc.value_counts(ids).to_pylist() if v["counts"] > 1]
        problems.append(f"{len(repeated)} clip ids appear more than once (first: {repeated[0]!r})")
    aliases = index.select(["clip_id", "alias_of", *keys]).filter(pc.is_valid(index.column("alias_of")))
    if aliases.num_rows:
        target = stored.drop_columns(["alias_of"]).rename_columns(["alias_of", *(f"_{k}" for k in keys)])
        joined = aliases.join(target, "alias_of", join_type="left outer", use_threads=False)
        same = [pc.fill_null(pc.equal(joined.column(k), joined.column(f"_{k}")), False) for k in keys]
        wrong = joined.filter(pc.invert(pc.and_(pc.and_(same[0], same[1]), pc.and_(same[2], same[3]))))
        if wrong.num_rows:
            problems.append(
                f"{wrong.num_rows} aliases do not point at the bytes of a stored clip "
                f"(first: {wrong.column('clip_id')[0].as_py()!r})"
            )
    named = index.column("skeleton_id")
    orphans = pc.filter(named, pc.invert(pc.is_in(named, value_set=state.skeletons.column("skeleton_id").combine_chunks())))
    if len(orphans):
        problems.append(f"{len(pc.unique(orphans))} skeletons named by clips are not in the skeleton table")
    expected = state_counts(index, state.skeletons, m.shards)
    for key in COUNT_KEYS:
        if m.counts[key] != expected[key]:
            problems.append(f"manifest counts.{key} is {m.counts[key]}, the index gives {expected[key]}")
    return problems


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
                root.rmdir()
    except (OSError, ArchiveWriteError):
        pass  # best effort: what is left is unreferenced, and the next writer deletes it
    return True
