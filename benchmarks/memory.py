"""Peak memory of packing a library of tiny synthetic clips, at two library sizes.

Each size is packed in a fresh child process (numpy encoder path on the CPU) that reports its
peak RSS (``resource.getrusage``) after a warm-up pack, so the two peaks compare the pack
itself, not imports. A pack whose memory is bounded independently of the library's size gives
about the same peak for both sizes; index rows (a few hundred bytes a clip) are the only thing
allowed to grow.

    python benchmarks/memory.py                 # 1,000 vs 10,000 clips
    python benchmarks/memory.py --sizes 500 5000

Writes ``benchmarks/results/memory.json`` and ``memory.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mocap_archive.synthetic import tiny_rig_hierarchy

RESULTS = Path(__file__).resolve().parent / "results"
FRAMES = 8
HIERARCHY = tiny_rig_hierarchy(2)

CHILD = r"""
import json, resource, sys, time, tempfile
from pathlib import Path
from mocap_archive.archive import pack, Archive
from mocap_archive.codec import CodecSettings
src, out, representation = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
settings = CodecSettings(representation=representation)
warm = sorted(src.rglob("*.bvh"))[:10]
pack(warm, Path(tempfile.mkdtemp()) / "warm", settings=settings)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
report = pack(src, out, settings=settings)
seconds = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
archive = Archive.open(out)
print(json.dumps({"clips": len(report.packed), "failed": len(report.failed), "seconds": seconds,
                  "baseline_rss_kib": base, "peak_rss_kib": peak, "archive_clips": len(archive),
                  "coded_bytes": archive.info()["coded_bytes"]}))
"""


def write_library(folder: Path, count: int, seed: int = 0) -> int:
    """``count`` distinct tiny BVH files (random-walk motion) in subfolders of 1,000."""
    rng = np.random.default_rng(seed)
    total = 0
    for i in range(count):
        motion = np.cumsum(rng.normal(0.0, 1.0, (FRAMES, 12)), axis=0)
        rows = "\n".join(" ".join(f"{v:.4f}" for v in r) for r in motion)
        path = folder / f"part{i // 1000:03d}" / f"clip{i:06d}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        text = f"{HIERARCHY}Frames: {FRAMES}\nFrame Time: 0.0333333\n{rows}\n"
        path.write_text(text)
        total += len(text)
    return total


def measure(count: int, representation: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="mocap-memory-") as tmp:
        src = Path(tmp) / "src"
        bvh_bytes = write_library(src, count)
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(src), str(Path(tmp) / "archive"), representation],
            capture_output=True, text=True, check=True,
        )
        result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["library_clips"] = count
    result["bvh_bytes"] = bvh_bytes
    result["growth_kib"] = result["peak_rss_kib"] - result["baseline_rss_kib"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--representation", default="local",
                        help="codec representation (default local: half the time of auto; memory use is the pack's)")
    args = parser.parse_args()
    runs = []
    for count in args.sizes:
        t = time.perf_counter()
        r = measure(count, args.representation)
        print(f"{count} clips: peak RSS {r['peak_rss_kib'] / 1024:.1f} MiB (growth during pack "
              f"{r['growth_kib'] / 1024:.1f} MiB), pack {r['seconds']:.1f}s, total {time.perf_counter() - t:.1f}s",
              flush=True)
        runs.append(r)
    record = {
        "benchmark": "memory",
        "command": " ".join(sys.argv),
        "representation": args.representation,
        "frames_per_clip": FRAMES,
        "joints": 4,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "runs": runs,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "memory.json").write_text(json.dumps(record, indent=2) + "\n")
    lines = [
        "# Peak memory packing tiny synthetic libraries (numpy path, CPU)",
        "",
        f"`{record['command']}`: {FRAMES}-frame clips, 4 joints (one End Site), representation "
        f"{args.representation}, each size packed in a fresh process; RSS from "
        "`resource.getrusage` (baseline after imports and a 10-clip warm-up pack).",
        "",
        "| clips | BVH MB | pack s | baseline RSS MiB | peak RSS MiB | growth MiB |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in runs:
        lines.append(
            f"| {r['library_clips']:,} | {r['bvh_bytes'] / 1e6:.2f} | {r['seconds']:.1f} | "
            f"{r['baseline_rss_kib'] / 1024:.1f} | {r['peak_rss_kib'] / 1024:.1f} | {r['growth_kib'] / 1024:.1f} |"
        )
    (args.out / "memory.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
