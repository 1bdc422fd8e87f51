"""Distributed pack scaling: ``pack_distributed`` with 1 and 2 encode workers on a local Ray cluster.

Input: ``--clips`` dev BVH files spread evenly over the sorted dev corpus (synthetic clips written
to a temporary folder when the dev data is absent). One Ray cluster (``ray.init(num_cpus=N)``,
N = the machine's cores) serves every run; each run is a whole ``pack_distributed`` call (actor
start, read tasks, encoding, shard writes, the commit), timed wall-clock, best of ``--repeats``
with the worker counts interleaved so that load from other processes hits them alike. A local
``pack`` of the same files (one process, no Ray) is timed once as the reference, and every Ray
archive is checked to hold the local archive's clip ids and coded bytes (checksums).

    pip install 'mocap-archive[ray]'
    python benchmarks/ray_scaling.py [--clips 120] [--repeats 2] [--workers 1,2]

Writes benchmarks/results/ray-scaling.json and ray-scaling.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_name, dev_bvh_files, md_table, write_results  # noqa: E402

from mocap_archive.archive import Archive, pack  # noqa: E402
from mocap_archive.archive.distributed import pack_distributed  # noqa: E402


def inputs(count: int, tmp: Path) -> tuple[list[Path], str]:
    files = dev_bvh_files()
    if files:
        step = max(1, len(files) // count)
        return files[::step][:count], f"dev corpus: {count} of {len(files)} files, every {step}th of the sorted list"
    from mocap_archive.bvh import write_bvh
    from mocap_archive.synthetic import synthetic_library

    out = []
    for clip in synthetic_library(count, seed=0):
        path = tmp / "synthetic" / f"{Path(clip.source).name}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bvh(clip, path)
        out.append(path)
    return out, f"synthetic: {count} clips (dev data absent)"


def checksums(root: Path) -> dict[str, str]:
    a = Archive.open(root)
    return dict(zip(a.index.column("clip_id").to_pylist(), a.index.column("checksum").to_pylist()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--workers", default="1,2", help="worker counts, comma-separated (default 1,2)")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]

    import ray

    tmp = Path(tempfile.mkdtemp(prefix="ray-scaling-"))
    try:
        files, source = inputs(args.clips, tmp)
        bvh_bytes = sum(p.stat().st_size for p in files)
        # explicit ids: dev files from different sets may share a stem
        ids = [f"{k:04d}-{p.stem}" for k, p in enumerate(files)]

        t0 = time.perf_counter()
        local = pack(files, tmp / "local", clip_ids=ids)
        t_local = time.perf_counter() - t0
        reference = checksums(tmp / "local")
        print(f"local pack: {len(local.packed)} clips, {len(local.failed)} failed, {t_local:.1f}s", flush=True)

        t0 = time.perf_counter()
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
        t_init = time.perf_counter() - t0
        try:
            pack_distributed(files[:2], tmp / "warmup", clip_ids=ids[:2], workers=1)  # worker imports cached
            t0 = time.perf_counter()
            pack_distributed(files[:1], tmp / "one", clip_ids=ids[:1], workers=max(counts))
            t_fixed = time.perf_counter() - t0
            times: dict[int, list[float]] = {w: [] for w in counts}
            shards: dict[int, int] = {}
            for rep in range(args.repeats):
                for w in counts:
                    out = tmp / f"ray-{w}-{rep}"
                    t0 = time.perf_counter()
                    report = pack_distributed(files, out, clip_ids=ids, workers=w)
                    times[w].append(time.perf_counter() - t0)
                    assert checksums(out) == reference, "the Ray archive differs from the local one"
                    assert [f.clip_id for f in report.failed] == [f.clip_id for f in local.failed]
                    shards[w] = len(Archive.open(out).manifest.shards)
                    print(f"workers={w} repeat {rep}: {times[w][-1]:.1f}s, load {os.getloadavg()[0]:.2f}", flush=True)
                    shutil.rmtree(out)
        finally:
            ray.shutdown()

        n = len(local.packed)
        best = {w: min(t) for w, t in times.items()}
        rows = [["local pack (no Ray, 1 process)", "-", t_local, n / t_local, bvh_bytes / t_local / 1e6, "-"]]
        for w in counts:
            rows.append([f"pack_distributed, {w} worker(s)", w, best[w], n / best[w], bvh_bytes / best[w] / 1e6,
                         best[counts[0]] / best[w]])
        speedup = best[counts[0]] / best[counts[-1]] if len(counts) > 1 else 1.0
        record = {
            "device": f"{cpu_name()}, Ray local cluster num_cpus={os.cpu_count()}, CPU actors (no GPU), numpy encoder",
            "input": source,
            "files": len(files),
            "clips_packed": n,
            "failed": [(f.source_path, f.error) for f in local.failed],
            "bvh_mb": round(bvh_bytes / 1e6, 3),
            "frames": sum(c.frames for c in local.packed),
            "repeats": args.repeats,
            "ray_version": ray.__version__,
            "ray_init_s": round(t_init, 2),
            "fixed_overhead_one_clip_s": round(t_fixed, 2),
            "local_s": round(t_local, 2),
            "times_s": {str(w): [round(t, 2) for t in ts] for w, ts in times.items()},
            "clips_per_s": {str(w): round(n / best[w], 3) for w in counts},
            "bvh_mb_per_s": {str(w): round(bvh_bytes / best[w] / 1e6, 3) for w in counts},
            "shards": {str(w): shards[w] for w in counts},
            f"speedup_{counts[-1]}_vs_{counts[0]}": round(speedup, 2),
            "identical_to_local": True,  # asserted per run
        }
        body = (
            f"- input: {source}; {n} clips packed, {len(local.failed)} failed (the same in every run), "
            f"{record['frames']} frames, {record['bvh_mb']} MB of BVH\n"
            f"- each time is a whole call, best of {args.repeats}: actor start (~{t_fixed:.1f}s for a one-clip "
            f"pack), reading, encoding, shard writes, commit; Ray cluster start ({t_init:.1f}s) not included\n"
            f"- every Ray archive held the local archive's clip ids and coded-byte checksums\n\n"
            + md_table(["run", "workers", "seconds", "clips/s", "MB/s of BVH", "speed-up"], rows)
            + f"\n\nScaling: {counts[-1]} workers vs {counts[0]}: {speedup:.2f}x on {os.cpu_count()} cores "
            "(encoding is CPU-bound; the driver, Ray and the read tasks share the same cores).\n"
        )
        path = write_results("ray-scaling", record, body, "Distributed pack (Ray) scaling")
        print((path / "ray-scaling.md").read_text())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
