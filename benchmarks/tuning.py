"""The GPU pipeline's knobs, each swept side by side in one run, before a default changes.

- ``encode_batch(threads=N, max_frames=M)``: groups in flight on the device (default one);
- ``stages.code.DEVICE_CODED_WORKERS``: threads that assemble device-coded (ctx) clips;
- ``device_entropy.CTX_HOST_BELOW``: below it a batch's ctx lanes decode on the host, not the
  device (batches of 1 to 256 clips, world=False; on the CPU both columns run the same path);
- the read pool's start: time to the first parsed file with ``spawn`` (the pack's) and with a
  ``forkserver`` that has Warp and the parse kernel loaded once.

Input: the CMU dev clips replicated (``throughput.py``'s). Best of a few runs per setting.

    python benchmarks/tuning.py --device cuda --clips 1000
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import warp as wp
from _common import RESULTS, best_time, device_name, md_table, write_results
from throughput import base_clips, replicate, sync

from mocap_archive.archive.pipeline import ReadPool, read_source
from mocap_archive.archive.sources import SourceFile
from mocap_archive.codec import CodecSettings, Decoder, Encoder
from mocap_archive.codec import device_entropy
from mocap_archive.devdata import dev_bvh_files

code_stage = importlib.import_module("mocap_archive.codec.stages.code")  # the module, not its `code`

GROUPS = ((1, None), (2, None), (2, 4), (4, 8))  # (threads, groups the clips are cut into; None: one a thread)
BATCHES = (1, 4, 16, 64, 256)


def sweep_groups(enc: Encoder, clips: list, device: str) -> list[dict]:
    frames = sum(c.num_frames for c in clips)
    rows = []
    for threads, groups in GROUPS:
        max_frames = -(-frames // (groups or threads))
        t = best_time(lambda: (enc.encode_batch(clips, device=device, threads=threads, max_frames=max_frames),
                               sync(device)), repeats=2)
        rows.append({"threads": threads, "max_frames": max_frames, "seconds": t, "frames_per_s": frames / t})
        print(f"encode threads={threads} max_frames={max_frames}: {frames / t:.0f} frames/s", flush=True)
    return rows


def sweep_assembly(enc: Encoder, clips: list, device: str) -> list[dict]:
    frames = sum(c.num_frames for c in clips)
    rows = []
    for workers in (1, os.cpu_count() or 1):
        code_stage.DEVICE_CODED_WORKERS = workers
        t = best_time(lambda: (enc.encode_batch(clips, device=device), sync(device)), repeats=2)
        rows.append({"workers": workers, "seconds": t, "frames_per_s": frames / t})
        print(f"assembly workers={workers}: {frames / t:.0f} frames/s", flush=True)
    code_stage.DEVICE_CODED_WORKERS = 1
    return rows


def sweep_ctx_route(items: list, device: str) -> list[dict]:
    dec, rows, kept = Decoder(), [], device_entropy.CTX_HOST_BELOW
    for n in (n for n in BATCHES if n <= len(items)):
        row = {"clips": n}
        for route, below in (("device", 0), ("host", 1 << 62)):
            device_entropy.CTX_HOST_BELOW = below
            row[f"{route}_ms"] = 1e3 * best_time(
                lambda: (dec.decode_many(items[:n], device=device, world=False), sync(device)), repeats=3, warmup=1)
        device_entropy.CTX_HOST_BELOW = kept
        rows.append(row)
        print(f"ctx batch of {n}: device {row['device_ms']:.1f} ms, host {row['host_ms']:.1f} ms", flush=True)
    return rows


def _first_and_all(reads, t0: float) -> tuple[float, float]:
    """Seconds from ``t0`` (before the pool started) to the first and to the last of ``reads``."""
    it = iter(reads)
    next(it)
    first = time.perf_counter() - t0
    for _ in it:
        pass
    return first, time.perf_counter() - t0


def sweep_readers(workers: int) -> list[dict]:
    """The pack's own read pool (spawned processes, ``pipeline.ReadPool``) against readers forked
    from a forkserver that has Warp and the parse kernel loaded (``_reader_boot``)."""
    files = dev_bvh_files("cmu-cgspeed-120hz")
    sources = [SourceFile(files[i % len(files)], str(i)) for i in range(2 * workers)]
    sizes = [s.path.stat().st_size for s in sources]
    rows = []
    t0 = time.perf_counter()
    pool = ReadPool(sources, sizes, workers, processes=True)
    try:
        first, whole = _first_and_all(pool, t0)
    finally:
        pool.close()
    rows.append({"start": "spawn (ReadPool)", "workers": workers, "first_s": first, "all_s": whole})
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # the forkserver imports _reader_boot from here
    ctx = get_context("forkserver")
    ctx.set_forkserver_preload(["_reader_boot"])
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=ctx) as forked:
        jobs = [forked.submit(read_source, i, s) for i, s in enumerate(sources)]
        first, whole = _first_and_all((j.result() for j in jobs), t0)
    rows.append({"start": "forkserver, Warp preloaded", "workers": workers, "first_s": first, "all_s": whole})
    for r in rows:
        print(f"readers {r['start']}: first file after {r['first_s']:.2f} s", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--clips", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    base, source = base_clips()
    clips = replicate(base, args.clips)
    enc = Encoder(CodecSettings(coder="ctx"))
    enc.encode_batch(base[:2], device=args.device)  # kernels loaded
    res = {"input": source, "clips": args.clips, "frames": sum(c.num_frames for c in clips)}
    res["groups"] = sweep_groups(enc, clips, args.device)
    res["assembly"] = sweep_assembly(enc, clips, args.device)
    coded = enc.encode_batch(clips[: max(BATCHES)], device=args.device)  # at most --clips
    res["ctx_route"] = sweep_ctx_route([(e.data, c.skeleton) for e, c in zip(coded, clips)], args.device)
    res["readers"] = sweep_readers(os.cpu_count() or 1)
    body = [f"Input: {source}, {args.clips} clips ({res['frames']} frames), ctx coder, best of 2-3 runs a setting.", "",
            "Encode, groups in flight (`encode_batch(threads=, max_frames=)`):", "",
            md_table(["threads", "max frames a group", "seconds", "frames/s"],
                     [[r["threads"], r["max_frames"], round(r["seconds"], 3), round(r["frames_per_s"])] for r in res["groups"]]),
            "", "Encode, threads assembling device-coded clips (`DEVICE_CODED_WORKERS`):", "",
            md_table(["workers", "seconds", "frames/s"],
                     [[r["workers"], round(r["seconds"], 3), round(r["frames_per_s"])] for r in res["assembly"]]),
            "", "Decode of small ctx batches (`world=False`), lanes on the device or on the host (`CTX_HOST_BELOW`):", "",
            md_table(["clips", "device ms", "host ms"],
                     [[r["clips"], round(r["device_ms"], 2), round(r["host_ms"], 2)] for r in res["ctx_route"]]),
            "", "Read pool start (time to the first parsed file):", "",
            md_table(["start", "workers", "first file s", "all files s"],
                     [[r["start"], r["workers"], round(r["first_s"], 2), round(r["all_s"], 2)] for r in res["readers"]])]
    name = f"tuning-{args.device.split(':')[0]}"
    write_results(name, {"device": device_name(args.device), **res}, "\n".join(body),
                  f"GPU pipeline knobs ({device_name(args.device)})", args.out)
    print((args.out / f"{name}.md").read_text())


if __name__ == "__main__":
    main()
