"""Where a batch encode and a batch decode spend their wall time, stage by stage, on one device.

``throughput.py`` gives the rates; this gives the split that says what to work on next. For each
coder, on ``--clips`` replicated CMU dev clips (synthetic ones without the dev data):

- encode: the encoder's own stage clock (``Encoder.encode_batch(timings=...)``, the device
  synchronised after each stage, summed over the groups it runs at once), then an untimed
  encode of the same clips for the rate without those synchronisations, then a cProfile of
  every encode group (one profile a group, on the thread that ran it, summed);
- decode: ``Decoder.decode_many`` of the coded bytes (already in host memory, world positions
  too) at each ``--counts``, with its stage functions timed by wrapping them (the device
  synchronised around the device stages), then untimed again for the plain rate.

The wrapped names are the decoder's stage functions (``codec.decode_batch``,
``codec.device_entropy``); nested stages are included in their callers' seconds.

    python benchmarks/phases.py --device cuda --counts 100,1000 --coders zstd,ctx
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time
from collections import defaultdict
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from _common import RESULTS, best_time, device_name, md_table, write_results
from throughput import base_clips, replicate, sync

import warp as wp  # noqa: E402

import mocap_archive.codec.decode_batch as decode_batch  # noqa: E402
import mocap_archive.codec.device_entropy as device_entropy  # noqa: E402
from mocap_archive.codec import CodecSettings, Decoder, Encoder  # noqa: E402

#: (module, function, label, synchronise around it): the decoder's stages, outermost first
DECODE_STAGES = (
    (decode_batch, "decode_coded", "stages 2-4 (decode_coded)", False),
    (decode_batch, "integrate_coded", "stages 2-3 (integrate_coded)", False),
    (decode_batch, "prepare_residuals", "stage 2: residuals (prepare_residuals)", True),
    (device_entropy, "host_map", "stage 2: host pool (zstd frames, staging copies)", False),
    (device_entropy, "decode_escapes", "stage 2: zstd escapes kernel", True),
    (decode_batch.K, "integrate_clips", "stage 3: integration kernel", True),
    (decode_batch.K, "reconstruct", "stage 4: geometry + FK kernel", True),
)


PARSE = "stage 1: parse (per clip)"


@contextmanager
def timed_stages(device: str, seconds: dict[str, float]):
    """Wrap the decoder's stage functions (and ``Decoder.parse``) so that their wall seconds add
    up in ``seconds``; restored on exit."""

    def wrap(fn: Callable, label: str, synced: bool) -> Callable:
        def timed(*args, **kwargs):
            if synced:
                sync(device)
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                if synced:
                    sync(device)
                seconds[label] += time.perf_counter() - t

        return timed

    saved = [(mod, name, getattr(mod, name)) for mod, name, _, _ in DECODE_STAGES] + [(Decoder, "parse", Decoder.parse)]
    try:
        for mod, name, label, synced in DECODE_STAGES:
            setattr(mod, name, wrap(getattr(mod, name), label, synced))
        Decoder.parse = wrap(Decoder.parse, PARSE, False)
        yield seconds
    finally:
        for mod, name, fn in saved:
            setattr(mod, name, fn)


def group_profile(enc: Encoder, clips: list, device: str, entries: int) -> list[str]:
    """Self time of an encode, summed over its groups (each profiled on its own thread)."""
    profiles = []
    inner = Encoder._encode_group

    def profiled(self, *args, **kwargs):
        prof = cProfile.Profile()
        prof.enable()
        try:
            return inner(self, *args, **kwargs)
        finally:
            prof.disable()
            profiles.append(prof)

    Encoder._encode_group = profiled
    try:
        enc.encode_batch(clips, device=device)
    finally:
        Encoder._encode_group = inner
    out = io.StringIO()
    pstats.Stats(*profiles, stream=out).sort_stats("tottime").print_stats(entries)
    lines = [ln for ln in out.getvalue().splitlines() if ln.strip()]
    return [f"{len(profiles)} groups profiled", *lines[-entries - 1:]]


def run_coder(coder: str, clips: list, counts: list[int], device: str, entries: int) -> dict:
    enc = Encoder(CodecSettings(coder=coder))
    enc.encode_batch(clips[:1], device=device)  # kernels loaded
    batch = replicate(clips, max(counts))
    frames = sum(c.num_frames for c in batch)
    stages: dict[str, float] = {}
    t = time.perf_counter()
    encoded = enc.encode_batch(batch, device=device, timings=stages)
    timed_s = time.perf_counter() - t
    plain_s = best_time(lambda: enc.encode_batch(batch, device=device), repeats=1)
    print(f"[{coder}] encode {len(batch)} clips: {frames / plain_s:,.0f} frames/s; stages {stages}", flush=True)
    items = [(e.data, c.skeleton) for e, c in zip(encoded, batch)]
    dec = Decoder()
    decodes = []
    for n in counts:
        part, nframes = items[:n], sum(c.num_frames for c in batch[:n])

        def decode() -> None:
            dec.decode_many(part, device=device, checked=True)
            sync(device)

        decode()  # buffers grown, memory touched
        seconds: dict[str, float] = defaultdict(float)
        with timed_stages(device, seconds):
            staged_s = best_time(decode, repeats=1)
        plain = best_time(decode, repeats=1)
        print(f"[{coder}] decode_many {n} clips: {nframes / plain:.3g} frames/s; stages {dict(seconds)}", flush=True)
        decodes.append({"clips": n, "frames": nframes, "seconds": plain, "frames_per_s": nframes / plain,
                        "seconds_timed": staged_s, "stages": dict(seconds)})
    return {"coder": coder, "encode": {"clips": len(batch), "frames": frames, "seconds": plain_s,
                                       "frames_per_s": frames / plain_s, "seconds_timed": timed_s, "stages": stages,
                                       "profile": group_profile(enc, batch, device, entries)},
            "decode": decodes}


def render(runs: list[dict]) -> str:
    out = []
    for r in runs:
        e = r["encode"]
        out += [f"## {r['coder']}", "",
                f"Encode of {e['clips']} clips ({e['frames']} frames): {e['frames_per_s']:,.0f} frames/s untimed, "
                f"{e['seconds_timed']:.2f} s with the stage clock:", "",
                md_table(["stage", "seconds (summed over groups)"], [[k, v] for k, v in e["stages"].items()]), "",
                "Batch decode, stage seconds (nested stages inside their callers):", ""]
        labels = [k for k in (PARSE, *(label for _, _, label, _ in DECODE_STAGES)) if any(k in d["stages"] for d in r["decode"])]
        out += [md_table(["clips", "frames", "frames/s", "s", "s timed", *labels],
                         [[d["clips"], d["frames"], d["frames_per_s"], d["seconds"], d["seconds_timed"],
                           *(d["stages"].get(k, 0.0) for k in labels)] for d in r["decode"]]), "",
                "Encode profile (self time, summed over the encoder's groups):", "", "```", *e["profile"], "```", ""]
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--counts", default="10,100", help="batch decode sizes; the encode takes the largest")
    parser.add_argument("--coders", default="zstd,ctx")
    parser.add_argument("--entries", type=int, default=25, help="profile lines")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    clips, source = base_clips()
    counts = sorted(int(x) for x in args.counts.split(","))
    runs = [run_coder(c, clips, counts, args.device, args.entries) for c in args.coders.split(",")]
    write_results(f"phases-{args.device}", {"device": device_name(args.device), "input": source, "runs": runs},
                  render(runs), f"Stage seconds of encode and batch decode ({args.device})", args.out)
    print((args.out / f"phases-{args.device}.md").read_text())


if __name__ == "__main__":
    main()
