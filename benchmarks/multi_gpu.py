"""Pack one library across a host's GPUs through Ray: 1, 2, ... encode workers in one command.

Input: ``--clips`` replicated dev clips (cmu-cgspeed-120hz, each replica with distinct bytes as
``throughput.py`` makes them; synthetic 120 Hz clips when the dev data is absent), written to a
temporary folder. One local Ray cluster (all cores, the GPUs Warp sees) serves every run; each
run is a whole ``pack_distributed`` call (actor start, read tasks, encoding, shard writes, the
commit), timed wall-clock after a warm-up pack. The worker counts follow the machine:

* G >= 2 GPUs: 1, 2, 4, ... up to G GPU workers, one GPU each (``--clips`` default 2,000);
* one GPU: 1 worker, and 2 workers sharing it (``gpus_per_worker`` 0.5; default 200 clips);
* ``--device cpu`` / ``numpy`` or no GPU: 1 and 2 CPU workers (default 24 clips).

A local ``pack`` (no Ray) of the same files on the same device is the reference: every Ray
archive must hold its rows (all columns but shard, offset, packed_at) and coded bytes, or the
script exits 1. Per run it reports frames/s and MB/s of BVH, the speed-up over one worker and
the scaling efficiency (speed-up / workers), the busiest lane of the pipeline and the lanes'
busy seconds (``PackReport.timings``: "read" is the read tasks' parse time over the free CPUs,
"encode" an actor's encode + shard write time; an encode lane near the wall time means the
parse tasks kept the workers fed), each worker's GPU, and host RSS (the driver's peak, and the
peak sum over the Ray worker processes, sampled every 0.25 s).

A probe pack of 8 files estimates the run; past ``--deadline`` (default 540 s) fewer files are
packed, and the result says so.

    python benchmarks/multi_gpu.py                       # the GPUs found, default clip count
    python benchmarks/multi_gpu.py --clips 200           # a one-GPU run
    python benchmarks/multi_gpu.py --device cpu --clips 12 --out DIR     # CPU workers

Writes ``results/multi-gpu.{json,md}`` (``multi-gpu-cpu.*`` for CPU workers).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, cpu_name, cuda_available, md_table, peak_rss_mb, write_results  # noqa: E402
from throughput import base_inputs, write_replicas  # noqa: E402

from mocap_archive.archive import Archive, pack  # noqa: E402
from mocap_archive.archive.distributed import pack_distributed  # noqa: E402
from mocap_archive.archive.report import LANES  # noqa: E402

PLACE = ("shard", "offset", "packed_at")
TARGET_EFFICIENCY = 0.9


def content(root: Path) -> tuple[list[dict], dict[str, bytes]]:
    a = Archive.open(root)
    rows = [{k: v for k, v in r.items() if k not in PLACE} for r in a.index.to_pylist()]
    return rows, {cid: a.coded_bytes(cid) for cid in a.clip_ids}


class RssSampler:
    """Peak RSS (MB) of this process and the peak sum over Ray's worker processes (``ray::``)."""

    def __init__(self, period: float = 0.25) -> None:
        self.period, self.stop_at = period, threading.Event()
        self.driver = self.workers = 0.0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "RssSampler":
        self.thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop_at.set()
        self.thread.join()

    def _run(self) -> None:
        me = os.getpid()
        while not self.stop_at.wait(self.period):
            total = 0.0
            for pid in filter(str.isdigit, os.listdir("/proc")):
                try:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
                    if int(pid) != me and not cmd.startswith(b"ray::"):
                        continue
                    rss = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("VmRSS"))
                except (OSError, StopIteration):
                    continue
                mb = int(rss.split()[1]) / 1024.0
                if int(pid) == me:
                    self.driver = max(self.driver, mb)
                else:
                    total += mb
            self.workers = max(self.workers, total)


