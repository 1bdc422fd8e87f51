"""Our size against ACL's on the 18 clips of acl-on-dev-clips.csv, in ACL's own measures.

Two bounds per clip, both on ACL's shell error (vertices 3 cm out along each bone's axes):
(a) ACL's own measured max error on that clip, (b) 0.01 cm on every clip (ACL's target, which
it overshoots on most clips). Representations local, two-angle and auto (the smaller of the two,
as ``representation="auto"`` picks), predictor auto. Ratio = ACL raw (bones x frames x 40) / our
coded clip bytes; the max shell error is re-measured in cm on the decoded clip.

    python benchmarks/acl.py [--limit N] [--coder NAME] [--rdoq off|units|context|both] [--device numpy|cpu|cuda]

Writes benchmarks/results/acl.json and acl.md.
"""

from __future__ import annotations

import argparse
import time

from _common import ACL_SHELL_CM, acl_clips, cpu_name, md_table, measured_errors, results_name, write_results

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, Encoder  # noqa: E402
from mocap_archive.codec.settings import RDOQ  # noqa: E402
from mocap_archive.codec.entropy import DEFAULT_CODER, coder_names  # noqa: E402
from mocap_archive.devdata import dev_bvh_root  # noqa: E402
from mocap_archive.metrics import acl_raw_bytes  # noqa: E402

TARGET_CM = 0.01
REPS = ("local", "two-angle")


def run_clip(row: dict, coder: str = DEFAULT_CODER, rdoq: str = "off", device: str | None = None) -> dict:
    clip = read_bvh(dev_bvh_root() / row["path"])
    scale = row["scale_to_cm"]
    ours_raw = acl_raw_bytes(clip.skeleton.num_joints, clip.num_frames)
    out = {"path": row["path"], "bones": row["bones"], "frames": clip.num_frames, "raw_bytes": row["raw_bytes"],
           "raw_bytes_ours": ours_raw, "acl_bytes": row["compressed_bytes"], "acl_ratio": row["ratio"],
           "acl_max_error_cm": row["max_error_cm"], "scale_to_cm": scale, "bounds": {}}
    for bound, bound_cm in (("acl", row["max_error_cm"]), ("0.01cm", TARGET_CM)):
        res = {}
        for rep in REPS:
            s = CodecSettings(error_bound=bound_cm / scale, metric="shell", shell_distance=ACL_SHELL_CM / scale,
                              representation=rep, predictor="auto", coder=coder, rdoq=rdoq)
            t0 = time.perf_counter()
            enc = Encoder(s).encode_batch([clip], device)[0]
            if isinstance(enc, Exception):
                raise enc
            seconds = time.perf_counter() - t0
            err = measured_errors(clip, enc.data, ACL_SHELL_CM / scale)
            res[rep] = {"bytes": enc.size, "ratio": row["raw_bytes"] / enc.size, "vs_acl": enc.size / row["compressed_bytes"],
                        "max_shell_cm": err["max_shell"] * scale, "encoder_max_shell_cm": enc.max_error * scale,
                        "within_bound": err["max_shell"] * scale <= bound_cm * (1 + 1e-9), "encode_s": seconds}
        best = min(REPS, key=lambda r: res[r]["bytes"])
        res["auto"] = dict(res[best], chose=best)
        out["bounds"][bound] = {"bound_cm": bound_cm, **res}
    return out


