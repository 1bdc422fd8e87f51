"""The residual coders side by side: ctx (context-modelled, ``kernels.ctxcoder``) vs zstd-19 and rANS.

Residual streams come from today's encoder, read back through its public route (encode, unpack
the container, rebuild the layout from the header's joint modes, decode the payload):
- the 18 ACL clips as ``acl.py`` encodes them (metric shell, eps = 0.01 cm, shell 3 cm, both
  representations; "auto" keeps the smaller clip, as the encoder does);
- every dev clip at eps 0.01 (file units, default settings).

Per set: bits/value of the pooled H0 (one histogram per clip), the sum of per-stream H0, each
coder's payload bytes, ctx per stream kind (ideal code length of its bins) and its bins/value;
the lane grouping and the trained priors re-measured; coder speeds on the CPU in one run (the
wrappers clip by clip, and the ctx kernels over the whole set in one launch); the decode time of
the 1,950-frame CMU clip's payload. The design iterations measured with a prototype before the
kernel existed are listed with their bits/value.

    python benchmarks/coder.py [--limit N] [--repeats 3] [--clip-repeats 30]

Writes benchmarks/results/coder.json and coder.md.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

from _common import ACL_SHELL_CM, acl_table, best_time, cpu_name, md_table, require_dev_files, write_results

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, EncodedClip, Encoder  # noqa: E402
from mocap_archive.codec import varint  # noqa: E402
from mocap_archive.codec.entropy import (  # noqa: E402
    coder_from_id,
    entropy_bits,
    get_coder,
    per_stream_entropy_bits,
)
from mocap_archive.codec.format import ByteReader, unpack_container  # noqa: E402
from mocap_archive.codec.layout import Layout  # noqa: E402
from mocap_archive.devdata import dev_bvh_root  # noqa: E402
from mocap_archive.errors import MocapArchiveError, SettingsError  # noqa: E402
from mocap_archive.kernels import ctxcoder as cc  # noqa: E402
from mocap_archive.kernels.predict import StreamLayout  # noqa: E402
from mocap_archive.skeleton import Skeleton  # noqa: E402

try:
    get_coder("rans")
    CODERS: tuple[str, ...] = ("zstd", "rans", "ctx")
except SettingsError:  # constriction not installed
    CODERS = ("zstd", "ctx")
TARGET_CM = 0.01

# Measured with a numpy prototype of the adaptive models (ideal code length, -log2 p per bin)
# before the kernel existed, on the ACL set's "auto" residuals (zstd-19 2.205, per-stream H0
# 2.019 bits/value); each row changes the one before unless it says otherwise.
ITERATIONS = [
    ("zero flag, sign, Exp-Golomb-0 class in unary, raw low bits; no context; rate 5", 2.1397, None),
    ("+ context: class of abs e[n-1] (4 classes)", 2.1153, None),
    ("  context: class of abs e[n-1] (6 classes)", 2.1210, None),
    ("  context: class of abs e[n-1] + abs e[n-2] (6 classes)", 2.1065, None),
    ("  context: class of 2 abs e[n-1] + abs e[n-2] (8 classes)", 2.1201, None),
    ("+ count-based warm-up, rate min(log2(n + 2) - 1, 5)", 2.0408, None),
    ("  final rate 6 / 7", 2.0417, None),
    ("+ two estimators, rates 4 and 7, mean (5 and 8: 2.0384; without warm-up: 2.1334)", 2.0324, None),
    ("  first raw bit modelled (+0.24 bins/value)", 2.0185, None),
    ("  Exp-Golomb-1 binarisation", 2.0823, None),
    ("  4 unary-position contexts instead of 12", 2.0534, None),
    ("  8 magnitude classes (4: 2.0615)", 2.0260, None),
    ("+ sign context: sign of e[n-1]", 1.9614, None),
    ("  sign context: sign of e[n-1] x class of abs e[n-1]", 1.9541, None),
    ("+ sign context: signs of e[n-1] and e[n-2] (9)", 1.9516, 2.4882),
    ("  magnitude context also by 'same sign as e[n-1]'", 1.9658, None),
    ("  zero-flag context also by 'e[n-1] != 0'", 1.9603, None),
    ("+ sign-sign LMS predictor, order 2, weights in 1/64 (order 1: 1.9376)", 1.9275, 2.4480),
    ("  LMS with a 4x step for the first 32 values", 1.9271, 2.4465),
    ("  normalised LMS (step by the energy class)", 1.9531, None),
    ("  a joint's 3 streams in one lane, models shared", 1.9538, 2.4997),
    ("  ... with the sibling axis' class of the same frame as context (separate models)", 1.9627, None),
    ("  priors per stream kind instead of one set (dev cross-validated; one set: 2.4201)", None, 2.4169),
    ("  static per-clip tables, same contexts, ideal + side info (a fast table decoder)", 2.0247, 2.5283),
    ("  oracle AR(2) per stream on the residual (coefficients free), per-stream H0", 1.8488, 2.2417),
]


@dataclass
class ClipStreams:
    """One coded clip's residual streams, as the encoder handed them to its coder."""

    path: str
    frames: int
    streams: list[np.ndarray]
    kinds: list[str]
    zstd_payload: int


