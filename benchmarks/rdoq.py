"""RDO quantisation (``CodecSettings.rdoq``, ``codec.stages.rdoq``): bytes, bound and encode time
of each mode, side by side.

The bound is on world positions (or shell vertices), not on each channel, and after the gain
search the median frame uses about half of it; the stage moves each frame's integers by one
where that saves estimated bits and the frame decoded from them stays within the bound.
Modes: ``off``, ``units`` (the predictor choice's log2(1 + 2|r|): zstd's kind of estimate),
``context`` (ctx's magnitude classes in context) and ``both`` (two codings, the smaller kept).

Clips: the 18 of ``acl-on-dev-clips.csv`` at 0.01 cm of ACL's 3 cm shell (as ``acl.py``), and
with ``--dev N`` N dev clips evenly spread over the sorted corpus (``--dev -1``: all) at
``levers.py``'s dev bound (shell error 1e-4 of each clip's extent). Each clip is encoded in
every mode in turn (representation auto, after a warm-up), so the encode times are side by
side; every coding is decoded, its error re-measured and its CPU decode timed (RDOQ changes
only integers, not the format: decode time should not grow).

    python benchmarks/rdoq.py [--coder NAME] [--device cpu|cuda|numpy] [--dev N] [--limit N]

Writes benchmarks/results/rdoq.json and rdoq.md (rdoq[-CODER][-DEVICE].* for another coder or
an encoder other than the CPU's).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import ACL_SHELL_CM, acl_clips, clip_extent, cpu_name, device_name, md_table, measured_errors, \
    relative_path, results_name, write_results

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.clip import Clip  # noqa: E402
from mocap_archive.codec import CodecSettings, Decoder, Encoder  # noqa: E402
from mocap_archive.codec.entropy import DEFAULT_CODER, coder_names  # noqa: E402
from mocap_archive.codec.settings import RDOQ  # noqa: E402
from mocap_archive.devdata import dev_bvh_files, dev_bvh_root  # noqa: E402
from mocap_archive.errors import MocapArchiveError  # noqa: E402

TARGET_CM = 0.01


def run_clip(clip: Clip, bound: dict, coder: str, device: str | None) -> dict:
    """``clip`` in every mode at ``bound`` (CodecSettings fields): bytes, the error re-measured
    on the decoded bytes as a share of eps, and the encode seconds; then each coding's decode
    time on the CPU (best of 5, the modes taking turns)."""
    out = {}
    for mode in RDOQ:
        s = CodecSettings(**bound, coder=coder, rdoq=mode)
        t0 = time.perf_counter()
        enc = Encoder(s).encode_batch([clip], device)[0]
        seconds = time.perf_counter() - t0
        if isinstance(enc, MocapArchiveError):
            raise enc
        err = measured_errors(clip, enc.data, s.shell_distance)["max_shell"]
        out[mode] = {"bytes": enc.size, "error_share": err / s.error_bound, "seconds": seconds, "data": enc.data}
    decoder = Decoder()
    best = dict.fromkeys(RDOQ, float("inf"))
    for _ in range(5):
        for mode in RDOQ:
            t0 = time.perf_counter()
            decoder.decode(out[mode]["data"], clip.skeleton)
            best[mode] = min(best[mode], time.perf_counter() - t0)
    for mode in RDOQ:
        del out[mode]["data"]
        out[mode]["decode_s"] = best[mode]
    return out


def acl_set(limit: int) -> list[tuple[str, Clip, dict, int]]:
    rows = acl_clips(limit) or []
    return [(row["path"], read_bvh(dev_bvh_root() / row["path"]),
             dict(error_bound=TARGET_CM / row["scale_to_cm"], metric="shell",
                  shell_distance=ACL_SHELL_CM / row["scale_to_cm"]), row["compressed_bytes"]) for row in rows]


def dev_set(count: int) -> list[tuple[str, Clip, dict, int]]:
    files: list[Path] = dev_bvh_files()
    if count >= 0:
        files = [files[i] for i in np.unique(np.linspace(0, len(files) - 1, count).round().astype(int))] \
            if files and count else []
    out = []
    for f in files:
        try:
            clip = read_bvh(f)
        except MocapArchiveError:
            continue
        extent = clip_extent(clip)
        out.append((relative_path(f), clip, dict(error_bound=1e-4 * extent, metric="shell",
                                                 shell_distance=0.03 * extent), 0))
    return out


def summary(rows: list[dict], acl: bool) -> list[list]:
    """Per mode: bytes, change against off, x ACL (acl set), clips within, worst error share,
    encode seconds and their ratio to off's, decode time's ratio to off's."""
    base_b = sum(r["modes"]["off"]["bytes"] for r in rows)
    base_t = sum(r["modes"]["off"]["seconds"] for r in rows)
    acl_bytes = sum(r["acl_bytes"] for r in rows)
    out = []
    for mode in RDOQ:
        b = sum(r["modes"][mode]["bytes"] for r in rows)
        t = sum(r["modes"][mode]["seconds"] for r in rows)
        worst = max(r["modes"][mode]["error_share"] for r in rows)
        within = sum(r["modes"][mode]["error_share"] <= 1.0 for r in rows)
        d = sum(r["modes"][mode]["decode_s"] for r in rows) / sum(r["modes"]["off"]["decode_s"] for r in rows)
        out.append([mode, b, f"{100 * (b / base_b - 1):+.2f} %", f"{b / acl_bytes:.4f}" if acl else "-",
                    f"{within}/{len(rows)}", f"{worst:.6f}", f"{t:.1f}", f"{t / base_t:.2f}", f"{d:.2f}"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--coder", default=DEFAULT_CODER, choices=coder_names(),
                    help="entropy coder; a non-default one writes rdoq-CODER.{json,md}")
    ap.add_argument("--device", default="cpu", help="Warp device of the encoder, or numpy")
    ap.add_argument("--limit", type=int, default=0, help="only the first N clips of the ACL table")
    ap.add_argument("--dev", type=int, default=0, help="also N dev clips, evenly spread (-1: all)")
    ap.add_argument("--out", type=Path, default=None, help="results folder (default benchmarks/results)")
    args = ap.parse_args()
    device = None if args.device == "numpy" else args.device
    sets = {"acl": acl_set(args.limit), "dev": dev_set(args.dev)}
    if not any(sets.values()):
        print("SKIPPED: no dev clips at hand (see mocap_archive.devdata)")
        return
    warm = next(clip for items in sets.values() for _, clip, _, _ in items)
    Encoder(CodecSettings(coder=args.coder, rdoq="both")).encode_batch([warm], device)  # compile / load kernels
    t0 = time.perf_counter()
    record: dict = {"coder": args.coder, "encoder": args.device, "sets": {}}
    parts = []
    headers = ["mode", "bytes", "vs off", "x ACL", "within eps", "worst error / eps", "encode s", "encode / off",
               "decode / off"]
    for name, items in sets.items():
        if not items:
            continue
        rows = []
        for path, clip, bound, acl_bytes in items:
            rows.append({"path": path, "frames": clip.num_frames, "acl_bytes": acl_bytes,
                         "modes": run_clip(clip, bound, args.coder, device)})
            m = rows[-1]["modes"]
            print(f"{name} {path[-48:]:48s} " + " ".join(f"{k} {v['bytes']}" for k, v in m.items()), flush=True)
        record["sets"][name] = rows
        what = (f"{len(rows)} ACL clips at {TARGET_CM} cm of ACL's {ACL_SHELL_CM:g} cm shell error" if name == "acl"
                else f"{len(rows)} dev clips at shell error 1e-4 of each clip's extent (vertices at 0.03 of it)")
        parts += [f"## {name}: {what}", "", md_table(headers, summary(rows, name == "acl")), ""]
        per_clip = [[r["path"], r["frames"], *(r["modes"][m]["bytes"] for m in RDOQ),
                     *(f"{r['modes'][m]['error_share']:.5f}" for m in RDOQ[1:])] for r in rows]
        parts += ["<details><summary>per clip</summary>", "",
                  md_table(["clip", "frames", *(f"{m} B" for m in RDOQ), *(f"error / eps ({m})" for m in RDOQ[1:])],
                           per_clip), "", "</details>", ""]
    record["seconds"] = time.perf_counter() - t0
    where = cpu_name() if device in (None, "cpu") else device_name(device)
    record["device"] = where
    body = "\n".join([
        f"Coder {args.coder}, representation auto, encoder {args.device} ({where}); every mode of a clip in turn, "
        f"so the encode times are side by side; errors re-measured on the decoded bytes; decode: the CPU decoder, "
        f"best of 5 a coding, the modes taking turns. Run {record['seconds']:.0f} s.",
        "", *parts])
    name = results_name("rdoq", args.coder, "" if args.device == "cpu" else args.device)
    write_results(name, record, body, "RDO quantisation: bytes, bound and encode time of each mode", args.out)
    print(body)


if __name__ == "__main__":
    main()