def gpu_names() -> list[str]:
    import warp as wp

    wp.init()
    return [f"cuda:{i} {wp.get_device(f'cuda:{i}').name}" for i in range(wp.get_cuda_device_count())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, help="BVH files to pack (default 2,000 / 200 / 24 for G>=2 GPUs / 1 GPU / CPU)")
    parser.add_argument("--device", choices=("cuda", "cpu", "numpy"), help="encoder device (default cuda when there is a GPU)")
    parser.add_argument("--workers", help="worker counts, comma-separated (default from the machine, see above)")
    parser.add_argument("--deadline", type=float, default=540.0, help="seconds for the whole run: fewer files past it")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    t_start = time.perf_counter()

    import warp as wp

    wp.config.quiet = True
    gpus = gpu_names() if args.device in (None, "cuda") and cuda_available() else []
    device = args.device or ("cuda" if gpus else "cpu")
    if device == "cuda" and not gpus:
        raise SystemExit("--device cuda, but Warp sees no GPU")
    on_gpus = device == "cuda"
    share = 0.5 if len(gpus) == 1 else 1.0
    if args.workers:
        counts = [int(w) for w in args.workers.split(",")]
    elif len(gpus) >= 2:
        counts = [w for w in (1, 2, 4, 8, 16) if w <= len(gpus)]
    else:
        counts = [1, 2]
    clips = args.clips or (2000 if len(gpus) >= 2 else 200 if gpus else 24)
    enc_device = None if device == "numpy" else device

    import ray

    tmp = Path(tempfile.mkdtemp(prefix="multi-gpu-"))
    note = ""
    try:
        inputs, source = base_inputs()
        files = write_replicas(inputs, clips, tmp / "bvh")
        bvh_mb = sum(p.stat().st_size for p in files) / 1e6
        print(f"{len(files)} files, {bvh_mb:.0f} MB of BVH; device {device}; GPUs {gpus or 'none'}; workers {counts}", flush=True)
        probe = files[: min(len(files), 8)]
        pack(probe, tmp / "warm-local", device=enc_device)  # compiles / loads the kernels
        t0 = time.perf_counter()
        pack(probe, tmp / "probe", device=enc_device)
        per_file = (time.perf_counter() - t0) / len(probe)
        # the local pack, then one run per worker count (w workers: ~1/w of it), plus Ray's starts
        estimate = per_file * len(files) * (1 + sum(1 / w for w in counts)) + 10 * (len(counts) + 1)
        left = args.deadline - (time.perf_counter() - t_start)
        if estimate > left:
            keep = max(len(probe), int(len(files) * (left - 10 * (len(counts) + 1)) / (estimate - 10 * (len(counts) + 1))))
            note = f"capped from {len(files)} to {keep} files: {len(files)} would take ~{estimate:.0f} s, past --deadline"
            files = files[:keep]
            bvh_mb = sum(p.stat().st_size for p in files) / 1e6
            print(note, flush=True)
        with RssSampler() as rss:
            t0 = time.perf_counter()
            local = pack(files, tmp / "local", device=enc_device)
            t_local = time.perf_counter() - t0
        reference = content(tmp / "local")
        frames = local.totals()["frames"]
        print(f"local pack: {t_local:.1f} s, {bvh_mb / t_local:.1f} MB/s, limited by {local.timings.limiting}", flush=True)
        shutil.rmtree(tmp / "local")

        t0 = time.perf_counter()
        ray.init(num_cpus=os.cpu_count(), num_gpus=len(gpus), include_dashboard=False, log_to_driver=False)
        t_init = time.perf_counter() - t0
        runs = [{"run": "local pack (no Ray)", "workers": 0, "seconds": t_local, "frames_per_s": frames / t_local,
                 "bvh_mb_per_s": bvh_mb / t_local, "limiting": local.timings.limiting, "lanes": local.timings.lanes,
                 "stages": local.timings.stages, "driver_rss_mb": rss.driver, "worker_rss_mb": 0.0, "identical": True,
                 "gpus": "-", "read_workers": local.timings.read_workers}]
        try:
            opts = {"use_gpus": on_gpus, "device": enc_device, "gpus_per_worker": share if on_gpus else 1.0}
            pack_distributed(files[:4], tmp / "warm", workers=max(counts), **opts)  # worker imports cached
            for w in counts:
                out = tmp / f"ray-{w}"
                with RssSampler() as rss:
                    t0 = time.perf_counter()
                    report = pack_distributed(files, out, workers=w, **opts)
                    t = time.perf_counter() - t0
                same = content(out) == reference and report.failed == local.failed
                shutil.rmtree(out)
                placed = sorted({(x.node[:8], x.gpu_ids) for x in report.workers})
                runs.append({
                    "run": f"pack_distributed, {w} worker(s)", "workers": w, "seconds": t, "frames_per_s": frames / t,
                    "bvh_mb_per_s": bvh_mb / t, "limiting": report.timings.limiting, "lanes": report.timings.lanes,
                    "stages": report.timings.stages, "driver_rss_mb": rss.driver, "worker_rss_mb": rss.workers,
                    "identical": same, "read_workers": report.timings.read_workers,
                    "gpus": ", ".join(f"GPU {','.join(g) or '-'}" for _, g in placed) if on_gpus else "-",
                    "encode_busy_share": report.timings.lanes.get("encode", 0.0) / t,
                })
                print(f"{w} workers: {t:.1f} s, {bvh_mb / t:.1f} MB/s, limited by {report.timings.limiting}, "
                      f"identical {same}", flush=True)
        finally:
            ray.shutdown()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    base = next(r for r in runs if r["workers"] == counts[0])
    for r in runs[1:]:
        r["speedup"] = r["frames_per_s"] / base["frames_per_s"]
        r["efficiency"] = r["speedup"] * counts[0] / r["workers"]
    if on_gpus:
        cards = "; ".join(gpus) + f", host {cpu_name()}"
        kind = f"{len(gpus)} GPU(s)" + (", 2 workers share the one GPU (gpus_per_worker 0.5)" if share < 1 else "")
    else:
        cards, kind = cpu_name(), "CPU workers (no GPU)"
    record = {
        "device": f"{cards}; Ray local cluster, {kind}; encoder device {device}",
        "input": source, "files": len(files), "frames": frames, "bvh_mb": round(bvh_mb, 1), "gpus": gpus,
        "worker_counts": counts, "gpus_per_worker": share if on_gpus else 0, "ray_version": ray.__version__,
        "ray_init_s": round(t_init, 2), "runs": runs, "driver_peak_rss_mb": peak_rss_mb(),
        "all_identical": all(r["identical"] for r in runs), "note": note,
    }
    lanes = lambda r: ", ".join(f"{k} {r['lanes'].get(k, 0.0):.1f}" for k in LANES)  # noqa: E731
    table = md_table(
        ["run", "workers", "GPUs", "seconds", "frames/s", "MB/s of BVH", "speed-up", "efficiency", "limited by",
         "lanes busy (s)", "encode busy share", "driver RSS MB", "Ray workers RSS MB", "same bytes as local"],
        [[r["run"], r["workers"] or "-", r["gpus"], r["seconds"], r["frames_per_s"], r["bvh_mb_per_s"],
          r.get("speedup", "-"), r.get("efficiency", "-"), r["limiting"], lanes(r), r.get("encode_busy_share", "-"),
          r["driver_rss_mb"], r["worker_rss_mb"], r["identical"]] for r in runs],
    )
    last = runs[-1]
    verdict = (f"{last['workers']} workers vs {counts[0]}: speed-up {last.get('speedup', 1):.2f}x, efficiency "
               f"{last.get('efficiency', 1):.2f} (target >= {TARGET_EFFICIENCY} per added GPU up to the host's parse "
               f"limit); the busiest lane at {last['workers']} workers: {last['limiting']}.")
    body = (
        f"- input: {source}; {len(files)} files, {frames} frames, {bvh_mb:.0f} MB of BVH" + (f" ({note})" if note else "") + "\n"
        f"- each time is a whole call after a warm-up (actors start anew per call); Ray start ({t_init:.1f} s) not "
        "included; the local pack runs the same device in this process\n"
        f"- lanes: read = the read tasks' read + parse seconds over the CPUs they get, encode = an encode actor's "
        "encode + shard write seconds, admit = the driver's decisions, commit = the index and manifest\n\n"
        f"{table}\n\n{verdict}\n"
    )
    name = "multi-gpu" if on_gpus else "multi-gpu-cpu"
    write_results(name, record, body, "Packing across GPUs (Ray): scaling with the worker count", args.out)
    print((args.out / f"{name}.md").read_text())
    if not record["all_identical"]:
        print("FAILED: an archive differs from the local pack's", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
