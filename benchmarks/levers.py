"""What each size lever buys: coded bytes with the levers switched on one after another.

Two sets:
* ``acl``: the 18 clips of ``acl-on-dev-clips.csv`` at 0.01 cm of ACL's 3 cm shell error, as
  ``acl.py`` codes them;
* ``dev``: every dev clip with the shell metric at eps = 1e-4 of its extent (vertices at 3 % of
  it), as ``bounds.py`` sets it.

Rows, each adding one lever to the row above:

1. the paper's coding: two-angle form, last-frame prediction (SPBLF), no gain search, zstd-19;
2. + per-stream predictor choice (last / linear / damped: ``format_version=4``);
3. + the verified gain search (one gain per clip loosens every step while the bound holds);
4. + the representation per clip (local rotation vectors or two-angle, the smaller);
5. + the accel and half-accel predictors in that choice (container version 5);
6. + seekable segments (``codec.segments``: a cost in bytes, bought for partial decodes);
7. + RDO quantisation (``CodecSettings(rdoq="both")``: each frame's integers moved by one where
   that saves estimated bits and the frame stays within the bound; two estimates, the smaller
   coding kept);
8. + the ctx coder (context-modelled adaptive rANS) in place of zstd-19.

Rows 1-6 end at the default settings; the off-axis twist lever (``codec.steps``) is on in every
row. Only sizes are measured (``bounds.py`` checks the bound). Writes ``results/levers.{json,md}``.

    python benchmarks/levers.py [--device cpu]
"""

from __future__ import annotations

import argparse
import sys
import time

from _common import ACL_SHELL_CM, acl_table, clip_extent, cpu_name, md_table, write_results

from mocap_archive.bvh import read_bvh
from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings, Encoder
from mocap_archive.devdata import DEV_DATA_MISSING, dev_bvh_files, dev_bvh_root
from mocap_archive.errors import MocapArchiveError

TARGET_CM = 0.01
LEVERS = [
    ("paper: two-angle, last-frame prediction, no gain search, zstd-19",
     dict(representation="two-angle", predictor="last", gain_search=False, segment_frames=0, format_version=4)),
    ("+ predictor per stream (auto among last, linear, damped)",
     dict(representation="two-angle", gain_search=False, segment_frames=0, format_version=4)),
    ("+ verified gain search", dict(representation="two-angle", segment_frames=0, format_version=4)),
    ("+ representation per clip (auto)", dict(segment_frames=0, format_version=4)),
    ("+ accel and half-accel predictors (container version 5)", dict(segment_frames=0)),
    ("+ seekable segments (K = 1024 frames; a cost, for seeks): the default", dict()),
    ("+ RDO quantisation (rdoq=both)", dict(rdoq="both")),
    ("+ ctx coder", dict(coder="ctx", rdoq="both")),
]


def _sets() -> dict[str, list[tuple[Clip, dict]]]:
    """Each set's clips with the settings that fix their bound (eps, metric, shell distance)."""
    acl = []
    for row in acl_table():
        scale = row["scale_to_cm"]
        acl.append((read_bvh(dev_bvh_root() / row["path"]),
                    dict(error_bound=TARGET_CM / scale, metric="shell", shell_distance=ACL_SHELL_CM / scale)))
    dev = []
    for f in dev_bvh_files():
        try:
            clip = read_bvh(f)
        except MocapArchiveError:
            continue
        extent = clip_extent(clip)
        dev.append((clip, dict(error_bound=1e-4 * extent, metric="shell", shell_distance=0.03 * extent)))
    return {"acl": acl, "dev": dev}


def _total(items: list[tuple[Clip, dict]], lever: dict, device: str | None) -> tuple[int, int]:
    """Coded bytes of every clip (each with its own bound) and the clips that failed."""
    total = failed = 0
    for clip, bound in items:
        coded = Encoder(CodecSettings(**bound, **lever)).encode_batch([clip], device=device)[0]
        if isinstance(coded, Exception):
            failed += 1
        else:
            total += coded.size
    return total, failed


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device of the encoder, or 'numpy'")
    args = parser.parse_args()
    if not dev_bvh_files() or not acl_table():
        print(f"SKIPPED: {DEV_DATA_MISSING}", file=sys.stderr)
        return 1
    device = None if args.device == "numpy" else args.device
    sets = _sets()
    acl_total = sum(row["compressed_bytes"] for row in acl_table())
    started = time.perf_counter()
    rows, prev = [], {}
    for name, lever in LEVERS:
        row: dict = {"lever": name}
        for set_name, items in sets.items():
            total, failed = _total(items, lever, device)
            row[f"{set_name} bytes"] = total
            row[f"{set_name} change"] = f"{(total / prev[set_name] - 1) * 100:+.1f} %" if set_name in prev else "-"
            row[f"{set_name} failed"] = failed
            if set_name == "acl":
                row["acl / ACL's bytes"] = round(total / acl_total, 4)
            prev[set_name] = total
        rows.append(row)
        print(row, flush=True)
    headers = list(rows[0])
    body = "\n".join([
        f"acl: {len(sets['acl'])} clips at {TARGET_CM} cm of ACL's {ACL_SHELL_CM:g} cm shell error; dev: "
        f"{len(sets['dev'])} dev clips, shell metric at 1e-4 of each clip's extent. Each row adds one "
        f"lever to the row above; the change is against that row. Run time {time.perf_counter() - started:.0f} s.",
        "", md_table(headers, [[r[h] for h in headers] for r in rows]), "",
        "Not built, so not in the table: rate-optimal step allocation (issue 12). RDO quantisation's encode "
        "time and its two estimates apart: `rdoq.md`. Segments cost bytes only on clips of at least 2,048 frames "
        "(seek times: `segments.md`).",
    ])
    write_results("levers", {"device": f"encoder: Warp {args.device}; {cpu_name()}", "rows": rows}, body,
                  "What each size lever buys")
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
