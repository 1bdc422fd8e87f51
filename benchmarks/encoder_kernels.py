"""The encoder's kernels one by one: time per frame per launch and verification trials per clip.

Runs the encoder's stages (analyse, then plan, search_gains, predict and code per
representation) over ``--clips`` CMU dev clips as one group (synthetic 120 Hz clips when the
dev data is absent), default settings (eps 0.01, position metric, representation auto,
predictor auto), on warp-cpu and, when Warp sees one, on CUDA, in one process. Every Warp
launch is wrapped: the device is synchronised before and after it, and its wall time (and on
the CPU its thread's CPU time, steadier on a shared machine) is added to its kernel. A launch's
time is divided by the frames it covers: the frames of the clips it works on for the trial
kernels (``quantize_kernel``: active clips; ``keep_kernel``: kept clips), the group's frames
for every other kernel; so "us/frame/launch" is the cost of one launch per frame, and a
kernel's share of an encode is that times its launches. Trials per clip are counted from the
``active`` argument of the ``quantize_kernel`` launches (both representations together).
``Encoder.encode_batch`` (its own grouping and threads, no wrapping) gives the frames/s.

    python benchmarks/encoder_kernels.py [--clips 3] [--repeats 3] [--devices cpu,cuda]

Writes benchmarks/results/encoder-kernels.json and encoder-kernels.md.
"""

from __future__ import annotations

import argparse
import time

from _common import best_time, cuda_available, device_name, md_table, write_results

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, Encoder  # noqa: E402
from mocap_archive.codec.stages import analyse, code, plan, predict, search_gains  # noqa: E402
from mocap_archive.devdata import dev_bvh_files  # noqa: E402
from mocap_archive.synthetic import synthetic_humanoid  # noqa: E402

#: kernels whose launches cover only some clips: the argument naming those clips
PER_CLIP_ARG = {"quantize_kernel": "active", "keep_kernel": "ok"}


def load_clips(n: int) -> tuple[list, str]:
    files = dev_bvh_files("cmu-cgspeed-120hz")[:n]
    if files:
        return [read_bvh(f) for f in files], f"{len(files)} dev cmu-cgspeed-120hz clips"
    clips = [synthetic_humanoid(seed=s, frames=2000, fps=120.0) for s in range(n)]
    return clips, "synthetic 120 Hz clips (dev data absent)"


class LaunchTimer:
    """Wraps ``wp.launch`` while active: per kernel, time, launches and frames covered."""

    def __init__(self, clip_frames: np.ndarray) -> None:
        self.clip_frames = clip_frames
        self.stats: dict[str, dict[str, float]] = {}
        self.trials = np.zeros(len(clip_frames), np.int64)
        self._launch = wp.launch

    def __enter__(self) -> "LaunchTimer":
        wp.launch = self._timed
        return self

    def __exit__(self, *exc) -> None:
        wp.launch = self._launch

    def _timed(self, kernel, dim, inputs=(), outputs=(), device=None, **kw):
        dev = wp.get_device(device)
        args = list(inputs) + list(outputs)
        frames = int(self.clip_frames.sum())
        name = kernel.key
        if name in PER_CLIP_ARG:
            names = [a.label for a in kernel.adj.args]
            flags = np.asarray(args[names.index(PER_CLIP_ARG[name])].numpy()) != 0
            frames = int(self.clip_frames[flags].sum())
            if name == "quantize_kernel":
                self.trials += flags
        wp.synchronize_device(dev)
        cpu0, wall0 = time.thread_time(), time.perf_counter()
        out = self._launch(kernel, dim, inputs, outputs, device=device, **kw)
        wp.synchronize_device(dev)
        s = self.stats.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0, "launches": 0, "frames": 0})
        s["wall_s"] += time.perf_counter() - wall0
        s["cpu_s"] += time.thread_time() - cpu0
        s["launches"] += 1
        s["frames"] += frames
        return out


def encode_group(enc: Encoder, clips: list, device: str) -> list[int]:
    """The stages of one encoder group over ``clips``; each clip's smaller coded size."""
    s = enc.settings
    a = analyse(clips, device)
    sizes = []
    for rep in ("local", "two-angle") if s.representation == "auto" else (s.representation,):
        coded = code(predict(search_gains(plan(a, s, rep), s), s), enc.coder, s.error_bound)
        sizes.append([r.size for r in coded])
    return np.min(sizes, axis=0).tolist()


