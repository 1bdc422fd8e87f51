"""Bulk decode: clips of an archive to a folder of BVH or NPZ files.

Clips are decoded in batches through the batch path (``Archive.decode_many``: one integration
and one geometry launch per batch, on the CPU or a GPU). Clip ``walks/walk_01`` becomes
``OUT/walks/walk_01.bvh`` (or ``.npz``). Every file is written to a temporary name in its
folder and renamed into place, so a crash never leaves half a file under a clip's name; existing
files are refused unless ``overwrite``, before anything is decoded; a clip that fails (damaged
bytes, an unwritable path) is named in the report and the others go on.

NPZ files hold ``rotations`` (F, J, 4) xyzw and ``translations`` (F, J, 3) local,
``world_positions`` (F, J, 3), ``joint_names``, ``parents`` and ``frame_time``.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

import numpy as np

from mocap_archive.bvh import write_bvh
from mocap_archive.errors import ArchiveExistsError, MocapArchiveError, SettingsError

if TYPE_CHECKING:
    from mocap_archive.codec import DecodedClip
    from mocap_archive.archive.reader import Archive

__all__ = ["FORMATS", "ExportProgress", "ExportReport", "export_clips", "write_decoded", "export_path", "atomic_file"]

FORMATS = ("bvh", "npz")
_BATCH_FRAMES = 10_000  # frames decoded a batch: each output array stays under 32 MB, so malloc reuses it (no page faults)


@dataclass(frozen=True)
class ExportProgress:
    clips_done: int
    clips_total: int
    failed: int


@dataclass
class ExportReport:
    """Outcome of :func:`export_clips`: ``written`` maps clip ids to files, ``failed`` to reasons."""

    out_dir: str
    written: dict[str, str] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failed

    def to_dict(self) -> dict:
        return {**asdict(self), "ok": self.ok}


def export_path(out_dir: Path, clip_id: str, fmt: str) -> Path:
    """Where clip ``clip_id`` goes: its id as a relative path under ``out_dir``, plus the suffix."""
    rel = PurePosixPath(clip_id)
    if not clip_id or rel.is_absolute() or any(part in ("", ".", "..") for part in rel.parts):
        raise SettingsError(f"clip id {clip_id!r} is not a relative path; cannot name a file after it")
    return out_dir.joinpath(*rel.parts).with_name(rel.name + "." + fmt)


@contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, so writers that go by it pick the format),
    renamed over ``path`` when the block succeeds and removed when it fails: the file appears
    whole or not at all. The writer creates the file, so it gets the usual permissions."""
    tmp = path.with_name(f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_decoded(decoded: DecodedClip, path: Path, fmt: str, source: str | None = None) -> None:
    """Write one decoded clip as BVH or NPZ (see the module docstring), atomically."""
    if fmt not in FORMATS:
        raise SettingsError(f"format must be one of {FORMATS}, got {fmt!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp, open(tmp, "xb") as f:
        if fmt == "bvh":
            f.write(write_bvh(decoded.to_clip(source=source), None).encode("utf-8"))
        else:
            sk = decoded.skeleton
            np.savez(f, rotations=decoded.rotations, translations=decoded.translations,
                     world_positions=decoded.world_positions(), joint_names=np.array(sk.names), parents=sk.parents,
                     frame_time=np.float64(decoded.frame_time))
        f.flush()
        os.fsync(f.fileno())


def export_clips(
    archive: Archive,
    out_dir: str | Path,
    clip_ids: Sequence[str] | None = None,
    *,
    fmt: str = "bvh",
    overwrite: bool = False,
    device: str = "cpu",
    on_progress: Callable[[ExportProgress], None] | None = None,
) -> ExportReport:
    """Decode ``clip_ids`` (default: all) and write one file each under ``out_dir``.

    Raises :class:`ArchiveExistsError` when a target file exists and not ``overwrite`` (nothing
    is written then); per-clip failures go to the report.
    """
    if fmt not in FORMATS:
        raise SettingsError(f"format must be one of {FORMATS}, got {fmt!r}")
    out = Path(out_dir)
    ids = list(archive.clip_ids if clip_ids is None else clip_ids)
    report = ExportReport(str(out))
    targets: dict[str, Path] = {}
    for cid in ids:
        if cid not in archive:
            report.failed[cid] = f"no clip {cid!r} in {archive.root}"
            continue
        try:
            targets[cid] = export_path(out, cid, fmt)
        except SettingsError as exc:
            report.failed[cid] = str(exc)
    if not overwrite:
        existing = [p for p in targets.values() if p.exists()]
        if existing:
            more = f" and {len(existing) - 1} more" if len(existing) > 1 else ""
            raise ArchiveExistsError(f"{existing[0]}{more} exist; pass --overwrite (overwrite=True) to replace them")
    todo = list(targets)
    frames = dict(zip(*archive.query(None, ["clip_id", "frames"]).to_pydict().values()))
    done = 0
    for batch_ids in _batches(todo, frames):
        batch = archive.decode_many(batch_ids, device=device, world=fmt == "npz", errors="skip")
        for c, cid in enumerate(batch_ids):
            if c in batch.failed:
                report.failed[cid] = batch.failed[c]
            else:
                try:
                    write_decoded(batch.clip(c), targets[cid], fmt, source=cid)
                    report.written[cid] = str(targets[cid])
                except (OSError, ValueError, MocapArchiveError) as exc:
                    report.failed[cid] = f"cannot write {targets[cid]}: {exc}"
            done += 1
            if on_progress is not None:
                on_progress(ExportProgress(done, len(todo), len(report.failed)))
    return report


def _batches(ids: list[str], frames: dict[str, int]) -> list[list[str]]:
    """Consecutive runs of ``ids`` of at most ``_BATCH_FRAMES`` frames (at least one clip each)."""
    out: list[list[str]] = []
    run, total = [], 0
    for cid in ids:
        n = int(frames.get(cid, 0))
        if run and total + n > _BATCH_FRAMES:
            out.append(run)
            run, total = [], 0
        run.append(cid)
        total += n
    if run:
        out.append(run)
    return out
