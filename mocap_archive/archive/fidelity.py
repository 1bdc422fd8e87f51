"""Archived clips against the files they came from: every stored clip decoded and its bound re-measured.

``Archive.verify`` proves an archive intact (manifest, index, checksums, decodes), but cannot
see a clip that was coded, and verified, from the wrong motion, as GPU packs could make
between commits dcb0fbe and 17154a3 (encode groups in flight shared one gather buffer). This
reads each stored clip's source BVH, checks that it is the very file that was packed (its
SHA-256), decodes the clip and measures it against the file with the archive's own metric
(``metrics.bounded_error``: joint positions, or shell vertices at the archive's distance).
Sources are found where the index says, or, given a folder, by their SHA-256 anywhere under
it (libraries move). Aliases share their stored clip's bytes and source content: they are
covered by it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mocap_archive.archive.layout import codec_settings
from mocap_archive.archive.sources import discover
from mocap_archive.bvh import parse_bvh_text
from mocap_archive.errors import MocapArchiveError
from mocap_archive.metrics import bounded_error

if TYPE_CHECKING:
    from mocap_archive.archive.reader import Archive

__all__ = ["SourceReport", "check_sources"]


@dataclass
class SourceReport:
    """What :func:`check_sources` found. ``ok``: every stored clip was checked and is within
    its bound."""

    archive: str
    clips: int  # stored clips (aliases aside)
    checked: int = 0
    worst_ratio: float = 0.0  # largest max error / bound over the clips checked
    over_bound: dict[str, tuple[float, float]] = field(default_factory=dict)  # clip -> (max error, bound)
    unchecked: dict[str, str] = field(default_factory=dict)  # clip -> why its source could not be used
    damaged: dict[str, str] = field(default_factory=dict)  # clip -> why it does not decode

    @property
    def ok(self) -> bool:
        return self.checked == self.clips and not self.over_bound and not self.damaged

    def to_dict(self) -> dict[str, Any]:
        return {"archive": self.archive, "clips": self.clips, "checked": self.checked, "ok": self.ok,
                "worst_error_over_bound": self.worst_ratio,
                "over_bound": {c: {"max_error": e, "bound": b} for c, (e, b) in self.over_bound.items()},
                "unchecked": dict(self.unchecked), "damaged": dict(self.damaged)}


def check_sources(
    archive: Archive, root: str | Path | None = None, on_progress: Callable[[SourceReport, int], None] | None = None
) -> SourceReport:
    """Decode every stored clip of ``archive`` and measure it against its source file: the
    file at the index's ``source_path``, or with ``root`` the BVH file under ``root`` whose
    SHA-256 is the index's ``source_sha256``. ``on_progress(report, clips_done)`` is called
    after each clip."""
    settings = codec_settings(archive.manifest)
    rows = archive.query(columns=["clip_id", "alias_of", "source_path", "source_sha256", "error_bound", "metric"])
    stored = [r for r in rows.to_pylist() if r["alias_of"] is None]
    report = SourceReport(str(archive.root), len(stored))
    by_hash = _hashes(Path(root)) if root is not None else None
    for done, row in enumerate(stored, 1):
        path = by_hash.get(row["source_sha256"]) if by_hash is not None else Path(row["source_path"])
        _measure(archive, row, path, root, settings.shell_distance, report)
        if on_progress is not None:
            on_progress(report, done)
    return report


def _measure(
    archive: Archive, row: dict, path: Path | None, root: str | Path | None, shell_distance: float, report: SourceReport
) -> None:
    """One stored clip against its source ``path`` (None: none found under ``root``), into ``report``."""
    cid, sha, bound = row["clip_id"], row["source_sha256"], row["error_bound"]
    if path is None:
        report.unchecked[cid] = f"no file under {root} has its SHA-256 {sha[:12]}..."
        return
    try:
        data = path.read_bytes()
    except OSError as exc:
        report.unchecked[cid] = f"cannot read its source {path}: {exc.strerror or exc}"
        return
    if hashlib.sha256(data).hexdigest() != sha:
        report.unchecked[cid] = f"its source {path} changed since it was packed"
        return
    try:
        original = parse_bvh_text(data, path)
        decoded = archive.decode(cid)
    except MocapArchiveError as exc:
        report.damaged[cid] = str(exc)
        return
    err = bounded_error(original.world(), decoded.world(), row["metric"], shell_distance)
    report.checked += 1
    report.worst_ratio = max(report.worst_ratio, err / bound)
    if not err <= bound:  # NaN fails too
        report.over_bound[cid] = (err, bound)


def _hashes(root: Path) -> dict[str, Path]:
    """SHA-256 -> path of every BVH file under ``root`` (the first of identical files)."""
    out: dict[str, Path] = {}
    for src in discover(root):
        try:  # an unreadable file cannot be the source of anything checked
            if src.problem is None:
                out.setdefault(hashlib.sha256(src.path.read_bytes()).hexdigest(), src.path)
        except OSError:
            pass
    return out
