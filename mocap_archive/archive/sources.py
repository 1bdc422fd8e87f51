"""Turning pack sources (folders, globs, files) into (path, clip id) pairs.

Clip ids must stay stable across re-packs, so they come from paths, never from order: a file
found under a folder gets its path relative to that folder without the extension
(``"01/01_01"``, always with ``/``); a glob's files are relative to the glob's fixed leading
folder; a single file gets its stem. Explicit ids can be given for single files. Libraries from
several sources live in one archive under a ``prefix`` (``"cmu/01/01_01"``), or with
``source_names`` under each source folder's own name (``col/a`` and ``col/b`` give ``a/take``
and ``b/take``); otherwise two files under one id are left to the packer, which keeps the
first and packs the second only if its bytes are the same (a duplicate).

Nothing is skipped without a word: a folder that cannot be listed, a symlink loop or a broken
link comes back as a :class:`SourceFile` with a ``problem``, which packers count as a failed
file; a source that holds no BVH file at all is an error, so a typo never packs an empty archive.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath

from mocap_archive.errors import SettingsError

__all__ = ["SourceFile", "discover"]

_GLOB_CHARS = set("*?[")


@dataclass(frozen=True)
class SourceFile:
    """A file to pack; ``problem`` says why it (or the folder at ``path``) cannot be read."""

    path: Path
    clip_id: str
    problem: str | None = None


def _is_bvh_name(name: str) -> bool:
    return name.lower().endswith(".bvh")


def _relative_id(path: Path, base: Path) -> str:
    """``path`` relative to ``base``, ``/``-separated, without a ``.bvh`` ending."""
    rel = path.relative_to(base)
    return (rel.with_suffix("") if _is_bvh_name(rel.name) else rel).as_posix()


def _glob_base(pattern: str) -> Path:
    """The leading folders of a glob pattern that hold no wildcard."""
    parts = PurePath(pattern).parts
    fixed = []
    for part in parts[:-1]:
        if _GLOB_CHARS & set(part):
            break
        fixed.append(part)
    return Path(*fixed) if fixed else Path(".")


def _walk(top: Path) -> list[tuple[Path, str | None]]:
    """BVH files under ``top`` in path order, following symlinked folders, with the problems
    met on the way (a folder that cannot be listed, a link back into its own ancestors, a
    broken link) as ``(path, reason)``; ``os.walk`` and ``Path.rglob`` drop those silently."""
    found: list[tuple[Path, str | None]] = []
    todo: list[tuple[Path, tuple[tuple[int, int], ...]]] = [(top, ())]
    while todo:
        folder, ancestors = todo.pop()
        try:
            st = folder.stat()
            key = (st.st_dev, st.st_ino)
            if key in ancestors:
                found.append((folder, "symlink loop: links back to a folder that contains it; not followed"))
                continue
            with os.scandir(folder) as it:
                entries = list(it)
        except OSError as exc:
            found.append((folder, f"cannot list folder: {exc.strerror or exc}"))
            continue
        for entry in entries:
            path = folder / entry.name
            try:
                is_dir = entry.is_dir()  # follows links
            except OSError as exc:
                found.append((path, f"cannot read: {exc.strerror or exc}"))
                continue
            if is_dir:
                todo.append((path, ancestors + (key,)))
            elif _is_bvh_name(entry.name):
                if entry.is_symlink() and not path.exists():
                    found.append((path, "broken symlink"))
                else:
                    found.append((path, None))
    return sorted(found)


def _with_prefix(prefix: str, clip_id: str) -> str:
    return "/".join(part for part in (prefix, clip_id) if part)


def discover(
    sources: Sequence[str | Path] | str | Path,
    *,
    clip_ids: Sequence[str] | None = None,
    prefix: str = "",
    source_names: bool = False,
) -> list[SourceFile]:
    """Expand sources into files with clip ids, folders recursively (``*.bvh`` in any case).

    ``prefix`` goes before every id (``prefix/id``); ``source_names`` puts each source folder's
    own name (a glob's leading folder, a file's parent) before its ids. Raises
    :class:`SettingsError` for a source that does not exist or holds no BVH file, or when
    every file found is a problem (nothing to pack).
    """
    if isinstance(sources, (str, Path)):
        sources = [sources]
    prefix = prefix.strip("/")
    if clip_ids is not None:
        if len(clip_ids) != len(sources) or not all(Path(s).is_file() for s in sources):
            raise SettingsError("clip_ids needs one id per source, and every source must be a file")
        return [SourceFile(Path(s), _with_prefix(prefix, cid)) for s, cid in zip(sources, clip_ids)]
    found: list[SourceFile] = []
    for src in sources:
        p = Path(src)
        if p.is_dir():
            base, listed = p, _walk(p)
            if not listed:
                raise SettingsError(f"no BVH files in {src}")
        elif p.is_file():
            base, listed = p.parent, [(p, None)]
        elif _GLOB_CHARS & set(str(src)):
            base = _glob_base(str(src))
            listed = [(Path(m), None) for m in sorted(glob.glob(str(src), recursive=True))]
            listed = [(f, None) for f, _ in listed if _is_bvh_name(f.name) and f.is_file()]
            if not listed:
                raise SettingsError(f"no BVH files match {src!r}")
        else:
            raise SettingsError(f"source not found: {src}")
        own = _with_prefix(prefix, (base.resolve().name or "root") if source_names else "")
        found += [SourceFile(f, _with_prefix(own, _relative_id(f, base)), why) for f, why in listed]
    return _check_ids(found)


def _check_ids(found: list[SourceFile]) -> list[SourceFile]:
    """Drop a file listed again under the same id (``pack dir dir/x.bvh``); refuse a list of
    problems only."""
    seen: set[tuple[str, Path]] = set()
    out = []
    for f in found:
        key = (f.clip_id, f.path.resolve())
        if key not in seen:
            seen.add(key)
            out.append(f)
    if all(f.problem for f in out):
        raise SettingsError("nothing to pack: " + "; ".join(f"{f.path}: {f.problem}" for f in out))
    return out