def residual_streams(path: str, coded: EncodedClip, skeleton: Skeleton) -> ClipStreams:
    c = unpack_container(coded.data)
    r = ByteReader(c.header)
    r.text()
    modes = r.array(skeleton.num_joints, "u1")
    layout = Layout(skeleton, modes & 0x0F, modes >> 4)
    if any(v in coded.predictors for v in ("ik", "ik-velocity")):
        raise ValueError("IK end-effector streams are not read back here")
    streams = coder_from_id(c.coder_id).decode(c.payload, [max(c.frames - 1, 0)] * layout.num_streams)
    return ClipStreams(path, c.frames, streams, [s.kind.name for s in layout.streams], coded.payload_bytes)


def acl_sets(limit: int) -> dict[str, list[ClipStreams]]:
    table = acl_table()[: limit or None]
    out: dict[str, list[ClipStreams]] = {"acl-local": [], "acl-two-angle": [], "acl-auto": []}
    for row in table:
        clip = read_bvh(dev_bvh_root() / row["path"])
        scale = row["scale_to_cm"]
        best = None
        for rep in ("local", "two-angle"):
            s = CodecSettings(error_bound=TARGET_CM / scale, metric="shell", shell_distance=ACL_SHELL_CM / scale,
                              representation=rep, predictor="auto")
            coded = Encoder(s).encode_batch([clip], device="cpu")[0]
            cs = residual_streams(row["path"], coded, clip.skeleton)
            out[f"acl-{rep}"].append(cs)
            if best is None or coded.size < best[0]:
                best = (coded.size, cs)
        out["acl-auto"].append(best[1])
    return out


def dev_set(limit: int) -> list[ClipStreams]:
    files = require_dev_files()[: limit or None]
    root = dev_bvh_root()
    clips = []
    for f in files:
        try:
            clips.append((f, read_bvh(f)))
        except MocapArchiveError:
            continue  # the dev corpus holds a few malformed files on purpose
    coded = Encoder(CodecSettings(error_bound=0.01)).encode_batch([c for _, c in clips], device="cpu")
    return [residual_streams(f.relative_to(root).as_posix(), e, c.skeleton)
            for (f, c), e in zip(clips, coded) if not isinstance(e, MocapArchiveError)]


