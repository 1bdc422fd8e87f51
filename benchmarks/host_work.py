"""Host work a clip: what a GPU encode or batch decode waits on, measured where it runs.

The CMU dev clips are cut to a few frames and replicated, so the kernels are short and the
host's per-clip work (headers, containers, payload assembly, header parsing, thread hand-offs)
is what is left. Runs on the Warp CPU device; the host work is the same on any device.

- encode: ``Encoder.encode_batch`` with the ctx coder (the device coder: its payloads are made
  by the kernels, the host only assembles) and auto (both representations assembled), one
  group on one thread, stage seconds from ``timings``;
- decode: ``Decoder.decode_many`` of the coded clips with world transforms (zstd and ctx),
  and the header parse alone (``Decoder.parse``).

Best of ``--repeats`` runs each.

    python benchmarks/host_work.py [--clips 1000] [--frames 40]
"""

from __future__ import annotations

import argparse
import dataclasses

import warp as wp
from _common import best_time, md_table, write_results
from throughput import base_inputs, replicate

from mocap_archive.bvh import parse_bvh_text
from mocap_archive.codec import CodecSettings, Decoder, Encoder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clips", type=int, default=1000)
    parser.add_argument("--frames", type=int, default=40, help="frames kept of each clip")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    wp.config.quiet = True
    inputs, source = base_inputs()
    clips = [parse_bvh_text(data, name) for name, data in inputs]
    short = [dataclasses.replace(c, motion=c.motion[: args.frames].copy()) for c in clips]
    batch = replicate(short, args.clips)
    n = len(batch)

    encode_rows, stage_rows, coded = [], [], {}
    for coder in ("ctx", "zstd"):
        enc = Encoder(CodecSettings(coder=coder))
        enc.encode_batch(short[:2], device="cpu", threads=1)  # compile / load the kernels
        stages: dict[str, float] = {}
        best = best_time(lambda: enc.encode_batch(batch, device="cpu", threads=1), repeats=args.repeats)
        coded[coder] = enc.encode_batch(batch, device="cpu", threads=1, timings=stages)
        encode_rows.append([coder, n, best, 1e6 * best / n])
        stage_rows.append([coder] + [1e6 * stages.get(k, 0.0) / n for k in ("analyse", "plan", "search", "predict", "code")])

    decode_rows = []
    dec = Decoder()
    for coder, results in coded.items():
        items = [(e.data, c.skeleton) for e, c in zip(results, batch)]
        dec.decode_many(items[:3], device="cpu")
        t_all = best_time(lambda: dec.decode_many(items, device="cpu", world=True, checked=True), repeats=args.repeats)
        t_parse = best_time(lambda: [dec.parse(d, sk, checked=True) for d, sk in items], repeats=args.repeats)
        decode_rows.append([coder, n, 1e6 * t_all / n, 1e6 * t_parse / n])

    body = (
        f"Input: {source}, cut to {args.frames} frames, {n} clips; warp-cpu, one group on one thread; best of "
        f"{args.repeats}.\n\n## Encode (auto, default settings)\n\n"
        + md_table(["coder", "clips", "seconds", "us a clip"], encode_rows)
        + "\n\nStage time a clip (us, `timings`, one run):\n\n"
        + md_table(["coder", "analyse", "plan", "search", "predict", "code"], stage_rows)
        + "\n\n## Decode (`Decoder.decode_many`, world transforms, bytes in memory)\n\n"
        + md_table(["coder", "clips", "us a clip", "header parse alone, us a clip"], decode_rows)
        + "\n"
    )
    record = {"clips": n, "frames": args.frames, "encode": encode_rows, "stages": stage_rows, "decode": decode_rows}
    path = write_results("host-work", record, body, "Host work a clip (what a GPU waits on)", args.out)
    print(body)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
