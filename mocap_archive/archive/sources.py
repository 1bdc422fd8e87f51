"""Turning pack sources (folders, globs, files) into (path, clip id) pairs.

Clip ids must stay stable across re-packs, so they come from paths, never from order: a file
found under a folder gets its path relative to that folder without the extension
(``"01/01_01"``, always with ``/``); a glob's files are relative to the glob's fixed leading
folder; a single file gets its stem. Explicit ids can be given for single files.
"""

from __future__ import annotations

import glob
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath

from mocap_archive.errors import SettingsError

__all__ = ["SourceFile", "discover"]

_GLOB_CHARS = set("*?[")


@dataclass(frozen=True)
class SourceFile:
    path: Path
    clip_id: str


def _is_bvh(p: Path) -> bool:
    return p.suffix.lower() == ".bvh" and p.is_file()


def _relative_id(path: Path, base: Path) -> str:
    return path.relative_to(base).with_suffix("").as_posix()


def _glob_base(pattern: str) -> Path:
    """The leading folders of a glob pattern that hold no wildcard."""
    parts = PurePath(pattern).parts
    fixed = []
    for part in parts[:-1]:
        if _GLOB_CHARS & set(part):
            break
        fixed.append(part)
    return Path(*fixed) if fixed else Path(".")


def discover(
    sources: Sequence[str | Path] | str | Path, *, clip_ids: Sequence[str] | None = None
) -> list[SourceFile]:
    """Expand sources into files with clip ids, folders recursively (``*.bvh`` in any case),
    each folder's files sorted. Raises :class:`SettingsError` for a source that does not exist
    or a glob that matches nothing, so a typo never packs an empty archive silently."""
    if isinstance(sources, (str, Path)):
        sources = [sources]
    if clip_ids is not None:
        if len(clip_ids) != len(sources) or not all(Path(s).is_file() for s in sources):
            raise SettingsError("clip_ids needs one id per source, and every source must be a file")
        return [SourceFile(Path(s), cid) for s, cid in zip(sources, clip_ids)]
    found: list[SourceFile] = []
    for src in sources:
        p = Path(src)
        if p.is_dir():
            found += [SourceFile(f, _relative_id(f, p)) for f in sorted(p.rglob("*")) if _is_bvh(f)]
        elif p.is_file():
            found.append(SourceFile(p, p.stem))
        elif _GLOB_CHARS & set(str(src)):
            base = _glob_base(str(src))
            files = sorted(Path(m) for m in glob.glob(str(src), recursive=True))
            matched = [f for f in files if _is_bvh(f)]
            if not matched:
                raise SettingsError(f"no BVH files match {src!r}")
            found += [SourceFile(f, _relative_id(f, base)) for f in matched]
        else:
            raise SettingsError(f"source not found: {src}")
    return found