def totals(clips: list[dict], bound: str) -> dict:
    raw = sum(c["raw_bytes"] for c in clips)
    acl = sum(c["acl_bytes"] for c in clips)
    t = {"raw_bytes": raw, "acl_bytes": acl, "acl_ratio": raw / acl}
    for rep in (*REPS, "auto"):
        ours = sum(c["bounds"][bound][rep]["bytes"] for c in clips)
        t[rep] = {"bytes": ours, "ratio": raw / ours, "vs_acl": ours / acl,
                  "max_shell_cm": max(c["bounds"][bound][rep]["max_shell_cm"] for c in clips),
                  "clips_within": sum(c["bounds"][bound][rep]["within_bound"] for c in clips)}
    return t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, default=0, help="only the first N clips of the table")
    parser.add_argument("--coder", choices=coder_names(), default=DEFAULT_CODER,
                        help="entropy coder; a non-default one writes acl-CODER.{json,md}")
    parser.add_argument("--rdoq", choices=RDOQ, default="off",
                        help="RDO quantisation (CodecSettings.rdoq); other than off writes acl[-CODER]-rdoq.{json,md}")
    parser.add_argument("--device", default="numpy", help="Warp device of the encoder, or numpy (the reference)")
    args = parser.parse_args()
    device = None if args.device == "numpy" else args.device
    table = acl_clips(args.limit)
    if table is None:
        return
    t0 = time.perf_counter()
    clips = []
    for row in table:
        clips.append(run_clip(row, args.coder, args.rdoq, device))
        b = clips[-1]["bounds"]["0.01cm"]["auto"]
        print(f"{row['path']}: 0.01 cm auto {b['bytes']} B ({b['vs_acl']:.2f}x ACL), max {b['max_shell_cm']:.4f} cm", flush=True)
    tot = {b: totals(clips, b) for b in ("acl", "0.01cm")}
    mismatch = [c["path"] for c in clips if c["raw_bytes"] != c["raw_bytes_ours"]]

    b = tot["0.01cm"]["auto"]
    third = tot["0.01cm"]["acl_bytes"] / 3
    verdict = (
        f"**Aim (b), a third of ACL's size at 0.01 cm shell max on every clip: "
        f"{'met' if b['bytes'] <= third else 'not met'}.** Our total is {b['bytes']} B = {b['vs_acl']:.3f}x ACL's "
        f"{tot['0.01cm']['acl_bytes']} B (ratio {b['ratio']:.1f}:1 vs ACL's {tot['0.01cm']['acl_ratio']:.1f}:1); a third "
        f"would be {third:.0f} B, so we are {b['bytes'] / third:.2f}x the aim "
        + ("(" + f"{(1 - third / b['bytes']) * 100:.0f} % of our bytes still to cut)." if b['bytes'] > third else "(done).")
        + f" This while holding 0.01 cm on {b['clips_within']}/{len(clips)} clips (measured max "
        f"{b['max_shell_cm']:.4f} cm); ACL's figures hold only its own max error (up to "
        f"{max(c['acl_max_error_cm'] for c in clips):.4f} cm)."
    )
    a = tot["acl"]["auto"]
    rows = []
    for c in clips:
        ra, rb = c["bounds"]["acl"], c["bounds"]["0.01cm"]
        rows.append([c["path"], c["frames"], c["acl_bytes"], c["acl_ratio"], c["acl_max_error_cm"],
                     ra["local"]["bytes"], ra["two-angle"]["bytes"], ra["auto"]["ratio"], ra["auto"]["vs_acl"], ra["auto"]["max_shell_cm"],
                     rb["local"]["bytes"], rb["two-angle"]["bytes"], rb["auto"]["ratio"], rb["auto"]["vs_acl"], rb["auto"]["max_shell_cm"]])
    md = [
        f"{len(clips)} clips of acl-on-dev-clips.csv; ACL v2.1 default figures from that table; ours: metric shell "
        f"at 3 cm, predictor auto, coder {args.coder}{'-19' if args.coder == 'zstd' else ''}, gain search on, RDO quantisation {args.rdoq}; encoder {args.device}. Run time {time.perf_counter() - t0:.0f} s.",
        "", verdict, "",
        f"(a) at ACL's own max error per clip: auto total {a['bytes']} B = {a['vs_acl']:.3f}x ACL "
        f"(ratio {a['ratio']:.1f}:1 vs {tot['acl']['acl_ratio']:.1f}:1), measured max within its bound on "
        f"{a['clips_within']}/{len(clips)} clips.", "",
        "## Totals", "",
        md_table(["bound", "rep", "bytes", "ratio", "ours / ACL", "max shell cm", "clips within"],
                 [[bd, rep, t[rep]["bytes"], t[rep]["ratio"], t[rep]["vs_acl"], t[rep]["max_shell_cm"], t[rep]["clips_within"]]
                  for bd, t in tot.items() for rep in (*REPS, "auto")]
                 + [[bd, "ACL", t["acl_bytes"], t["acl_ratio"], 1.0, "-", "-"] for bd, t in tot.items()]),
        "", "## Per clip (bytes; ratio = ACL raw / bytes; max shell measured on the decoded clip, cm)", "",
        md_table(["clip", "frames", "ACL B", "ACL ratio", "ACL max cm",
                  "(a) local B", "(a) two-angle B", "(a) auto ratio", "(a) auto/ACL", "(a) max cm",
                  "(b) local B", "(b) two-angle B", "(b) auto ratio", "(b) auto/ACL", "(b) max cm"], rows),
        "", ("Raw sizes: our bones x frames x 40 equals the table's raw_bytes on every clip."
             if not mismatch else f"Raw size differs from the table on: {', '.join(mismatch)} (the table's is used)."),
    ]
    name = results_name("acl", args.coder, "" if args.rdoq == "off" else "rdoq")
    record = {"device": cpu_name(), "encoder": args.device, "coder": args.coder, "rdoq": args.rdoq,
              "verdict": verdict, "totals": tot, "clips": clips}
    write_results(name, record,
                  "\n".join(md), "Against ACL on its 18 dev clips")
    print("\n".join(md[:6]))


if __name__ == "__main__":
    main()
