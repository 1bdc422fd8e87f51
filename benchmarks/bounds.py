"""The error bound holds on every dev clip, at several bounds and both metrics.

Every dev clip that loads is encoded at each eps (relative to the clip's extent, so cm, inch
and metre files are treated alike) with the position and the shell metric, decoded with the
numpy decoder, and its max error measured against the original file. Writes
``benchmarks/results/bounds.{json,md}``.

    python benchmarks/bounds.py [--device cpu] [--rel 1e-3,1e-4,1e-5] [--coder NAME] [--rdoq MODE]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from _common import clip_extent, cpu_name, md_table, results_name, write_results

from mocap_archive.bvh import read_bvh
from mocap_archive.codec import CodecSettings, Encoder, decode
from mocap_archive.codec.entropy import DEFAULT_CODER, coder_names
from mocap_archive.codec.settings import RDOQ
from mocap_archive.devdata import DEV_DATA_MISSING, dev_bvh_files
from mocap_archive.errors import MocapArchiveError
from mocap_archive.metrics import bounded_error


def _measured(clip, data: bytes, settings: CodecSettings) -> float:
    return bounded_error(clip.world(), decode(data, clip.skeleton).world(), settings.metric, settings.shell_distance)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device of the encoder, or 'numpy'")
    parser.add_argument("--rel", default="1e-3,1e-4,1e-5", help="eps as fractions of each clip's extent")
    parser.add_argument("--coder", choices=coder_names(), default=DEFAULT_CODER,
                        help="entropy coder (another than the default names the results bounds-CODER)")
    parser.add_argument("--rdoq", choices=RDOQ, default="off",
                        help="RDO quantisation (CodecSettings.rdoq); names the results bounds[-CODER][-rdoq]")
    args = parser.parse_args()
    files = dev_bvh_files()
    if not files:
        print(DEV_DATA_MISSING, file=sys.stderr)
        return 1
    device = None if args.device == "numpy" else args.device
    clips, refused = [], 0
    for f in files:
        try:
            clips.append(read_bvh(f))
        except MocapArchiveError:
            refused += 1
    extents = [clip_extent(c) for c in clips]
    rows, started = [], time.perf_counter()
    worst_overall = 0.0
    for rel in (float(r) for r in args.rel.split(",")):
        for metric in ("position", "shell"):
            ratios = []
            for clip, extent in zip(clips, extents):
                eps = rel * extent
                settings = CodecSettings(error_bound=eps, metric=metric, shell_distance=0.03 * extent, coder=args.coder,
                                         rdoq=args.rdoq)
                coded = Encoder(settings).encode_batch([clip], device=device)[0]
                if isinstance(coded, Exception):
                    raise coded
                ratios.append(_measured(clip, coded.data, settings) / eps)
            worst = max(ratios)
            worst_overall = max(worst_overall, worst)
            rows.append({"eps / extent": rel, "metric": metric, "clips": len(ratios),
                         "max error / eps": round(worst, 7), "median": round(float(np.median(ratios)), 4),
                         "all within": worst <= 1.0})
    summary = (f"{len(clips)} dev clips ({refused} refused by the reader), {len(rows)} settings, "
               f"{time.perf_counter() - started:.0f} s; worst max error / eps {worst_overall:.7f}: "
               f"{'the bound held on every clip' if worst_overall <= 1 else 'BOUND BROKEN'}.")
    headers = list(rows[0])
    body = "\n".join([
        summary, "",
        f"Coder {args.coder}, RDO quantisation {args.rdoq}. eps is relative to each clip's extent; shell "
        "vertices at 3 % of the extent; errors measured on the numpy decoder's output against the original file.", "",
        md_table(headers, [[r[h] for h in headers] for r in rows]),
    ])
    name = results_name("bounds", args.coder, "" if args.rdoq == "off" else "rdoq")
    record = {"device": f"encoder: Warp {args.device}; {cpu_name()}", "coder": args.coder, "rdoq": args.rdoq,
              "rows": rows, "summary": summary}
    write_results(name, record, body, "The error bound on every dev clip")
    print(summary)
    return 0 if worst_overall <= 1 else 1


if __name__ == "__main__":
    sys.exit(main())
