"""Size, error and speed of our codec beside simpler ones, on any set of clips.

Backs ``mocap-archive bench``; the deeper studies (RD curves, ACL, throughput per stage) live in
``benchmarks/``. Codecs compared on the same clips, in one run:

- ``bvh``: the BVH text as it is;
- ``bvh+zstd19``: the BVH text through zstd level 19 (lossless);
- ``spblf``: our codec with the paper's baseline predictor (last frame) on the two-angle form;
- ``ours``: our codec with the given settings.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard

from mocap_archive.bvh import read_bvh, write_bvh
from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings, Encoder, decode
from mocap_archive.errors import MocapArchiveError
from mocap_archive.metrics import acl_raw_bytes, bounded_error

__all__ = ["CodecResult", "BenchReport", "run_bench", "load_clips", "error_summary"]


@dataclass
class CodecResult:
    name: str
    bytes: int
    encode_seconds: float
    decode_ms_per_clip: float | None
    max_error: float | None  # measured on the decoded clips; None for lossless

    def ratio(self, reference: int) -> float:
        return reference / self.bytes if self.bytes else float("inf")


@dataclass
class BenchReport:
    clips: int
    frames: int
    bvh_bytes: int
    acl_raw_bytes: int
    error_bound: float
    results: list[CodecResult] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def rows(self) -> list[dict[str, object]]:
        return [
            {
                "codec": r.name,
                "bytes": r.bytes,
                "vs_bvh": round(r.ratio(self.bvh_bytes), 2),
                "vs_acl_raw": round(r.ratio(self.acl_raw_bytes), 2),
                "max_error": "lossless" if r.max_error is None else f"{r.max_error:.4g}",
                "encode_s": round(r.encode_seconds, 3),
                "decode_ms/clip": "" if r.decode_ms_per_clip is None else round(r.decode_ms_per_clip, 2),
            }
            for r in self.results
        ]


def load_clips(
    paths: list[Path], on_file: Callable[[int, int], None] | None = None
) -> tuple[list[Clip], list[bytes], list[str]]:
    """Read the files; a bad one is reported in the third list and left out. ``on_file`` gets
    (files read, files) after each one."""
    clips, texts, skipped = [], [], []
    for i, p in enumerate(paths, 1):
        if on_file is not None:
            on_file(i, len(paths))
        try:
            data = p.read_bytes()
            clips.append(read_bvh(data, name=str(p)))
            texts.append(data)
        except (OSError, MocapArchiveError) as exc:
            skipped.append(f"{p}: {exc}")
    return clips, texts, skipped


def _measured_error(clips: list[Clip], data: list[bytes], settings: CodecSettings) -> tuple[float, float]:
    """(max error of the bounded metric over all clips, mean decode ms per clip)."""
    worst, seconds = 0.0, 0.0
    for clip, blob in zip(clips, data):
        t0 = time.perf_counter()
        decoded = decode(blob, clip.skeleton)
        seconds += time.perf_counter() - t0
        worst = max(worst, bounded_error(clip.world(), decoded.world(), settings.metric, settings.shell_distance))
    return worst, 1000.0 * seconds / max(len(clips), 1)


def _run_ours(name: str, clips, settings: CodecSettings, device: str | None) -> CodecResult:
    t0 = time.perf_counter()
    coded = Encoder(settings).encode_batch(clips, device=device)
    seconds = time.perf_counter() - t0
    failed = [c for c in coded if isinstance(c, Exception)]
    if failed:
        raise failed[0]
    data = [c.data for c in coded]
    err, ms = _measured_error(clips, data, settings)
    return CodecResult(name, sum(map(len, data)), seconds, ms, err)


def run_bench(
    clips: list[Clip],
    texts: list[bytes] | None = None,
    *,
    settings: CodecSettings,
    device: str | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> BenchReport:
    """Compare the codecs on ``clips``; ``texts`` are their BVH bytes (written if not given).
    ``on_stage`` is told the name of each codec before it runs (the encoders take seconds)."""
    stage = on_stage or (lambda name: None)
    if texts is None:
        texts = [write_bvh(c, None).encode() for c in clips]
    report = BenchReport(
        clips=len(clips),
        frames=sum(c.num_frames for c in clips),
        bvh_bytes=sum(map(len, texts)),
        acl_raw_bytes=sum(acl_raw_bytes(c.skeleton.num_joints, c.num_frames) for c in clips),
        error_bound=settings.error_bound,
    )
    report.results.append(CodecResult("bvh", report.bvh_bytes, 0.0, None, None))
    stage("bvh+zstd19")
    zc = zstandard.ZstdCompressor(level=19)
    t0 = time.perf_counter()
    packed = sum(len(zc.compress(t)) for t in texts)
    report.results.append(CodecResult("bvh+zstd19", packed, time.perf_counter() - t0, None, None))
    spblf = settings.with_(representation="two-angle", predictor="last")
    stage("spblf")
    report.results.append(_run_ours("spblf", clips, spblf, device))
    stage("ours")
    report.results.append(_run_ours("ours", clips, settings, device))
    return report


def error_summary(report: BenchReport) -> str:
    ours = report.results[-1]
    worst = np.nan if ours.max_error is None else ours.max_error
    return (
        f"{report.clips} clips, {report.frames} frames: ours {ours.ratio(report.bvh_bytes):.1f}x smaller "
        f"than BVH, {ours.ratio(report.acl_raw_bytes):.1f}x vs ACL's raw measure; "
        f"max error {worst:.4g} (bound {report.error_bound})"
    )