def run_device(clips: list, device: str, repeats: int) -> dict:
    enc = Encoder(CodecSettings())
    enc.encode_batch(clips[:1], device)  # compiles / loads the kernels
    frames = np.array([c.num_frames for c in clips])
    best = None
    for _ in range(repeats):
        with LaunchTimer(frames) as timer:
            t0 = time.perf_counter()
            sizes = encode_group(enc, clips, device)
            seconds = time.perf_counter() - t0
        if best is None or seconds < best["group_s"]:
            best = {"group_s": seconds, "stats": timer.stats, "trials": timer.trials, "bytes": sizes}
    encode_s = best_time(lambda: enc.encode_batch(clips, device), repeats)
    kernels = {
        name: {**s, "us_per_frame_wall": 1e6 * s["wall_s"] / max(s["frames"], 1),
               "us_per_frame_cpu": 1e6 * s["cpu_s"] / max(s["frames"], 1),
               "us_per_encoded_frame": 1e6 * s["wall_s"] / frames.sum()}
        for name, s in sorted(best["stats"].items(), key=lambda kv: -kv[1]["wall_s"])
    }
    return {
        "device": device_name(device), "frames": int(frames.sum()), "encode_s": encode_s,
        "frames_per_s": float(frames.sum() / encode_s), "group_s_wrapped": best["group_s"],
        "kernel_s": sum(s["wall_s"] for s in best["stats"].values()),
        "trials_per_clip": best["trials"].tolist(), "bytes": best["bytes"], "kernels": kernels,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=3, help="CMU dev clips to encode (default 3)")
    parser.add_argument("--repeats", type=int, default=3, help="timed encodes per device; the fastest is kept")
    parser.add_argument("--devices", default="", help="comma-separated Warp devices (default: cpu, cuda when present)")
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    devices = args.devices.split(",") if args.devices else ["cpu"] + (["cuda"] if cuda_available() else [])
    clips, source = load_clips(args.clips)
    runs = {d: run_device(clips, d, args.repeats) for d in devices}

    names = list(dict.fromkeys(k for r in runs.values() for k in r["kernels"]))
    rows = []
    for k in names:
        row = [k]
        for d in devices:
            s = runs[d]["kernels"].get(k)
            row += ["-"] * 3 if s is None else [s["launches"], s["us_per_frame_wall"], s["us_per_encoded_frame"]]
        if "cpu" in runs:
            s = runs["cpu"]["kernels"].get(k)
            row.append("-" if s is None else s["us_per_frame_cpu"])
        rows.append(row)
    headers = ["kernel"]
    for d in devices:
        headers += [f"{d} launches", f"{d} us/frame/launch", f"{d} us/encoded frame"]
    headers += ["cpu us/frame/launch (CPU time)"] if "cpu" in runs else []
    totals = md_table(
        ["device", "frames", "encode_batch frames/s", "stages s (wrapped)", "kernels s (wrapped)",
         "trials/clip (both reps)", "bytes"],
        [[runs[d]["device"], runs[d]["frames"], runs[d]["frames_per_s"], runs[d]["group_s_wrapped"],
          runs[d]["kernel_s"], float(np.mean(runs[d]["trials_per_clip"])), sum(runs[d]["bytes"])] for d in devices],
    )
    md = [
        f"{source}, {sum(c.num_frames for c in clips)} frames, default settings (eps 0.01, position metric, "
        f"representation auto, predictor auto); best of {args.repeats} runs per device. The stages run as one "
        "group with every launch synchronised and timed; us/frame/launch is one launch's time over the frames it "
        "covers (trial kernels: the frames of the clips they work on); us/encoded frame: all its launches over the "
        "group's frames. encode_batch frames/s: the encoder itself, unwrapped.", "", totals, "", md_table(headers, rows),
    ]
    write_results("encoder-kernels", {"device": ", ".join(runs[d]["device"] for d in devices), "source": source,
                                      "runs": runs}, "\n".join(md), "Encoder kernels: time per frame per launch")
    print("\n".join(md))


if __name__ == "__main__":
    main()
