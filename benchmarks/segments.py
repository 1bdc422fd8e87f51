"""Seekable segments: what they cost in bytes and what they buy in a partial decode.

1. Cost: total bytes of the dev clips at segment targets K (``CodecSettings.segment_frames``)
   against K = 0 (one segment a clip), both coders, default settings (eps 0.01, positions):
   on the whole dev corpus and on its long clips (at least 1,024 frames), where the cost lies.
2. Seek: a 10,000-frame clip made of the CMU dev clips one after the other (one skeleton), at
   several K (the default among them): a decode of 100 frames from its middle against a decode of the whole clip, on
   the CPU (kernels), best of several runs, both coders; the same whole-clip decode at K = 0 beside
   it (what segments cost a full decode).

    python benchmarks/segments.py [--device cpu]

Writes benchmarks/results/segments.json and segments.md.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import best_time, device_name, md_table, require_dev_files, write_results

from mocap_archive.bvh import read_bvh
from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings, Decoder, Encoder
from mocap_archive.codec.segments import DEFAULT_SEGMENT_FRAMES, segment_length

TARGETS = (0, 256, 512, 768, 1024, 2048)
SEEK_TARGETS = (0, 512, 768, 1024)
CODERS = ("zstd", "ctx")
LONG = 1024
SEEK_FRAMES = 10_000
WINDOW = 100


def cost_rows(clips: list[Clip], device: str) -> list[dict]:
    rows = []
    for coder in CODERS:
        base_all = base_long = None
        for k in TARGETS:
            res = Encoder(CodecSettings(coder=coder, segment_frames=k)).encode_batch(clips, device=device)
            sizes = np.array([r.size for r in res])
            long = np.array([c.num_frames >= LONG for c in clips])
            total, total_long = int(sizes.sum()), int(sizes[long].sum())
            base_all, base_long = base_all or total, base_long or total_long
            cut = sum(bool(segment_length(c.num_frames, k)) for c in clips)
            segs = sum(-(-c.num_frames // segment_length(c.num_frames, k)) if segment_length(c.num_frames, k) else 1
                       for c in clips)
            rows.append({"coder": coder, "target": k, "clips_cut": cut, "segments": segs, "bytes": total,
                         "cost_all": total / base_all - 1.0, "bytes_long": total_long,
                         "cost_long": total_long / base_long - 1.0})
            print(f"{coder} K={k}: {total} B (+{rows[-1]['cost_all']:.2%}), long clips +{rows[-1]['cost_long']:.2%}",
                  flush=True)
    return rows


def long_clip(clips: list[Clip]) -> Clip:
    """The CMU dev clips of the first one's skeleton, one after the other, to SEEK_FRAMES frames."""
    cmu = [c for c in clips if "cmu-cgspeed" in (c.source or "")]
    first = cmu[0]
    same = [c for c in cmu if c.skeleton.names == first.skeleton.names and c.skeleton.channels == first.skeleton.channels]
    motion = np.concatenate([c.motion for c in same])
    while len(motion) < SEEK_FRAMES:
        motion = np.concatenate([motion, motion[::-1]])  # played back and forth: no jump, no repeat
    return Clip(first.skeleton, motion[:SEEK_FRAMES], first.frame_time, first.frame_time_text, "cmu-concatenated")


def seek_rows(clip: Clip, device: str, repeats: int) -> list[dict]:
    rows = []
    middle = slice(SEEK_FRAMES // 2 - WINDOW // 2, SEEK_FRAMES // 2 + WINDOW // 2)
    for coder in CODERS:
        whole = {}
        for k in sorted({*SEEK_TARGETS, DEFAULT_SEGMENT_FRAMES}):
            enc = Encoder(CodecSettings(coder=coder, segment_frames=k)).encode_batch([clip], device=device)[0]
            dec = Decoder()
            full = dec.decode(enc.data, clip.skeleton)
            part = dec.decode(enc.data, clip.skeleton, frames=middle)
            if not np.array_equal(part.rotations, full.rotations[middle]):
                raise SystemExit(f"{coder} K={k}: the window decodes to other values than the whole clip's")
            # each in its steady state (a whole decode right before a window evicts the caches)
            whole[k] = best_time(lambda: dec.decode(enc.data, clip.skeleton), repeats, warmup=2)
            window = best_time(lambda: dec.decode(enc.data, clip.skeleton, frames=middle), repeats, warmup=2)
            rows.append({"coder": coder, "target": k, "bytes": enc.size, "whole_ms": whole[k] * 1e3,
                         "window_ms": window * 1e3, "window_share": window / whole[k],
                         "whole_vs_unsegmented": whole[k] / whole[0]})
            print(f"{coder} K={k}: whole {whole[k] * 1e3:.2f} ms, frames {middle.start}:{middle.stop} "
                  f"{window * 1e3:.2f} ms ({window / whole[k]:.1%})", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    t0 = time.time()
    clips = [read_bvh(f) for f in require_dev_files()]
    cost = cost_rows(clips, args.device)
    seek = seek_rows(long_clip(clips), args.device, args.repeats)
    default = [r for r in cost if r["target"] == DEFAULT_SEGMENT_FRAMES]
    body = [
        f"Dev corpus: {len(clips)} clips, {sum(c.num_frames for c in clips)} frames, "
        f"{sum(c.num_frames >= LONG for c in clips)} of them at least {LONG} frames. Default target "
        f"K = {DEFAULT_SEGMENT_FRAMES}: a clip of F >= 2K frames is cut into segments of ceil(F / (F // K)) frames. "
        f"Run time {time.time() - t0:.0f} s.",
        "",
        "**Cost at the default K**: " + "; ".join(
            f"{r['coder']} +{r['cost_all']:.2%} on the corpus, +{r['cost_long']:.2%} on its long clips" for r in default),
        "",
        f"**{WINDOW} frames from the middle of a {SEEK_FRAMES}-frame clip at the default K** (the aim: at most 10 % of a "
        "whole-clip decode): " + "; ".join(
            f"{r['coder']} {r['window_share']:.1%} ({r['window_ms']:.2f} of {r['whole_ms']:.2f} ms)"
            for r in seek if r["target"] == DEFAULT_SEGMENT_FRAMES),
        "",
        "## Cost (bytes, default settings, eps 0.01)",
        "",
        md_table(["coder", "K", "clips cut", "segments", "bytes", "cost", "bytes of long clips", "cost there"],
                 [[r["coder"], r["target"], r["clips_cut"], r["segments"], r["bytes"], f"{r['cost_all']:+.2%}",
                   r["bytes_long"], f"{r['cost_long']:+.2%}"] for r in cost]),
        "",
        f"## Seek: {WINDOW} frames from the middle of a {SEEK_FRAMES}-frame clip ({device_name(args.device)})",
        "",
        "The CMU dev clips of one skeleton one after the other (played back and forth to reach the length). "
        f"Decode with the kernels on the CPU (`Decoder.decode`, container digest included), best of {args.repeats} "
        "each after two untimed runs; the window's values equal the whole clip's there.",
        "",
        md_table(["coder", "K", "bytes", "whole clip ms", "window ms", "window / whole", "whole / whole at K=0"],
                 [[r["coder"], r["target"], r["bytes"], r["whole_ms"], r["window_ms"], f"{r['window_share']:.1%}",
                   f"{r['whole_vs_unsegmented']:.2f}"] for r in seek]),
    ]
    out = write_results("segments", {"device": device_name(args.device), "cost": cost, "seek": seek},
                        "\n".join(body), "Seekable segments: cost and seek")
    print(f"wrote {out / 'segments.md'}")


if __name__ == "__main__":
    main()
