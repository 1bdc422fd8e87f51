"""The built-in demo: a synthetic library through the whole pipeline, no data files needed.

Writes seeded synthetic BVH files, packs them, queries the index, decodes one clip back to BVH
and measures that file against the original, so a new user sees sizes and errors in seconds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mocap_archive.archive.pack import PackProgress, PackReport, pack
from mocap_archive.archive.reader import Archive
from mocap_archive.bvh import read_bvh, write_bvh
from mocap_archive.codec import CodecSettings
from mocap_archive.synthetic import synthetic_library

__all__ = ["DemoResult", "run_demo", "DEMO_QUERY"]

DEMO_QUERY = "fps >= 60 and frames > 200"


@dataclass(frozen=True)
class DemoResult:
    source_dir: Path
    archive_dir: Path
    report: PackReport
    query: str
    query_matches: list[str]
    roundtrip_clip: str
    roundtrip_path: Path
    roundtrip_max_error: float  # world positions of the re-read BVH vs the original file
    error_bound: float


def run_demo(
    out_dir: str | Path,
    *,
    clips: int = 12,
    seed: int = 0,
    settings: CodecSettings | None = None,
    on_progress: Callable[[PackProgress], None] | None = None,
) -> DemoResult:
    """Run the demo in ``out_dir`` (``bvh/``, ``archive/``, ``roundtrip/``); the archive there is
    replaced if a previous demo left one."""
    out = Path(out_dir)
    settings = settings or CodecSettings()
    src = out / "bvh"
    for clip in synthetic_library(clips, seed):
        path = src / f"{clip.source}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bvh(clip, path)
    report = pack(src, out / "archive", settings=settings, overwrite=True, on_progress=on_progress)
    archive = Archive.open(out / "archive")
    matches = archive.query(DEMO_QUERY, ["clip_id"]).column("clip_id").to_pylist()
    clip_id = archive.clip_ids[0]
    back = out / "roundtrip" / f"{clip_id}.bvh"
    back.parent.mkdir(parents=True, exist_ok=True)
    write_bvh(archive.get_clip(clip_id), back)
    original = read_bvh(archive.row(clip_id)["source_path"]).world_positions()
    error = float(np.linalg.norm(read_bvh(back).world_positions() - original, axis=-1).max())
    return DemoResult(src, out / "archive", report, DEMO_QUERY, matches, clip_id, back, error, settings.error_bound)
