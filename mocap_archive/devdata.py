"""Locate the project's real development corpus (``../shared/data/bvh.tar.xz``) and unpack it.

Tests and benchmarks use it when it is there; it is unpacked once into a cache folder outside
the repository (``$MOCAP_ARCHIVE_DATA_CACHE`` or ``~/.cache/mocap-archive``), never copied in.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tarfile
from functools import lru_cache
from pathlib import Path

__all__ = ["dev_archive_path", "dev_bvh_root", "dev_bvh_files", "DEV_DATA_MISSING"]

DEV_DATA_MISSING = "real dev clips not found: ../shared/data/bvh.tar.xz is absent"


def dev_archive_path() -> Path | None:
    """The dev tarball, looked for beside the repository (``../shared/data``) or via an env var."""
    env = os.environ.get("MOCAP_ARCHIVE_DEV_DATA")
    candidates = [Path(env)] if env else []
    repo = Path(__file__).resolve().parent.parent
    candidates += [repo.parent / "shared" / "data" / "bvh.tar.xz", Path.cwd().parent / "shared" / "data" / "bvh.tar.xz"]
    return next((c for c in candidates if c.is_file()), None)


def dev_bvh_root() -> Path | None:
    """Folder holding ``bvh/<set>/...`` unpacked from the dev tarball, or None when absent."""
    archive = dev_archive_path()
    if archive is None:
        return None
    cache = Path(os.environ.get("MOCAP_ARCHIVE_DATA_CACHE", Path.home() / ".cache" / "mocap-archive"))
    st = archive.stat()
    target = cache / f"dev-{_content_stamp(str(archive), st.st_size, st.st_mtime_ns)}"
    if not (target / ".complete").exists():
        tmp = cache / f".unpack-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        with tarfile.open(archive, "r:xz") as tar:
            tar.extractall(tmp, filter="data")
        try:
            tmp.rename(target)
        except OSError:  # another process unpacked it first: keep theirs
            shutil.rmtree(tmp, ignore_errors=True)
        (target / ".complete").touch()
    return target / "bvh"


@lru_cache(maxsize=8)
def _content_stamp(path: str, size: int, mtime_ns: int) -> str:
    """Size and digest of the tarball: a copy of the same file (a new mtime) reuses its unpacked
    folder instead of unpacking another 50 MB beside it. Hashed once a process and file version."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return f"{size}-{digest.hexdigest()[:16]}"


def dev_bvh_files(subset: str | None = None) -> list[Path]:
    """Sorted dev BVH paths, optionally only those under ``bvh/<subset>/``."""
    root = dev_bvh_root()
    if root is None:
        return []
    base = root / subset if subset else root
    return sorted(p for p in base.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file())
