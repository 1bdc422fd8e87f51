"""End-to-end pack on one device, coder by coder: MB/s of BVH and where the time goes.

The pack stage of ``throughput.py`` alone (its replicated CMU dev files, distinct bytes each),
for several coders and batch sizes in one run, so that pipeline changes can be measured
side by side without the rest of that benchmark: per run the seconds, MB/s of BVH, frames/s,
the busy seconds of each lane (the busiest bounds the pack), the encoder's stage seconds
(summed over the batches encoded at once) and the time to the first file read. An untimed pack
of a few files per coder comes first (kernel loads, caches).

    python benchmarks/pack_lanes.py --device cuda --files 1000 --coders zstd,ctx
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from _common import RESULTS, device_name, md_table, peak_rss_mb, write_results
from throughput import base_inputs, write_replicas

from mocap_archive.archive import pack
from mocap_archive.archive.stages import DEFAULT_BATCH_SAMPLES
from mocap_archive.codec import CodecSettings

LANE_ORDER = ("read", "admit", "encode", "write", "commit")
STAGES = ("read", "parse", "analyse", "plan", "search", "predict", "code", "encode", "write")
WARM_FILES = 20  # an untimed pack of this many files per coder first


def run_pack(files: list[Path], out: Path, device: str, coder: str, batch_samples: int | None) -> dict:
    """One timed pack of ``files``."""
    batch_samples = batch_samples or DEFAULT_BATCH_SAMPLES
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    report = pack(files, out, settings=CodecSettings(coder=coder), device=device, batch_samples=batch_samples)
    seconds = time.perf_counter() - t0
    mb = sum(p.stat().st_size for p in files) / 1e6
    tm = report.timings
    return {
        "coder": coder, "batch_samples": batch_samples, "files": len(files),
        "packed": len(report.packed), "failed": len(report.failed), "bvh_mb": mb, "seconds": seconds,
        "mb_per_s": mb / seconds, "frames_per_s": report.totals()["frames"] / seconds,
        "first_read_s": tm.stages.get("first_read", 0.0), "readers": f"{tm.read_workers} {tm.read_pool}",
        "lanes": dict(tm.lanes), "limiting": tm.limiting, "stages": dict(tm.stages),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="Warp device the encoder runs on")
    parser.add_argument("--files", type=int, default=1000)
    parser.add_argument("--coders", default="zstd,ctx")
    parser.add_argument("--batch-samples", default="", help="comma list of batch sizes (default: pack's)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    inputs, source = base_inputs()
    sizes = [int(x) for x in args.batch_samples.split(",")] if args.batch_samples else [None]
    tmp = Path(tempfile.mkdtemp(prefix="mocap-pack-lanes-"))
    rows = []
    try:
        files = write_replicas(inputs, args.files, tmp / "bvh")
        for coder in args.coders.split(","):
            run_pack(files[:WARM_FILES], tmp / "out", args.device, coder, None)  # kernels loaded, caches warm
            for size in sizes:
                row = run_pack(files, tmp / "out", args.device, coder, size)
                rows.append(row)
                print(f"{coder} batch {row['batch_samples']}: {row['mb_per_s']:.1f} MB/s, limited by {row['limiting']}",
                      flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    record = {"device": device_name(args.device), "input": source, "rows": rows, "peak_rss_mb": peak_rss_mb()}
    body = [f"Input: {source}, {args.files} files; an untimed {WARM_FILES}-file pack per coder first. Lanes: busy seconds "
            "(overlapping encodes count once); stages: seconds summed over the batches encoded at once.", ""]
    body.append(md_table(
        ["coder", "batch samples", "files", "BVH MB", "seconds", "MB/s", "frames/s", "first read s", "limited by",
         *(f"lane {k}" for k in LANE_ORDER)],
        [[r["coder"], r["batch_samples"], r["packed"], round(r["bvh_mb"], 1), round(r["seconds"], 2),
          round(r["mb_per_s"], 1), round(r["frames_per_s"]), round(r["first_read_s"], 2), r["limiting"],
          *(round(r["lanes"].get(k, 0.0), 2) for k in LANE_ORDER)] for r in rows]))
    body += ["", md_table(["coder", "batch samples", *STAGES],
                          [[r["coder"], r["batch_samples"], *(round(r["stages"].get(k, 0.0), 2) for k in STAGES)]
                           for r in rows])]
    name = f"pack-{args.device.split(':')[0]}"
    write_results(name, record, "\n".join(body), f"End-to-end pack ({device_name(args.device)})", args.out)
    print((args.out / f"{name}.md").read_text())


if __name__ == "__main__":
    main()
