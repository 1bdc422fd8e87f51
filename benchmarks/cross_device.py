"""An archive packed on a GPU decodes on a CPU-only machine within the bound.

Two steps, run on two machines::

    # on the GPU machine
    python benchmarks/cross_device.py pack --device cuda -o $OUT/gpu.mca
    # back here, on the CPU
    python benchmarks/cross_device.py check gpu.mca

``check`` decodes every clip with the numpy decoder, compares its world positions (or shell
vertices) with the original BVH files, and writes ``benchmarks/results/cross-device.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from _common import RESULTS, command_line  # also makes mocap_archive.kernels importable from a bare checkout

from mocap_archive.archive import Archive, pack
from mocap_archive.bvh import read_bvh
from mocap_archive.codec import CodecSettings
from mocap_archive.devdata import DEV_DATA_MISSING, dev_bvh_root
from mocap_archive.metrics import bounded_error

SUBSETS = ("cmu-cgspeed-120hz", "bandai-namco-1", "deep-motion-editing", "mocapnet")


def _pack(args: argparse.Namespace) -> int:
    root = dev_bvh_root()
    if root is None:
        print(DEV_DATA_MISSING, file=sys.stderr)
        return 1
    settings = CodecSettings(error_bound=args.error_bound, metric=args.metric)
    t0 = time.perf_counter()
    report = pack([root / s for s in SUBSETS], args.output, settings=settings, device=args.device)
    print(json.dumps({"device": args.device, "seconds": time.perf_counter() - t0, **report.totals()}, default=str))
    return 0 if report.ok else 1


def _check(args: argparse.Namespace) -> int:
    root = dev_bvh_root()
    if root is None:
        print(DEV_DATA_MISSING, file=sys.stderr)
        return 1
    lib = Archive.open(args.archive)
    verify = lib.verify()
    table = lib.query(columns=["clip_id", "source_path", "error_bound", "metric"]).to_pylist()
    rows, worst_ratio = [], 0.0
    for row in table:
        rel = row["source_path"].split("/bvh/", 1)[-1]
        original = read_bvh(root / rel)
        decoded = lib.decode(row["clip_id"])
        err = bounded_error(original.world(), decoded.world(), row["metric"], CodecSettings().shell_distance)
        worst_ratio = max(worst_ratio, err / row["error_bound"])
        rows.append({"clip_id": row["clip_id"], "max_error": err, "bound": row["error_bound"]})
    ok = verify.ok and worst_ratio <= 1.0
    result = {
        "command": command_line(),
        "decoded_on": f"CPU ({platform.processor() or platform.machine()}), numpy decoder",
        "archive": Path(args.archive).name,
        "clips": len(rows),
        "verify_ok": verify.ok,
        "worst_error_over_bound": worst_ratio,
        "all_within_bound": ok,
        "clips_detail": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "cross-device.json").write_text(json.dumps(result, indent=2))
    lines = [
        "# GPU-packed archive decoded on the CPU",
        "",
        f"Command: `{result['command']}`; decoded on {result['decoded_on']}.",
        "",
        f"{len(rows)} clips; verify ok: {verify.ok}; worst max error / bound: {worst_ratio:.4f}; "
        f"all within bound: {ok}.",
        "",
        "| clip | max error | bound |",
        "|---|---|---|",
    ] + [f"| {r['clip_id']} | {r['max_error']:.6g} | {r['bound']} |" for r in rows]
    (RESULTS / "cross-device.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:5]))
    return 0 if ok else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="step", required=True)
    p = sub.add_parser("pack")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--device", default="cuda")
    p.add_argument("--error-bound", type=float, default=0.01)
    p.add_argument("--metric", default="shell")
    c = sub.add_parser("check")
    c.add_argument("archive")
    args = parser.parse_args()
    return _pack(args) if args.step == "pack" else _check(args)


if __name__ == "__main__":
    sys.exit(main())