def _flat(clips: list[ClipStreams], target: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All streams of ``clips`` end to end, lanes grouped per clip by ``target``."""
    lengths = [np.array([s.size for s in c.streams], np.int64) for c in clips]
    firsts, base = [np.zeros(1, np.int64)], 0
    for n in lengths:
        firsts.append(cc.group_lanes(n, target)[1:].astype(np.int64) + base)
        base += n.size
    n = np.concatenate(lengths) if lengths else np.zeros(0, np.int64)
    values = np.concatenate([s for c in clips for s in c.streams]) if n.size else np.zeros(0, np.int64)
    return values, np.cumsum(n) - n, n, np.concatenate(firsts)


def _lane_bytes(clips: list[ClipStreams], target: int) -> int:
    """Payload bytes of ``clips`` with lanes of ``target`` values (lane table included)."""
    values, start, length, first = _flat(clips, target)
    lanes = cc.LaneLayout(StreamLayout(start, length, np.ones(length.size), "cpu"), first)
    cap = cc.lane_capacity(lanes.values)
    out = wp.empty(int(cap.sum()), dtype=wp.uint8, device="cpu")
    nb, _ = cc.encode(wp.array(values, dtype=wp.int64), lanes, wp.array(np.cumsum(cap) - cap, dtype=wp.int64),
                      wp.array(cap, dtype=wp.int64), out)
    nb = nb.numpy()
    return int(nb.sum()) + len(varint.encode(nb.astype(np.uint64)))


def measure_set(name: str, clips: list[ClipStreams]) -> dict:
    values = sum(s.size for c in clips for s in c.streams)
    payload = {k: sum(len(get_coder(k).encode(c.streams)) for c in clips) for k in CODERS}
    assert payload["zstd"] == sum(c.zstd_payload for c in clips), "zstd payloads differ from the encoder's"
    pooled = sum(entropy_bits(c.streams) for c in clips)
    per_stream = sum(per_stream_entropy_bits(c.streams) for c in clips)
    v, start, length, _ = _flat(clips, 1)
    stats = cc.bin_stats(v, start, length, np.ones(length.size, np.int64), np.arange(length.size + 1))
    kinds = np.array([k for c in clips for k in c.kinds])
    per_kind = {}
    for k in sorted(set(kinds.tolist())):
        sel = kinds == k
        streams = [s for c in clips for s, kk in zip(c.streams, c.kinds) if kk == k]
        n = int(length[sel].sum())
        per_kind[k] = {"streams": int(sel.sum()), "values": n,
                       "h0_per_stream": per_stream_entropy_bits(streams) / max(n, 1),
                       "ctx_ideal": float(stats.bits[sel].sum()) / max(n, 1)}
    saved = cc._INIT_STATES.copy()  # the priors re-measured: uniform starting states instead
    cc._INIT_ARRAYS.clear()
    cc._INIT_STATES[:] = (cc._ONE // 2) | ((cc._ONE // 2) << 16)
    try:
        no_prior = _lane_bytes(clips, get_coder("ctx").LANE_VALUES)
    finally:
        cc._INIT_STATES[:] = saved
        cc._INIT_ARRAYS.clear()
    lanes = {str(t): _lane_bytes(clips, t) for t in (1, 4096, 16384, 1 << 40)}
    return {
        "set": name, "clips": len(clips), "values": values,
        "bits_per_value": {"h0_pooled": pooled / values, "h0_per_stream": per_stream / values,
                           **{k: 8 * b / values for k, b in payload.items()}},
        "payload_bytes": payload,
        "ctx_vs_zstd": payload["ctx"] / payload["zstd"],
        "ctx_bins_per_value": {"modelled": stats.modelled / values, "bypass": stats.bypass / values},
        "ctx_per_kind": per_kind,
        "ctx_lane_target_bytes": lanes,
        "ctx_without_priors_bytes": no_prior,
    }


def speeds(clips: list[ClipStreams], repeats: int) -> dict:
    """Values/s of each coder's wrapper clip by clip, and of the ctx kernels on the whole set."""
    values = sum(s.size for c in clips for s in c.streams)
    out = {}
    for k in CODERS:
        coder = get_coder(k)
        coded = [coder.encode(c.streams) for c in clips]
        enc = best_time(lambda: [coder.encode(c.streams) for c in clips], repeats)
        dec = best_time(lambda: [coder.decode(d, [s.size for s in c.streams]) for d, c in zip(coded, clips)], repeats)
        out[k] = {"encode_values_per_s": values / enc, "decode_values_per_s": values / dec, "encode_s": enc, "decode_s": dec}
    v, start, length, first = _flat(clips, get_coder("ctx").LANE_VALUES)
    lanes = cc.LaneLayout(StreamLayout(start, length, np.ones(length.size), "cpu"), first)
    cap = cc.lane_capacity(lanes.values)
    off = wp.array(np.cumsum(cap) - cap, dtype=wp.int64)
    capw = wp.array(cap, dtype=wp.int64)
    buf = wp.empty(int(cap.sum()), dtype=wp.uint8)
    vw = wp.array(v, dtype=wp.int64)
    nb, _ = cc.encode(vw, lanes, off, capw, buf)
    enc = best_time(lambda: cc.encode(vw, lanes, off, capw, buf), repeats)
    nbw = wp.array(nb.numpy(), dtype=wp.int64)
    dec = best_time(lambda: cc.decode(buf, off, nbw, lanes), repeats)
    out["ctx kernels, one launch"] = {"lanes": lanes.num_lanes, "encode_values_per_s": values / enc,
                                      "decode_values_per_s": values / dec, "encode_s": enc, "decode_s": dec}
    return out


def clip_decode(clips: list[ClipStreams], repeats: int) -> dict:
    """Payload decode time of the 1,950-frame CMU clip (else the longest cmu-cgspeed clip)."""
    cmu = [c for c in clips if c.path.startswith("cmu-cgspeed")]
    pick = next((c for c in cmu if c.frames == 1950), max(cmu or clips, key=lambda c: c.frames))
    lengths = [s.size for s in pick.streams]
    out = {"path": pick.path, "frames": pick.frames, "streams": len(pick.streams), "values": int(sum(lengths))}
    for k in CODERS:
        coder = get_coder(k)
        data = coder.encode(pick.streams)
        coder.decode(data, lengths)
        t = best_time(lambda: coder.decode(data, lengths), repeats)
        cpu = float("inf")
        for _ in range(repeats):
            t0 = time.thread_time()
            coder.decode(data, lengths)
            cpu = min(cpu, time.thread_time() - t0)
        out[k] = {"bytes": len(data), "decode_ms": 1e3 * t, "decode_cpu_ms": 1e3 * cpu}
    v, start, length, first = _flat([pick], get_coder("ctx").LANE_VALUES)
    st = cc.bin_stats(v, start, length, np.ones(length.size, np.int64), first)
    out["ctx_bins_per_value"] = {"modelled": st.modelled / v.size, "bypass": st.bypass / v.size}
    return out


def report(sets: dict[str, dict], speed: dict, clip: dict) -> tuple[str, bool]:
    rows = []
    for s in sets.values():
        b = s["bits_per_value"]
        rows.append([s["set"], s["clips"], s["values"], b["h0_pooled"], b["h0_per_stream"], *(b[k] for k in CODERS),
                     *(s["payload_bytes"][k] for k in CODERS), s["ctx_vs_zstd"],
                     s["ctx_bins_per_value"]["modelled"], s["ctx_bins_per_value"]["bypass"]])
    kinds = [[s["set"], k, d["streams"], d["values"], d["h0_per_stream"], d["ctx_ideal"]]
             for s in sets.values() for k, d in s["ctx_per_kind"].items()]
    ablation = [[s["set"], *(8 * s["ctx_lane_target_bytes"][t] / s["values"] for t in s["ctx_lane_target_bytes"]),
                 8 * s["ctx_without_priors_bytes"] / s["values"], s["bits_per_value"]["ctx"]] for s in sets.values()]
    wins = all(sets[k]["ctx_vs_zstd"] < 1 for k in ("acl-auto", "dev"))
    fast = min(clip["ctx"]["decode_ms"], clip["ctx"]["decode_cpu_ms"]) < 1.0
    default = wins and fast
    verdict = (
        f"**ctx {'becomes' if default else 'does not become'} the default coder.** It codes the residuals "
        f"{100 * (1 - sets['acl-auto']['ctx_vs_zstd']):.1f} % smaller than zstd-19 on the ACL set and "
        f"{100 * (1 - sets['dev']['ctx_vs_zstd']):.1f} % smaller on the dev corpus "
        f"({'wins on both' if wins else 'not a win on both'}), but the {clip['frames']}-frame CMU clip's payload "
        f"({clip['values']} values) decodes in {clip['ctx']['decode_ms']:.2f} ms (zstd {clip['zstd']['decode_ms']:.2f} ms, "
        f"CPU time {clip['ctx']['decode_cpu_ms']:.2f} vs {clip['zstd']['decode_cpu_ms']:.2f} ms), "
        + ("under the 1 ms asked." if fast else "not under the ~1 ms asked: the default stays zstd.")
    )
    md = [
        verdict, "",
        "## Bits per residual value and payload bytes", "",
        "pooled H0: one histogram per clip; per-stream H0: the bound of a static model per stream (no model cost); "
        "zstd = zstd-19 as the encoder codes today; ctx bins: modelled (range-coder steps) and bypass (raw bits) per value.", "",
        md_table(["set", "clips", "values", "H0 pooled", "H0 per stream", *(f"{k} bits/v" for k in CODERS),
                  *(f"{k} B" for k in CODERS), "ctx / zstd", "ctx modelled bins/v", "ctx raw bits/v"], rows),
        "", "## ctx per stream kind (ideal code length of its bins, one lane a stream)", "",
        md_table(["set", "kind", "streams", "values", "H0 per stream", "ctx bits/value"], kinds),
        "", "## Lane grouping and priors, re-measured (ctx bits/value, lane table included)", "",
        "Lanes are runs of consecutive streams of at least this many values; 16384 is the format's. Without priors: "
        "every bit model starts at 1/2 with count 0.", "",
        md_table(["set", "1 (a stream a lane)", "4096", "16384", "a clip a lane", "16384, no priors", "ctx (coder)"], ablation),
        "", "## Speed on the CPU (values/s, one run side by side)", "",
        md_table(["coder", "encode values/s", "decode values/s", "encode s", "decode s"],
                 [[k, d["encode_values_per_s"], d["decode_values_per_s"], d["encode_s"], d["decode_s"]] for k, d in speed.items()]),
        "", "Coders through their `StreamCoder` wrappers, clip by clip over the dev set; the last row runs the ctx "
        "kernels once over every dev clip's lanes (the device pipeline's call).", "",
        f"## Decode of one clip's payload: {clip['path']} ({clip['frames']} frames, {clip['streams']} streams, {clip['values']} values)", "",
        md_table(["coder", "bytes", "decode ms (wall, best)", "decode ms (CPU time, best)"],
                 [[k, clip[k]["bytes"], clip[k]["decode_ms"], clip[k]["decode_cpu_ms"]] for k in CODERS]),
        "", f"ctx bins per value on it: {clip['ctx_bins_per_value']['modelled']:.3f} modelled, "
        f"{clip['ctx_bins_per_value']['bypass']:.3f} raw. Measured with cachegrind on that clip (one decode): ctx "
        "about 340 instructions and 1.3 mispredicted branches per value, zstd 39 instructions per value; a C port of "
        "the same decoder (gcc -O2) ran 280 instructions per value at the same speed as the Warp kernel, so the cost "
        "is the adaptive binary model itself (about 2.8 modelled bins a value, each a probability lookup, a range-coder "
        "step and two estimator updates), not Warp's code generation. A static table decoder would be the way to 1 ms; "
        "see the last iterations below.", "",
        "## Design iterations (prototype, ideal code length, ACL 'auto' residuals; dev where measured)", "",
        md_table(["change", "ACL bits/value", "dev bits/value"],
                 [[d, "-" if a is None else a, "-" if b is None else b] for d, a, b in ITERATIONS]),
        "", "Reference points: zstd-19 2.205 / 2.761, per-stream H0 2.019 / 2.393 bits/value (ACL / dev). Kept: the "
        "rows marked +. Then, measured on the kernel itself: raw bits in a bit string of their own read from the lane's "
        "end (0.85 fewer coder steps a value) with a whole flush (+0.3 % at 4096-value lanes), trained priors (above), "
        "lanes of 16,384 values.",
    ]
    return "\n".join(md), default


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, default=0, help="only the first N clips of each set")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs over a whole set (best kept)")
    parser.add_argument("--clip-repeats", type=int, default=30, help="timed decodes of the CMU clip (best kept)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    if not acl_table():
        print("SKIPPED: acl-on-dev-clips.csv not found")
        return
    clips = acl_sets(args.limit)
    clips["dev"] = dev_set(args.limit)
    print(f"residuals read back in {time.perf_counter() - t0:.0f} s", flush=True)
    sets = {}
    for name, cl in clips.items():
        sets[name] = measure_set(name, cl)
        print(name, {k: round(v, 4) for k, v in sets[name]["bits_per_value"].items()}, flush=True)
    speed = speeds(clips["dev"], args.repeats)
    clip = clip_decode(clips["dev"], args.clip_repeats)
    md, default = report(sets, speed, clip)
    write_results("coder", {"device": cpu_name(), "sets": sets, "speed": speed, "clip_decode": clip,
                            "ctx_becomes_default": default,
                            "iterations": [{"change": d, "acl_bits_per_value": a, "dev_bits_per_value": b} for d, a, b in ITERATIONS],
                            "seconds": time.perf_counter() - t0},
                  md, "Residual coders: ctx vs zstd-19 and rANS")
    print(md.split("\n")[0])


if __name__ == "__main__":
    main()
