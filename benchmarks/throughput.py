"""Stage-by-stage throughput: BVH parse, FK, encode, entropy coding, shard write, end-to-end
pack, decode by id and batch decode, for the numpy reference, Warp on the CPU and (with
``--device cuda``) Warp on CUDA, all in one run.

Batches replicate the cmu-cgspeed-120hz dev clips (synthetic 120 Hz clips when the dev data is
absent) to each of ``--counts``; packing needs distinct files, so each replica drops a few
frames at its ends. Warp is warmed up (first launches compile) on a one-clip batch before each
timed run. Runs that would pass ``--stage-budget`` seconds (estimated from the previous count)
or the ``--deadline`` are skipped and their rate extrapolated per clip; the numpy reference
encoder runs at most ``--numpy-max`` clips. Targets are reported, never asserted.

Needs only numpy, warp, pyarrow and zstandard, with PYTHONPATH at the repository:

    PYTHONPATH=. python benchmarks/throughput.py --device cpu --counts 10,100 [--out DIR]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import shutil
import tempfile
import time
from pathlib import Path

from _common import (RESULTS, cuda_available, device_name, md_table, peak_rss_mb, relative_path, results_name,
                     write_results)

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from mocap_archive.archive import Archive, pack  # noqa: E402
from mocap_archive.archive.report import LANES  # noqa: E402
from mocap_archive.archive.shards import ShardWriter  # noqa: E402
from mocap_archive.bvh import parse_bvh_text, write_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, Decoder, Encoder  # noqa: E402
from mocap_archive.codec.settings import RDOQ  # noqa: E402
from mocap_archive.codec.entropy import DEFAULT_CODER, coder_names, get_coder  # noqa: E402
from mocap_archive.devdata import dev_bvh_files  # noqa: E402
from mocap_archive.kernels.batch import ClipBatch  # noqa: E402
from mocap_archive.kernels.fk import fk, fk_numpy  # noqa: E402
from mocap_archive.synthetic import synthetic_humanoid  # noqa: E402

#: issue 11: warp-cuda whole encode of >= 1,000 CMU clips; warp-cpu on the 2-core CPU machine: 10x
#: the 3,114 frames/s it ran at when the issue was filed
TARGET_CUDA_ENCODE_FPS = 1e6
TARGET_CUDA_ENCODE_CLIPS = 1000
TARGET_CPU_ENCODE_FPS = 31_140.0
TARGET_DECODE_P50_MS = 2.0
TARGET_DECODE_P99_MS = 4.0
TARGET_GPU_DECODE_FPS = 20e6


class Clock:
    """Global deadline plus per-stage budget: decides whether a run of ``n`` clips may start."""

    def __init__(self, deadline_s: float, stage_budget_s: float) -> None:
        self.end = time.perf_counter() + deadline_s
        self.budget = stage_budget_s

    def allows(self, per_clip_s: float | None, n: int) -> tuple[bool, str]:
        if per_clip_s is None:
            return True, ""
        est = per_clip_s * n
        left = self.end - time.perf_counter()
        if est > self.budget:
            return False, f"skipped: estimated {est:.0f} s > stage budget {self.budget:.0f} s"
        if est > left:
            return False, f"skipped: estimated {est:.0f} s > {left:.0f} s left before the deadline"
        return True, ""


def base_inputs() -> tuple[list[tuple[str, bytes]], str]:
    files = dev_bvh_files("cmu-cgspeed-120hz")
    if files:
        return [(relative_path(p), p.read_bytes()) for p in files], "dev cmu-cgspeed-120hz (replicated)"
    clips = [synthetic_humanoid(seed=s, frames=2000, fps=120.0) for s in range(4)]
    return [(c.source, write_bvh(c, None).encode()) for c in clips], "synthetic 120 Hz, 2000 frames (dev data absent)"


def base_clips() -> tuple[list, str]:
    """:func:`base_inputs` parsed, and where they come from."""
    inputs, source = base_inputs()
    return [parse_bvh_text(d, n) for n, d in inputs], source


def variant(data: bytes, k: int) -> bytes:
    """The BVH with ``k % 50`` frames dropped at the start and ``k // 50 % 50`` at the end:
    distinct bytes, so packing does not see duplicates."""
    head, sep, body = data.replace(b"\r\n", b"\n").partition(b"Frame Time:")
    time_line, _, rows = body.partition(b"\n")
    lines = rows.rstrip(b"\n").split(b"\n")
    a, b = k % 50, (k // 50) % 50
    lines = lines[a : len(lines) - b] if len(lines) > a + b + 1 else lines
    pre, _, _ = head.rpartition(b"Frames:")
    return pre + b"Frames: %d\n" % len(lines) + sep + time_line + b"\n" + b"\n".join(lines) + b"\n"


def replicate(items: list, n: int) -> list:
    return [items[i % len(items)] for i in range(n)]


def sync(device: str) -> None:
    if device != "numpy":
        wp.synchronize_device(device)


def top_profile(fn, entries: int = 12, repeats: int = 1) -> list[str]:
    """The functions with the most self time over ``repeats`` calls of ``fn`` (cProfile), as
    lines 'share of all self time, ms per call, function': what a missed target spends on."""
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        fn()
    prof.disable()
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (calls, ncalls, tottime, cumtime, callers)
    total = sum(v[2] for v in stats.values()) or 1.0
    top = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)[:entries]
    return [f"{100 * v[2] / total:5.1f} %  {1e3 * v[2] / repeats:8.3f} ms  {Path(k[0]).name}:{k[1]}({k[2]})"
            for k, v in top]


def stage_parse(inputs) -> dict:
    total = sum(len(d) for _, d in inputs)
    t = min(_timed(lambda: [parse_bvh_text(d, n) for n, d in inputs]) for _ in range(3))
    frames = sum(parse_bvh_text(d, n).num_frames for n, d in inputs[:1])
    return {"mb": total / 1e6, "seconds": t, "mb_per_s": total / 1e6 / t, "files": len(inputs),
            "note": f"whole BVH files, best of 3 (first file {frames} frames)"}


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def stage_fk(clips, counts, backends, clock) -> list[dict]:
    rows = []
    for backend in backends:
        per_clip = None
        if backend != "numpy":
            b1 = ClipBatch.from_clips(clips[:1]).to_device(backend, np.float32)
            fk(b1)
            sync(backend)
        for n in counts:
            batch_clips = replicate(clips, n)
            frames = sum(c.num_frames for c in batch_clips)
            ok, why = clock.allows(per_clip, n)
            row = {"backend": backend, "clips": n, "frames": frames}
            if not ok:
                rows.append({**row, "note": why, "frames_per_s": frames / (per_clip * n), "extrapolated": True})
                continue
            if backend == "numpy":
                local = [(c.skeleton.parents, c.local_rotations(), c.local_translations()) for c in batch_clips]
                t = _timed(lambda: [fk_numpy(*x) for x in local])
                rows.append({**row, "seconds": t, "frames_per_s": frames / t, "note": "fk_numpy per clip, float64"})
            else:
                host = ClipBatch.from_clips(batch_clips)
                t0 = time.perf_counter()
                dev = host.to_device(backend, np.float32)
                sync(backend)
                t_up = time.perf_counter() - t0
                fk(dev)  # second run is the timed one
                sync(backend)
                t = _timed(lambda: (fk(dev), sync(backend)))
                rows.append({**row, "seconds": t, "frames_per_s": frames / t, "upload_s": t_up,
                             "frames_per_s_with_upload": frames / (t + t_up), "note": "one launch, float32, second run"})
                del dev, host
            per_clip = rows[-1]["seconds"] / n
    return rows


def stage_encode(clips, counts, backends, settings, numpy_max, clock) -> list[dict]:
    rows = []
    enc = Encoder(settings)
    for backend in backends:
        per_clip = None
        if backend != "numpy":
            enc.encode_batch(clips[:1], device=backend)  # warm-up: compiles / loads the kernels
        for n in counts:
            batch_clips = replicate(clips, n)
            frames = sum(c.num_frames for c in batch_clips)
            row = {"backend": backend, "clips": n, "frames": frames}
            if backend == "numpy" and n > numpy_max:
                if per_clip is None:
                    sub = clips[:numpy_max]
                    t = _timed(lambda: enc.encode_batch(sub, device=None))
                    per_frame = t / sum(c.num_frames for c in sub)
                    per_clip = t / len(sub)
                    rows.append({"backend": backend, "clips": len(sub), "frames": sum(c.num_frames for c in sub),
                                 "seconds": t, "frames_per_s": 1 / per_frame, "note": "measured (numpy cap)"})
                rows.append({**row, "frames_per_s": rows[-1]["frames_per_s"], "extrapolated": True,
                             "note": f"numpy reference capped at {numpy_max} clips: per-clip rate extrapolated"})
                continue
            ok, why = clock.allows(per_clip, n)
            if not ok:
                rows.append({**row, "note": why, "frames_per_s": frames / (per_clip * n), "extrapolated": True})
                continue
            device = None if backend == "numpy" else backend
            # Warp backends: as for batch decode, the rate of a second call of the same size (a
            # pack runs batch after batch); the first, which also grows the buffers, beside it
            first = _timed(lambda: enc.encode_batch(batch_clips, device=device)) if device else None
            t = _timed(lambda: enc.encode_batch(batch_clips, device=device))
            rows.append({**row, "seconds": t, "frames_per_s": frames / t, "clips_per_s": n / t, "first_call_s": first})
            per_clip = (t + (first or 0.0)) / n
    return rows


def stage_entropy(clips, settings) -> dict:
    """zstd coder on the residual streams the encoder produced (MB counted as int16 values)."""
    from mocap_archive.codec.stages import analyse, plan, predict, search_gains

    coder = get_coder(settings.coder, **({"level": settings.zstd_level} if settings.coder == "zstd" else {}))
    s = settings.with_(gain_search=False)
    predicted = predict(search_gains(plan(analyse(clips), s, "local"), s), s)
    streams_all = [np.concatenate([r for _, r in predicted.clip_streams(c, block)])  # segments one after the other
                   for c, block in enumerate(predicted.host_residuals())]
    values = sum(s.size for st in streams_all for s in st)
    coded = [coder.encode(st) for st in streams_all]
    t_enc = min(_timed(lambda: [coder.encode(st) for st in streams_all]) for _ in range(2))
    lengths = [[len(s) for s in st] for st in streams_all]
    t_dec = min(_timed(lambda: [coder.decode(b, ln) for b, ln in zip(coded, lengths)]) for _ in range(2))
    mb = values * 2 / 1e6
    return {"coder": f"{settings.coder}-{settings.zstd_level}" if settings.coder == "zstd" else settings.coder,
            "values": values, "mb_int16": mb, "encode_mb_per_s": mb / t_enc, "decode_mb_per_s": mb / t_dec,
            "bits_per_value": 8 * sum(map(len, coded)) / values,
            "note": "residuals of the local form at eps (gain 1), one clip per call; MB = values x 2 bytes"}


def stage_shards(coded: list[bytes], counts, tmp: Path) -> list[dict]:
    rows = []
    for n in counts:
        data = replicate(coded, n)
        root = tmp / f"shards-{n}"
        root.mkdir()

        def write():
            with ShardWriter(root, 1) as w:
                for d in data:
                    w.write(d)

        t = _timed(write)
        mb = sum(map(len, data)) / 1e6
        rows.append({"clips": n, "mb": mb, "seconds": t, "mb_per_s": mb / t, "note": "incl. fsync"})
        shutil.rmtree(root)
    return rows


PACK_STAGES = ("first_read", "read", "parse", "analyse", "plan", "search", "predict", "code", "encode", "write", "commit")
TARGET_PACK_MB_S = 500.0


def write_replicas(inputs: list[tuple[str, bytes]], count: int, folder: Path) -> list[Path]:
    """``count`` BVH files in ``folder`` replicating ``inputs``, each replica's bytes distinct
    (:func:`variant`), so a pack sees no duplicates."""
    folder.mkdir(parents=True)
    files = []
    for i in range(count):
        name, data = inputs[i % len(inputs)]
        path = folder / f"{i:05d}_{Path(name).stem}.bvh"
        path.write_bytes(variant(data, i // len(inputs)))
        files.append(path)
    return files


def stage_pack(inputs, counts, backends, settings, clock, tmp: Path, pack_max: int,
               readers: str = "auto", numpy_max: int = 10) -> tuple[list[dict], Path | None]:
    """``pack`` of up to ``pack_max`` distinct BVH files per backend and count, with the
    pipeline's own stage seconds and busiest lane (``PackReport.timings``); ``readers``: the
    read pool ("auto": pack's own choice, "threads", "processes"). The numpy reference packs
    at most ``numpy_max`` files; larger counts take its per-file rate (a second a file: on the
    GPU machine 100 files took a third of the run's deadline)."""
    read_processes = {"auto": None, "threads": False, "processes": True}[readers]
    rows, keep = [], None
    files = write_replicas(inputs, min(max(counts), pack_max), tmp / "bvh")
    for backend in backends:
        per_clip = None
        cap = min(pack_max, numpy_max) if backend == "numpy" else pack_max
        # the numpy reference measures the capped count first, then extrapolates past it
        runs = sorted({min(n, cap) for n in counts} | set(counts)) if backend == "numpy" else counts
        for n in runs:
            n_eff = min(n, pack_max)
            sub = files[:n_eff]
            mb = sum(p.stat().st_size for p in sub) / 1e6
            row = {"backend": backend, "clips": n_eff, "bvh_mb": mb}
            if n_eff < n:
                row["note"] = f"capped at --pack-max {pack_max}"
            if n_eff > cap:
                if per_clip is not None:
                    rows.append({**row, "note": f"numpy reference capped at {cap} files: per-file rate extrapolated",
                                 "clips_per_s": 1 / per_clip, "extrapolated": True})
                continue
            ok, why = clock.allows(per_clip, n_eff)
            if not ok or (rows and rows[-1]["backend"] == backend and rows[-1]["clips"] == n_eff):
                if not ok:
                    rows.append({**row, "note": why, "clips_per_s": 1 / per_clip, "extrapolated": True})
                continue
            out = tmp / f"arch-{backend}-{n_eff}"
            t0 = time.perf_counter()
            report = pack(sub, out, settings=settings, device=None if backend == "numpy" else backend,
                          read_processes=read_processes)
            t = time.perf_counter() - t0
            tm = report.timings
            frames = report.totals()["frames"]
            rows.append({**row, "packed": len(report.packed), "failed": len(report.failed), "seconds": t,
                         "clips_per_s": n_eff / t, "bvh_mb_per_s": mb / t, "frames_per_s": frames / t,
                         "read_workers": tm.read_workers, "read_pool": tm.read_pool, "stages": tm.stages, "lanes": tm.lanes,
                         "limiting": tm.limiting})
            print(f"pack {backend} {n_eff} files: {mb / t:.1f} MB/s, limited by {tm.limiting}", flush=True)
            per_clip = t / n_eff
            if keep is None or backend != "numpy":
                if keep is not None and keep != out:
                    shutil.rmtree(keep, ignore_errors=True)
                keep = out
            elif out != keep:
                shutil.rmtree(out, ignore_errors=True)
    return rows, keep


def _latency(fn, decodes: int) -> dict:
    fn()  # warm (skeleton, layout, tables, kernels)
    lat = []
    for _ in range(decodes):
        t0 = time.perf_counter()
        fn()
        lat.append(time.perf_counter() - t0)
    ms = np.array(lat) * 1e3
    return {"decodes": decodes, "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "min_ms": float(ms.min())}


def _decode_bytes(frames: int, joints: int, streams: int, world: bool) -> int:
    """Memory a batch decode holds: outputs (4 or 2 sample arrays) + the values buffer + symbols."""
    return frames * (joints * (112 if world else 56) + streams * 9)


def stage_decode(archive_dir: Path, decodes: int, backends: list[str], counts: list[int], clock: Clock) -> dict:
    """Decode by id (p50/p99 a device) and batch decode of replicated clips from coded bytes
    already in host memory (frames/s a device), with self-time profiles."""
    arc = Archive.open(archive_dir)
    ids = arc.clip_ids
    frames = {cid: arc.row(cid)["frames"] for cid in ids}
    target = min(ids, key=lambda c: abs(frames[c] - 2000))
    sk = arc.skeleton(arc.row(target)["skeleton_id"])
    by_id = [{"device": "cpu", "call": "Archive.decode (host arrays)", **_latency(lambda: arc.decode(target), decodes)}]
    # the machine's yardstick: VMs of one kind ran this benchmark 3-5x apart on different days,
    # so a figure is read against the numpy reference's decode of the same bytes in the same run
    data, numpy_decoder = arc.coded_bytes(target), Decoder(use_kernels=False)
    by_id.append({"device": "cpu", "call": "numpy reference: Decoder(use_kernels=False).decode of the same bytes",
                  "reference": True, **_latency(lambda: numpy_decoder.decode(data, sk), max(5, decodes // 20))})
    if "cuda" in backends:
        by_id.append({"device": "cuda", "call": "Archive.decode_many([id], device='cuda', world=False) + sync",
                      **_latency(lambda: (arc.decode_many([target], device="cuda", world=False), sync("cuda")), decodes)})
    items = [(arc.coded_bytes(cid), arc.skeleton(arc.row(cid)["skeleton_id"])) for cid in ids]
    probe = Decoder()
    coded = [probe.parse(*it) for it in items]
    t_parse = min(_timed(lambda: [probe.parse(*it) for it in items]) for _ in range(3))
    segments = [c.segment(j) for c in coded for j in range(c.num_segments)]
    t_zstd = min(_timed(lambda: [s.coder.decode(s.payload, [s.frames - 1] * s.num_streams) for s in segments])
                 for _ in range(3))
    host = {"parse_us_per_clip": 1e6 * t_parse / len(items), "zstd_us_per_clip": 1e6 * t_zstd / len(items)}
    streams = max(c.num_streams for c in coded)
    rows, profile = [], None
    for backend in backends:
        dec = Decoder(use_kernels=backend != "numpy")
        dev = "cpu" if backend == "numpy" else backend
        budget = 4 << 30 if dev == "cpu" else int(0.5 * (wp.get_device(dev).total_memory or 0))
        per_clip = None
        for n in counts[:1] if backend == "numpy" else counts:
            batch = replicate(items, n)
            nframes = sum(c.frames for c in replicate(coded, n))
            row = {"backend": backend, "clips": n, "frames": nframes}
            need = _decode_bytes(nframes, sk.num_joints, streams, True)
            ok, why = clock.allows(per_clip, n)
            if need > budget:
                ok, why = False, f"skipped: needs about {need / 2**30:.1f} GiB, over {budget / 2**30:.1f} GiB"
            if not ok:
                rows.append({**row, "note": why})
                continue
            dec.decode_many(batch[:1], device=dev)  # warm
            sync(dev)
            # the first call at a size also pays for memory the process has not touched yet (the
            # decoder's buffers growing, the OS faulting in the outputs: on the 2-core VM a first
            # 1.2 GB took 2 s); a training loop decodes batch after batch, so the repeat is the rate
            first = _timed(lambda: (dec.decode_many(batch, device=dev, world=True, checked=True), sync(dev)))
            t = _timed(lambda: (dec.decode_many(batch, device=dev, world=True, checked=True), sync(dev)))
            rows.append({**row, "seconds": t, "frames_per_s": nframes / t, "first_call_s": first,
                         "note": "numpy reference" if backend == "numpy" else "world=True, bytes in host memory"})
            per_clip = (first + t) / n
        if backend == "cuda":
            done = [r for r in rows if r["backend"] == "cuda" and "seconds" in r]
            if done:
                batch = replicate(items, done[-1]["clips"])
                profile = {"clips": done[-1]["clips"], "top": top_profile(
                    lambda: (dec.decode_many(batch, device="cuda", world=True, checked=True), sync("cuda")))}
    return {"clip": target, "frames": frames[target], "joints": sk.num_joints, "by_id": by_id, "batch": rows,
            "host": host, "profile": top_profile(lambda: arc.decode(target), repeats=20), "batch_profile": profile}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--counts", default="10,100,1000,10000")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--numpy-max", type=int, default=3, help="clips the numpy reference encoder runs")
    parser.add_argument("--pack-max", type=int, default=20, help="most BVH files packed end to end")
    parser.add_argument("--numpy-pack-max", type=int, default=10, help="most BVH files the numpy reference packs")
    parser.add_argument("--pack-readers", choices=("auto", "threads", "processes"), default="auto",
                        help="the end-to-end pack's read pool (auto: pack's own choice by cores and size)")
    parser.add_argument("--stage-budget", type=float, default=90.0, help="seconds one timed run may take")
    parser.add_argument("--deadline", type=float, default=270.0, help="seconds for the whole run")
    parser.add_argument("--decodes", type=int, default=200)
    parser.add_argument("--skip-cpu", action="store_true",
                        help="leave the warp-cpu rows out (on the GPU machine: its time goes to the card's rows)")
    parser.add_argument("--coder", choices=coder_names(), default=DEFAULT_CODER,
                        help="entropy coder; a non-default one writes throughput-DEVICE-CODER.*")
    parser.add_argument("--rdoq", choices=RDOQ, default="off",
                        help="RDO quantisation (CodecSettings.rdoq); other than off adds -rdoq to the name")
    args = parser.parse_args()
    counts = sorted(int(x) for x in args.counts.split(","))
    clock = Clock(args.deadline, args.stage_budget)
    t_start = time.perf_counter()
    wp.config.quiet = True
    wp.init()
    backends = ["numpy", "cpu"]
    cuda_note = ""
    if args.device == "cuda":
        if cuda_available():
            backends = ["numpy", "cuda"] if args.skip_cpu else ["numpy", "cpu", "cuda"]
        else:
            cuda_note = "CUDA requested but not available: numpy and warp-cpu only"
    settings = CodecSettings(coder=args.coder, rdoq=args.rdoq)
    inputs, source = base_inputs()
    clips = [parse_bvh_text(d, n) for n, d in inputs]
    print(f"inputs: {source}, {len(clips)} base clips; backends {backends}", flush=True)
    res: dict = {"input": source, "backends": backends, "counts": counts, "settings": settings.to_dict(),
                 "base_clips": [{"clip": n, "frames": c.num_frames, "joints": c.skeleton.num_joints}
                                for (n, _), c in zip(inputs, clips)]}
    res["parse"] = stage_parse(inputs)
    print("parse", round(res["parse"]["mb_per_s"], 1), "MB/s", flush=True)
    res["fk"] = stage_fk(clips, counts, backends, clock)
    print("fk done", flush=True)
    res["encode"] = stage_encode(clips, counts, backends, settings, args.numpy_max, clock)
    print("encode done", flush=True)
    res["entropy"] = stage_entropy(clips[:2], settings)
    coded = [e.data for e in Encoder(settings).encode_batch(clips, device=backends[-1])]
    tmp = Path(tempfile.mkdtemp(prefix="mocap-throughput-"))
    try:
        res["shards"] = stage_shards(coded, counts, tmp)
        res["pack"], arch = stage_pack(inputs, counts, backends, settings, clock, tmp, args.pack_max, args.pack_readers,
                                         args.numpy_pack_max)
        print("pack done", flush=True)
        res["decode"] = stage_decode(arch, args.decodes, backends, counts, clock) if arch else None
        pack_dev = backends[-1]
        n_prof = min(len(inputs), 3)
        res["pack_profile"] = {"backend": pack_dev, "clips": n_prof, "top": top_profile(
            lambda: pack(sorted((tmp / "bvh").iterdir())[:n_prof], tmp / "prof", settings=settings,
                         device=None if pack_dev == "numpy" else pack_dev))}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res["peak_rss_mb"] = peak_rss_mb()
    res["run_seconds"] = time.perf_counter() - t_start
    res["targets"] = targets(res, backends)
    devices = {b: ("numpy reference on " + device_name("cpu") if b == "numpy" else f"warp-{b}: {device_name(b)}")
               for b in backends}
    res["devices"] = devices
    name = results_name(f"throughput-{args.device}", args.coder, "" if args.rdoq == "off" else "rdoq")
    write_results(name, {"device": "; ".join(devices.values()), **res}, render(res, cuda_note),
                  f"Throughput ({', '.join(backends)})", args.out)
    print((args.out / f"{name}.md").read_text())


def _best(rows, backend, key="frames_per_s"):
    got = [r for r in rows if r["backend"] == backend and not r.get("extrapolated")]
    return max(got, key=lambda r: r[key]) if got else None


def targets(res: dict, backends: list[str]) -> list[dict]:
    out = []
    ref = _best(res["encode"], "numpy")
    dev = backends[-1]
    measured = [r for r in res["encode"] if r["backend"] == dev and not r.get("extrapolated")]
    # CUDA's target is on the largest batch; the CPU's on its best rate
    best = max(measured, key=lambda r: r["clips"] if dev == "cuda" else r["frames_per_s"], default=None)
    if ref and best and dev != "numpy":
        fps = best["frames_per_s"]
        x = fps / ref["frames_per_s"]
        if dev == "cuda":
            goal, enough = TARGET_CUDA_ENCODE_FPS, best["clips"] >= TARGET_CUDA_ENCODE_CLIPS
            fk = [r for r in res["fk"] if r["backend"] == dev and r["clips"] == best["clips"]]
            reach = f"; FK kernel of the same clips {fk[0]['frames_per_s'] / 1e6:.1f} M frames/s" if fk else ""
            what = f"warp-cuda encode >= {goal / 1e6:.0f} M frames/s ({TARGET_CUDA_ENCODE_CLIPS:,} CMU clips)"
        else:
            goal, enough, reach = TARGET_CPU_ENCODE_FPS, True, ""
            what = f"warp-{dev} encode >= {goal:,.0f} frames/s (2-core CPU machine)"
        met = fps >= goal and enough
        out.append({"target": what,
                    "measured": f"{fps:,.0f} frames/s ({best['clips']} clips) = {x:.1f}x the numpy reference's "
                                f"{ref['frames_per_s']:,.0f} frames/s in this run{reach}",
                    "met": met,
                    "gap": None if met else (f"{goal / fps:.2f}x short" if fps < goal
                                             else f"fewer than {TARGET_CUDA_ENCODE_CLIPS:,} clips: raise --counts")})
    packs = [r for r in res["pack"] if r["backend"] == dev and not r.get("extrapolated")]
    if packs:
        r = max(packs, key=lambda r: r["clips"])
        bound = r["limiting"] in ("read", "write")
        lanes = ", ".join(f"{k} {v:.1f} s" for k, v in sorted(r["lanes"].items(), key=lambda kv: -kv[1]))
        out.append({"target": f"end-to-end pack ({dev}) parse- or disk-bound (busiest lane read or write)",
                    "measured": f"{r['clips']} files, {r['bvh_mb_per_s']:.1f} MB/s of BVH in {r['seconds']:.1f} s; lanes busy: {lanes}",
                    "met": bound, "gap": None if bound else f"the {r['limiting']} lane limits it"})
        if dev == "cuda":
            fast = r["bvh_mb_per_s"] >= TARGET_PACK_MB_S
            out.append({"target": f"end-to-end pack (cuda, >= 1,000 files) >= {TARGET_PACK_MB_S:.0f} MB/s of BVH",
                        "measured": f"{r['bvh_mb_per_s']:.1f} MB/s over {r['clips']} files ({r['read_workers']} "
                                    f"{r['read_pool']} reading, {r['stages'].get('first_read', 0):.1f} s to the first file)",
                        "met": fast and r["clips"] >= 1000,
                        "gap": None if fast and r["clips"] >= 1000 else
                        (f"{TARGET_PACK_MB_S / r['bvh_mb_per_s']:.1f}x short; limited by {r['limiting']}" if not fast
                         else "fewer than 1,000 files: raise --pack-max")})
    if res.get("decode"):
        d = res["decode"]
        cpu = d["by_id"][0]
        met = cpu["p50_ms"] < TARGET_DECODE_P50_MS and cpu["p99_ms"] < TARGET_DECODE_P99_MS
        out.append({"target": f"decode by id < {TARGET_DECODE_P50_MS} ms p50, < {TARGET_DECODE_P99_MS} ms p99 on the CPU",
                    "measured": f"p50 {cpu['p50_ms']:.2f} ms, p99 {cpu['p99_ms']:.2f} ms ({d['frames']} frames, {d['joints']} joints)"
                                + "".join(f"; the numpy reference's p50 in this run {r['p50_ms']:.1f} ms ({r['p50_ms'] / cpu['p50_ms']:.1f}x)"
                                          for r in d["by_id"] if r.get("reference")),
                    "met": met,
                    "gap": None if met else
                    f"p50 {cpu['p50_ms'] / TARGET_DECODE_P50_MS:.1f}x, p99 {cpu['p99_ms'] / TARGET_DECODE_P99_MS:.1f}x the "
                    "targets; most self time: " + "; ".join(line.split("%", 1)[1].strip() for line in d["profile"][:3])})
        gpu = [r for r in d["batch"] if r["backend"] == "cuda" and "frames_per_s" in r]
        if gpu:
            best = max(gpu, key=lambda r: r["clips"])
            fps = best["frames_per_s"]
            out.append({"target": f"batch decode on cuda >= {TARGET_GPU_DECODE_FPS / 1e6:.0f} M frames/s (1,000 CMU clips, "
                                  "from bytes in host memory)",
                        "measured": f"{fps / 1e6:.2f} M frames/s ({best['clips']} clips, {best['frames']} frames)",
                        "met": fps >= TARGET_GPU_DECODE_FPS,
                        "gap": None if fps >= TARGET_GPU_DECODE_FPS else f"{TARGET_GPU_DECODE_FPS / fps:.1f}x short"})
    return out


def render(res: dict, cuda_note: str) -> str:
    f = lambda v: "-" if v is None else v  # noqa: E731
    md = [f"Input: {res['input']}; codec settings: representation {res['settings']['representation']}, predictor "
          f"{res['settings']['predictor']}, eps {res['settings']['error_bound']}, {res['settings']['coder']}; run "
          f"{res['run_seconds']:.0f} s; peak RSS {res['peak_rss_mb']:.0f} MB. Rows marked *extrapolated* were not run "
          "(numpy cap, stage budget or deadline): their rate is the per-clip rate of the last measured count. Warp rows "
          "are timed after a warm-up launch.", ""]
    if cuda_note:
        md += [f"**{cuda_note}**", ""]
    for k, v in res["devices"].items():
        md.append(f"- {k}: {v}")
    md += ["", "## Targets (reported, not asserted)", "",
           md_table(["target", "measured", "met", "gap"], [[t["target"], t["measured"], t["met"], f(t["gap"])] for t in res["targets"]]),
           "", f"## BVH parse: {res['parse']['mb_per_s']:.1f} MB/s ({res['parse']['note']}, {res['parse']['mb']:.1f} MB)", "",
           "## FK (frames/s)", "",
           md_table(["backend", "clips", "frames", "frames/s", "frames/s incl. upload", "note"],
                    [[r["backend"], r["clips"], r["frames"], r["frames_per_s"], f(r.get("frames_per_s_with_upload")),
                      ("extrapolated; " if r.get("extrapolated") else "") + r.get("note", "")] for r in res["fk"]]),
           "", "## Encode (frames/s, whole encoder: analysis, gain search, predictors, entropy coding)", "",
           "Warp rows: the rate of a second call of the same size; the first call's time beside it (it also grows "
           "the buffers and touches their memory for the first time).", "",
           md_table(["backend", "clips", "frames", "seconds", "frames/s", "first call s", "note"],
                    [[r["backend"], r["clips"], r["frames"], f(r.get("seconds")), r["frames_per_s"], f(r.get("first_call_s")),
                      ("extrapolated; " if r.get("extrapolated") else "") + r.get("note", "")] for r in res["encode"]]),
           "", f"## Entropy coding ({res['entropy']['coder']}): encode {res['entropy']['encode_mb_per_s']:.2f} MB/s, "
           f"decode {res['entropy']['decode_mb_per_s']:.1f} MB/s, {res['entropy']['bits_per_value']:.2f} bits/value "
           f"({res['entropy']['note']})", "",
           "## Shard write", "", md_table(["clips", "MB", "MB/s", "note"],
                                          [[r["clips"], r["mb"], r["mb_per_s"], r["note"]] for r in res["shards"]]),
           "", "## End-to-end pack (BVH files -> archive)", "",
           md_table(["backend", "clips", "packed", "BVH MB", "seconds", "clips/s", "BVH MB/s", "frames/s", "limited by", "note"],
                    [[r["backend"], r["clips"], f(r.get("packed")), r["bvh_mb"], f(r.get("seconds")), r["clips_per_s"],
                      f(r.get("bvh_mb_per_s")), f(r.get("frames_per_s")), f(r.get("limiting")),
                      ("extrapolated; " if r.get("extrapolated") else "") + r.get("note", "")] for r in res["pack"]]),
           "", "Pack stages (seconds, summed over the threads that ran them: read and parse over the read pool, the "
           "encoder's stages over its CPU threads; encode = wall time inside encode_batch) and lanes (busy wall-seconds "
           "of each lane of the overlapped pipeline; the busiest bounds the pack):", "",
           md_table(["backend", "clips", "readers", *PACK_STAGES, *(f"lane {k}" for k in LANES)],
                    [[r["backend"], r["clips"], f"{r['read_workers']} {r['read_pool']}",
                      *(r["stages"].get(k, 0.0) for k in PACK_STAGES),
                      *(r["lanes"].get(k, 0.0) for k in LANES)] for r in res["pack"] if "stages" in r])]
    d = res.get("decode")
    if d:
        md += ["", f"## Decode by id (`{d['clip']}`: {d['frames']} frames, {d['joints']} joints incl. End Sites)", "",
               md_table(["device", "call", "decodes", "p50 ms", "p99 ms", "min ms"],
                        [[r["device"], r["call"], r["decodes"], r["p50_ms"], r["p99_ms"], r["min_ms"]] for r in d["by_id"]]),
               "", "## Batch decode (Decoder.decode_many of replicated clips, coded bytes already in host memory; local "
               "rotations, translations, world positions and rotations, float64)", "",
               "The rate is that of a second call of the same size; the first call's time beside it includes "
               "the memory the process touches for the first time (buffers growing, outputs faulted in).", "",
               md_table(["backend", "clips", "frames", "seconds", "frames/s", "first call s", "note"],
                        [[r["backend"], r["clips"], r["frames"], f(r.get("seconds")), f(r.get("frames_per_s")),
                          f(r.get("first_call_s")), r.get("note", "")] for r in d["batch"]]),
               "", f"Host work a clip, one thread: container + header {d['host']['parse_us_per_clip']:.0f} us, zstd "
               f"{d['host']['zstd_us_per_clip']:.0f} us (decode_many spreads both over a thread pool on large batches).",
               "", "Decode-by-id profile (cProfile over 20 decodes; self time):", "", "```", *d["profile"], "```"]
        if d.get("batch_profile"):
            bp = d["batch_profile"]
            md += ["", f"Batch decode profile (cuda, {bp['clips']} clips; self time):", "", "```", *bp["top"], "```"]
    p = res.get("pack_profile")
    if p:
        md += ["", f"## Pack profile ({p['backend']}, {p['clips']} clips; cProfile, self time)", "", "```", *p["top"], "```"]
    return "\n".join(md)


if __name__ == "__main__":
    main()
