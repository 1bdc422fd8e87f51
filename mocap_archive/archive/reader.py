"""Reading an archive: open through the manifest, query the index, decode clips by id, verify.

Opening reads only ``manifest.json`` and the two Parquet tables it names; decoding one clip
reads only that clip's byte range (one pread) and checks it against the index checksum
before decoding, so a damaged clip raises :class:`CorruptClipError` and never becomes wrong
motion, while every other clip stays readable. A row is trusted no further than the manifest
backs it: its shard must be one the manifest lists (inside the archive's ``shards/``), its byte
range inside that shard's recorded and real size, and the decoded clip must have the frames and
joints the row says.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.compute as pc

from mocap_archive.archive.layout import SHARD_DIR, Manifest, read_manifest, resolve_inside
from mocap_archive.archive.query import QuerySyntaxError, filter_table
from mocap_archive.archive.shards import read_range
from mocap_archive.archive.state import State, read_tables, state_problems
from mocap_archive.bvh import read_hierarchy
from mocap_archive.clip import Clip
from mocap_archive.errors import ClipNotFoundError, CorruptArchiveError, CorruptClipError, MocapArchiveError
from mocap_archive.skeleton import Skeleton

if TYPE_CHECKING:
    from mocap_archive.archive.fidelity import SourceReport
    from mocap_archive.archive.training import WindowSampler
    from mocap_archive.codec import DecodedBatch, DecodedClip, Decoder

__all__ = ["Archive", "VerifyReport"]

_OPEN_ATTEMPTS = 5  # re-reads of the manifest when a concurrent commit replaced it mid-open


@dataclass
class VerifyReport:
    """Outcome of :meth:`Archive.verify`: ``damaged`` maps each bad clip id to the reason."""

    archive: str
    clips_checked: int
    damaged: dict[str, str] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)  # archive-level (shard sizes, files)

    @property
    def ok(self) -> bool:
        return not self.damaged and not self.problems

    def to_dict(self) -> dict:
        return {**asdict(self), "ok": self.ok}


class Archive:
    """A read-only view of an archive's committed state (as of :meth:`open`)."""

    def __init__(self, root: Path, manifest: Manifest, index: pa.Table, skeletons: pa.Table) -> None:
        self.root = root
        self.manifest = manifest
        self.index = index
        self._skeleton_table = skeletons
        self._row = {cid: i for i, cid in enumerate(index.column("clip_id").to_pylist())}
        if len(self._row) != index.num_rows:
            raise CorruptArchiveError(f"{root}: the index lists a clip id more than once")
        self._shards = {s.file: s for s in manifest.shards}
        #: each shard's real path, checked to lie in shards/ once (a resolve is a few lstat calls
        #: a path component: about a tenth of a millisecond, a third of a by-id read)
        self._shard_paths: dict[str, Path] = {}
        self._hierarchies = dict(
            zip(skeletons.column("skeleton_id").to_pylist(), skeletons.column("hierarchy_text").to_pylist())
        )
        self._skeletons: dict[str, Skeleton] = {}

    @classmethod
    def open(cls, path: str | Path) -> "Archive":
        root = Path(path)
        for attempt in range(_OPEN_ATTEMPTS):
            m = read_manifest(root)
            try:
                state = read_tables(root, m)
                break
            except CorruptArchiveError:
                # a writer may have committed a newer state and collected this one's tables
                # between our reads of the manifest and of the tables: open the newer state
                if attempt + 1 == _OPEN_ATTEMPTS or read_manifest(root).index == m.index:
                    raise
        index = state.index
        if index.num_rows != m.counts["clips"]:
            raise CorruptArchiveError(f"{root}: index has {index.num_rows} rows, manifest says {m.counts['clips']}")
        return cls(root, m, index, state.skeletons)

    # ---- index

    @property
    def index_path(self) -> Path:
        """The committed clip index (Parquet), for pandas / polars / DuckDB."""
        return self.root / self.manifest.index

    @property
    def skeletons_path(self) -> Path:
        return self.root / self.manifest.skeletons

    def __len__(self) -> int:
        return self.index.num_rows

    def __contains__(self, clip_id: object) -> bool:
        return clip_id in self._row

    @property
    def clip_ids(self) -> list[str]:
        return self.index.column("clip_id").to_pylist()

    def query(self, where: str | None = None, columns: Sequence[str] | None = None) -> pa.Table:
        """Index rows matching ``where`` (see :mod:`mocap_archive.archive.query`), optionally
        only ``columns``; e.g. ``query("frames > 1000 and fps == 120", ["clip_id", "frames"])``."""
        table = filter_table(self.index, where)
        if columns is not None:
            unknown = [c for c in columns if c not in table.column_names]
            if unknown:
                raise QuerySyntaxError(f"unknown columns {unknown}; columns: {', '.join(table.column_names)}")
            table = table.select(list(columns))
        return table

    def row(self, clip_id: str) -> dict[str, Any]:
        """The index row of one clip."""
        try:
            return self.index.slice(self._row[clip_id], 1).to_pylist()[0]
        except KeyError:
            raise ClipNotFoundError(f"no clip {clip_id!r} in {self.root}") from None

    def info(self, clip_id: str | None = None) -> dict[str, Any]:
        """JSON-ready summary of the archive, or of one clip (its index row plus joint names)."""
        if clip_id is not None:
            row = self.row(clip_id)
            row["packed_at"] = row["packed_at"].isoformat()
            row["joint_names"] = list(self.skeleton(row["skeleton_id"]).names)
            return row
        m = self.manifest
        t = self.index
        sums = ["coded_bytes", "frames", "duration", "bvh_bytes", "acl_raw_bytes"]
        stored = t.select(sums).filter(pc.is_null(t.column("alias_of")))  # sizes and frames: aliases add none

        def total(col: str) -> float:
            return sum(stored.column(col).to_pylist())

        coded = total("coded_bytes")
        return {
            "path": str(self.root),
            "format_version": m.format_version,
            "generation": m.generation,
            "created_at": m.created_at,
            "updated_at": m.updated_at,
            "library_version": m.library_version,
            "codec": m.codec,
            "clips": t.num_rows,
            "aliases": t.num_rows - stored.num_rows,
            "frames": int(total("frames")),
            "duration_s": total("duration"),
            "skeletons": len(self._hierarchies),
            "shards": len(m.shards),
            "shard_bytes": sum(s.bytes for s in m.shards),
            "coded_bytes": int(coded),
            "bvh_bytes": int(total("bvh_bytes")),
            "acl_raw_bytes": int(total("acl_raw_bytes")),
            "ratio_vs_bvh": total("bvh_bytes") / coded if coded else 0.0,
            "ratio_vs_acl_raw": total("acl_raw_bytes") / coded if coded else 0.0,
            "max_error": max(t.column("max_error").to_pylist(), default=0.0),
            "index": m.index,
        }

    def skeleton(self, skeleton_id: str) -> Skeleton:
        sk = self._skeletons.get(skeleton_id)
        if sk is None:
            text = self._hierarchies.get(skeleton_id)
            if text is None:
                raise CorruptArchiveError(f"{self.root}: skeleton {skeleton_id[:12]} is not in the skeleton table")
            sk = read_hierarchy(text)
            if sk.fingerprint != skeleton_id:
                raise CorruptArchiveError(f"{self.root}: skeleton {skeleton_id[:12]} does not match its fingerprint")
            self._skeletons[skeleton_id] = sk
        return sk

    # ---- decoding

    @cached_property
    def _decoder(self) -> Decoder:
        from mocap_archive.codec.decoder import Decoder  # imports Warp: ls / query / info never need it

        return Decoder()

    @cached_property
    def _locations(self) -> dict[str, tuple[str, int, int, str, str, int, int]]:
        """clip id -> (shard, offset, length, checksum, skeleton id, frames, joints): what decoding
        needs of a row, as plain values (reading a row through pyarrow costs more than a short decode)."""
        names = ("clip_id", "shard", "offset", "length", "checksum", "skeleton_id", "frames", "joints")
        cols = [self.index.column(n).to_pylist() for n in names]
        return {cid: loc for cid, *loc in zip(*cols)}

    def _location(self, clip_id: str) -> tuple[str, int, int, str, str, int, int]:
        try:
            return self._locations[clip_id]
        except KeyError:
            raise ClipNotFoundError(f"no clip {clip_id!r} in {self.root}") from None

    def coded_bytes(self, clip_id: str) -> bytes:
        """One clip's coded bytes, checked against the index checksum."""
        return self._read(clip_id, self._location(clip_id))

    def _read(self, cid: str, location: tuple) -> bytes:
        """The bytes of a row's location, trusting its shard and range only as far as the manifest backs them."""
        shard, offset, length, digest = location[:4]
        entry = self._shards.get(shard)
        if entry is None:
            raise CorruptClipError(f"clip {cid!r}: its shard {shard!r:.120} is not one the manifest lists")
        if not (0 <= offset and 0 < length and offset + length <= entry.bytes):
            raise CorruptClipError(
                f"clip {cid!r}: bytes {offset}..{offset + length} lie outside {shard} ({entry.bytes} bytes)"
            )
        path = self._shard_paths.get(shard)
        if path is None:
            try:
                path = self._shard_paths[shard] = resolve_inside(self.root, shard, SHARD_DIR, "shard")
            except CorruptArchiveError as exc:
                raise CorruptClipError(f"clip {cid!r}: {exc}") from None
        return read_range(path, offset, length, digest)

    def decode(self, clip_id: str, frames: slice | None = None) -> DecodedClip:
        """Decode one clip (optionally only ``frames``); raises :class:`CorruptClipError` if damaged."""
        loc = self._location(clip_id)
        data = self._read(clip_id, loc)  # checked against the index digest: the decoder need not hash again
        decoded = self._decoder.decode(data, self.skeleton(loc[4]), frames, checked=True)
        _check_shape(clip_id, loc, decoded.rotations.shape[:2], frames)
        return decoded

    def decode_many(
        self,
        clip_ids: Iterable[str],
        *,
        device: str = "cpu",
        frames: slice | Sequence[slice | None] | None = None,
        world: bool = True,
        errors: str = "raise",
    ) -> DecodedBatch:
        """Decode clips (in the order given) into one :class:`~mocap_archive.codec.DecodedBatch`
        of flat arrays on ``device`` ("cpu" or "cuda"; see ``Decoder.decode_many``); each clip's
        bytes are checked first, as in :meth:`decode`. With ``errors="skip"`` a damaged clip gets
        zero frames and its reason in ``batch.failed`` instead of stopping the batch."""
        ids = list(clip_ids)
        locations = [self._location(cid) for cid in ids]
        items, unreadable = [], {}
        for i, (cid, loc) in enumerate(zip(ids, locations)):
            sk = self.skeleton(loc[4])
            try:
                items.append((self._read(cid, loc), sk))
            except CorruptClipError as exc:
                if errors == "raise":
                    raise
                unreadable[i] = str(exc)
                items.append((b"", sk))  # parses as damaged: zero frames
        batch = self._decoder.decode_many(items, frames, device=device, world=world, errors=errors, checked=True, names=ids)
        batch.failed.update(unreadable)
        per_clip = frames if isinstance(frames, Sequence) else [frames] * len(ids)
        for i, (cid, loc, f) in enumerate(zip(ids, locations, per_clip)):
            if i in batch.failed:
                continue
            try:
                _check_shape(cid, loc, (int(batch.frames[i]), batch.skeletons[i].num_joints), f)
            except CorruptClipError as exc:
                if errors == "raise":
                    raise
                batch.failed[i] = str(exc)
        batch.clip_ids = ids
        return batch

    def windows(
        self, length: int, batch_size: int, *, seed: int = 0, device: str = "cpu", ids: Sequence[str] | None = None,
        world: bool = True, batches: int | None = None, resident: bool = True,
    ) -> WindowSampler:
        """Batches of random fixed-length windows of decoded frames as device arrays, for
        training: see :class:`~mocap_archive.archive.training.WindowSampler`."""
        from mocap_archive.archive.training import WindowSampler  # imports Warp

        return WindowSampler(self, length, batch_size, seed=seed, device=device, ids=ids, world=world, batches=batches,
                             resident=resident)

    def get_clip(self, clip_id: str, frames: slice | None = None) -> Clip:
        """A BVH-ready :class:`Clip` (write it with :func:`mocap_archive.bvh.write_bvh`)."""
        return self.decode(clip_id, frames).to_clip(source=clip_id)

    def verify(self) -> VerifyReport:
        """Check that the manifest, the index and the shard files agree (``problems``), then
        every clip id (aliases too): its checksum, its decode, and that it decodes to the frames
        and joints its row says; names exactly the damaged clips."""
        report = VerifyReport(str(self.root), self.index.num_rows)
        report.problems = state_problems(self.root, State(self.manifest, self.index, self._skeleton_table))
        in_file_order = self.index.sort_by([("shard", "ascending"), ("offset", "ascending")])
        for cid in in_file_order.column("clip_id").to_pylist():
            try:
                self.decode(cid)
            except MocapArchiveError as exc:
                report.damaged[cid] = str(exc)
        return report

    def check_sources(
        self, root: str | Path | None = None, on_progress: Callable[[SourceReport, int], None] | None = None
    ) -> SourceReport:
        """Decode every stored clip and measure it against its source BVH file (where the index
        says, or by its SHA-256 under ``root``) with the archive's own metric: what
        :meth:`verify` cannot see, a clip coded from the wrong motion (``archive.fidelity``)."""
        from mocap_archive.archive.fidelity import check_sources

        return check_sources(self, root, on_progress)

    def __repr__(self) -> str:
        return f"Archive({str(self.root)!r}: {len(self)} clips, generation {self.manifest.generation})"


def _check_shape(clip_id: str, location: tuple, got: tuple[int, int], frames: slice | None) -> None:
    """A clip must decode to the frames (of ``frames``) and joints its index row says."""
    row_frames, row_joints = location[5], location[6]
    want = len(range(*frames.indices(row_frames))) if frames is not None else row_frames
    if got[0] != want or got[1] != row_joints:
        raise CorruptClipError(
            f"clip {clip_id!r} decodes to {got[0]} frames of {got[1]} joints; its index row says "
            f"{want} frames of {row_joints} joints"
        )
