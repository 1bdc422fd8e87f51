"""The residual coders side by side: ctx (context-modelled rANS, ``kernels.ctxcoder``) vs zstd-19 and rANS.

Residual streams come from today's encoder, read back through its public route (encode, unpack
the container, rebuild the layout from the header's joint modes, decode the payload):
- the 18 ACL clips as ``acl.py`` encodes them (metric shell, eps = 0.01 cm, shell 3 cm, both
  representations; "auto" keeps the smaller clip, as the encoder does);
- every dev clip at eps 0.01 (file units, default settings).

Per set: bits/value of the pooled H0 (one histogram per clip), the sum of per-stream H0, each
coder's payload bytes, ctx per stream kind (ideal code length) and its letters and raw bits a
value; the lane grouping and the trained priors re-measured; coder speeds on the CPU in one run
(the wrappers clip by clip, and the ctx kernels over the whole set in one launch); the decode of
the 1,950-frame CMU clip's payload and the decode of that clip by id, the coders alternating run
by run (wall and CPU time). The design iterations measured with prototypes are listed with
their bits/value.

    python benchmarks/coder.py [--limit N] [--repeats 3] [--clip-repeats 200]
    python benchmarks/coder.py --fit-priors    # print kernels.ctxcoder._PRIOR_CUM from the dev set

Writes benchmarks/results/coder.json and coder.md.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from _common import ACL_SHELL_CM, acl_table, best_time, cpu_name, md_table, require_dev_files, write_results

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402
import zstandard  # noqa: E402

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, Decoder, EncodedClip, Encoder  # noqa: E402
from mocap_archive.codec import varint  # noqa: E402
from mocap_archive.codec.entropy import (  # noqa: E402
    StreamCoder,
    ZstdStreamCoder,
    coder_from_id,
    entropy_bits,
    get_coder,
    per_stream_entropy_bits,
)
from mocap_archive.codec.clips import parse_clip  # noqa: E402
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

# The first design (adaptive binary models, range coder), measured with a numpy prototype
# (ideal code length, -log2 p per bin) on the ACL set's "auto" residuals (zstd-19 2.205,
# per-stream H0 2.019 bits/value); each row changes the one before unless it says otherwise.
BINARY_ITERATIONS = [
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
# The coder today (one adaptive letter a value, rANS), measured with a C prototype (ideal code
# length; priors fitted on one half of each set's clips, coding the other half), same sets;
# predictor, sign contexts and raw low bits as in the binary design.
RANS_ITERATIONS = [
    ("16-letter class symbol (escape at 15), an adaptive table per context (class of abs e[n-1] + abs e[n-2], 6); "
     "rate min(log2(n + 2) - 1, 5), count 6; sign modelled (9 contexts)", 1.9101, 2.4320),
    ("+ rate cap 6 (cap 4: +1.3 %; cap 7: same)", 1.9057, 2.4272),
    ("  two tables a context, rates 4 and 7, averaged (in-sample: -0.05 %)", None, None),
    ("+ 8 contexts", 1.9004, 2.4209),
    ("+ prior count 14 (first rate 4)", 1.8985, 2.4154),
    ("  rate by position in the stream instead of a count a context", 1.9036, 2.4216),
    ("  without the LMS predictor", 1.9252, 2.4586),
    ("+ context: the larger class of e[n-1], e[n-2] (off the decoder's critical path)", 1.8935, 2.4083),
    ("  10 contexts", 1.8932, 2.4057),
    ("  sign folded into the letter (32 letters, contexts x sign of e[n-1]; in-sample)", 1.9405, 2.4666),
    ("+ sign as a raw bit (one rANS step fewer for 45 % of the values)", 1.9071, 2.4225),
    ("+ a raw flag a stream, set when every value is zero (then nothing else): priors refitted without them", None, 2.4192),
]
# Decode of the CMU clip's payload (204,645 values), best CPU time of 100-300 runs on the
# 2-core CPU while other jobs ran (old binary design: 7.3-9.8 ms in the same runs).
SPEED_ITERATIONS = [
    ("pure Warp kernel (vector types for the table search and update)", 6.0),
    ("decoder's loop as a native snippet: SIMD compare + popcount search, one multiply, no division", 2.64),
    ("+ contexts from classes (no magnitudes), rate from a count by one bit scan", 2.25),
    ("+ two lanes a CPU thread, interleaved (their dependency chains overlap)", 1.95),
    ("+ the predictor as a second pass over each decoded stream (fewer live registers)", 1.87),
    ("+ all-zero streams skipped (44 % of this clip's values)", 1.39),
    ("+ raw bits by one 64-bit load from the lane's end instead of a byte refill loop", 1.33),
    ("+ a thread's lanes two slots at a time, a slot whose lane runs out taking the next (A/B in one run: 1.18 vs 1.25)", 1.26),
    ("+ the rANS renormalisation as a select, not a branch (A/B in one run: best 1.14 vs 1.28, p50 1.35 vs 1.49)", 1.14),
]


@dataclass
class ClipStreams:
    """One coded clip's residual streams, as the encoder handed them to its coder: a list of
    streams a segment (a clip of up to ``--segment-frames`` frames has one)."""

    path: str
    frames: int
    segments: list[list[np.ndarray]]
    kinds: list[str]
    zstd_payload: int

    @cached_property
    def streams(self) -> list[np.ndarray]:
        """Each stream over the whole clip, its segments' pieces end to end."""
        return [np.concatenate(column) for column in zip(*self.segments)]

    def payload_bytes(self, coder: StreamCoder) -> int:
        """The clip's payload with ``coder``: its segments coded one after the other."""
        return sum(len(coder.encode(part)) for part in self.segments)


def residual_streams(path: str, coded: EncodedClip, skeleton: Skeleton) -> ClipStreams:
    """The clip's residual streams as its payload codes them (its segments' one after the other)."""
    if any(v in coded.predictors for v in ("ik", "ik-velocity")):
        raise ValueError("IK end-effector streams are not read back here")
    clip = parse_clip(coded.data, skeleton)
    parts = [seg.coder.decode(seg.payload, [max(seg.frames - 1, 0)] * seg.num_streams)
             for seg in (clip.segment(j) for j in range(clip.num_segments))]
    return ClipStreams(path, clip.frames, parts, [s.kind.name for s in clip.layout.streams], coded.payload_bytes)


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
    payload = {k: sum(c.payload_bytes(get_coder(k)) for c in clips) for k in CODERS}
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
    saved = cc._INIT_ROWS  # the priors re-measured: flat tables (every letter 1/16) instead
    cc._INIT_ROWS = cc._model_rows(np.arange(1, cc._SYMBOLS) * (cc._ADAPT // cc._SYMBOLS + 1), 0)
    try:
        no_prior = _lane_bytes(clips, get_coder("ctx").LANE_VALUES)
    finally:
        cc._INIT_ROWS = saved
    lanes = {str(t): _lane_bytes(clips, t) for t in (1, 4096, 16384, 1 << 40)}
    zero = sum(s.size for c in clips for s in c.streams if not s.any())
    return {
        "set": name, "clips": len(clips), "values": values,
        "bits_per_value": {"h0_pooled": pooled / values, "h0_per_stream": per_stream / values,
                           **{k: 8 * b / values for k, b in payload.items()}},
        "payload_bytes": payload,
        "ctx_vs_zstd": payload["ctx"] / payload["zstd"],
        "ctx_per_value": {"letters": stats.modelled / values, "raw_bits": stats.bypass / values,
                          "in_zero_streams": zero / values},
        "ctx_per_kind": per_kind,
        "ctx_lane_target_bytes": lanes,
        "ctx_without_priors_bytes": no_prior,
    }


def fit_priors(clips: list[ClipStreams]) -> np.ndarray:
    """``kernels.ctxcoder._PRIOR_CUM`` from these clips' coded letters (0.5 added to every count)."""
    v, start, length, _ = _flat(clips, 1)
    ctx, letter = cc.letters(v, start, length, np.ones(length.size, np.int64))
    counts = np.full((cc.NUM_CONTEXTS, cc._SYMBOLS), 0.5)
    np.add.at(counts, (ctx, letter), 1)
    cum = np.cumsum(counts, axis=1) / counts.sum(axis=1, keepdims=True)
    return np.rint(cum[:, :-1] * cc._ADAPT).astype(np.int64) + np.arange(1, cc._SYMBOLS)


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


class _StockZstd(ZstdStreamCoder):
    """The zstd coder with zstd's own parameters for its level (what ``compression_parameters``
    departs from)."""

    def _parameters(self, small_values: bool) -> zstandard.ZstdCompressionParameters:
        return zstandard.ZstdCompressionParameters.from_level(self.level, format=self.frame_format,
                                                              write_content_size=True)


def zstd_parameters(sets: dict[str, list[ClipStreams]], repeats: int) -> list[dict]:
    """Payload bytes and encode time of each set at level 19, with zstd's parameters and with
    the coder's (``entropy.compression_parameters``), the two taking turns."""
    out = []
    for name, clips in sets.items():
        coders = {"stock": _StockZstd(19), "coder": ZstdStreamCoder(19)}
        row = {"set": name}
        times: dict[str, list[float]] = {label: [] for label in coders}
        for _ in range(repeats):
            for label, coder in coders.items():
                t = time.perf_counter()
                row[f"{label} B"] = sum(c.payload_bytes(coder) for c in clips)
                times[label].append(time.perf_counter() - t)
        for label in coders:
            row[f"{label} s"] = min(times[label])
        out.append(row)
    return out


def _alternating(calls: dict[str, Callable[[], Any]], repeats: int) -> dict[str, dict]:
    """Wall and CPU times (ms) of each call, the calls taking turns run after run (the machine
    is shared: a load spike hits all of them alike)."""
    for fn in calls.values():
        fn()
    wall: dict[str, list[float]] = {k: [] for k in calls}
    cpu: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(repeats):
        for k, fn in calls.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(1e3 * (time.perf_counter() - t0))
            cpu[k].append(1e3 * (time.process_time() - c0))
    return {k: {"p50_ms": float(np.median(wall[k])), "p99_ms": float(np.percentile(wall[k], 99)),
                "min_ms": float(np.min(wall[k])), "cpu_p50_ms": float(np.median(cpu[k])), "cpu_min_ms": float(np.min(cpu[k]))}
            for k in calls}


def _cmu_clip(clips: list[ClipStreams]) -> ClipStreams:
    """The 1,950-frame CMU clip (else the longest cmu-cgspeed clip)."""
    cmu = [c for c in clips if c.path.startswith("cmu-cgspeed")]
    return next((c for c in cmu if c.frames == 1950), max(cmu or clips, key=lambda c: c.frames))


def clip_decode(clips: list[ClipStreams], repeats: int) -> dict:
    """The CMU clip's payload through each coder's ``decode`` (arrays a stream) and
    ``decode_into`` (the decoder's call: rows of its buffer); ctx on one and two threads."""
    pick = _cmu_clip(clips)
    lengths = [s.size for s in pick.streams]
    n = lengths[0]
    out = {"path": pick.path, "frames": pick.frames, "streams": len(pick.streams), "values": int(sum(lengths))}
    coders = {k: get_coder(k, **({"threads": 1} if k == "ctx" else {})) for k in CODERS}
    coders["ctx, 2 threads"] = get_coder("ctx", threads=2)
    data = {k: c.encode(pick.streams) for k, c in coders.items()}
    rows = np.zeros((len(lengths), n + 1), np.int64)
    calls = {}
    for k, c in coders.items():
        calls[f"{k}: decode"] = lambda c=c, d=data[k]: c.decode(d, lengths)
        calls[f"{k}: decode_into"] = lambda c=c, d=data[k]: c.decode_into(d, rows[:, 1:], n)
    out["bytes"] = {k: len(d) for k, d in data.items()}
    out["times"] = _alternating(calls, repeats)
    v, start, length, first = _flat([pick], get_coder("ctx").LANE_VALUES)
    st = cc.bin_stats(v, start, length, np.ones(length.size, np.int64), first)
    out["ctx_per_value"] = {"letters": st.modelled / v.size, "raw_bits": st.bypass / v.size,
                            "in_zero_streams": sum(s.size for s in pick.streams if not s.any()) / v.size}
    return out


def by_id(clips: list[ClipStreams], repeats: int) -> dict:
    """Decode of the CMU clip by id (``Decoder.decode``: container, header, entropy stage,
    integration, geometry) coded with the default settings and each coder, taking turns."""
    pick = _cmu_clip(clips)
    clip = read_bvh(dev_bvh_root() / pick.path)
    coded = {k: Encoder(CodecSettings(coder=k)).encode(clip) for k in ("zstd", "ctx")}
    dec = Decoder()
    coder = dec.parse(coded["ctx"].data, clip.skeleton).coder  # the decoders' shared ctx coder
    default = coder.threads

    def ctx_two_threads() -> None:
        coder.threads = 2
        try:
            dec.decode(coded["ctx"].data, clip.skeleton)
        finally:
            coder.threads = default

    calls = {"zstd": lambda: dec.decode(coded["zstd"].data, clip.skeleton),
             f"ctx ({default} thread{'s' if default > 1 else ''})": lambda: dec.decode(coded["ctx"].data, clip.skeleton),
             "ctx, 2 threads": ctx_two_threads}
    out = _alternating(calls, repeats)
    assert np.array_equal(dec.decode(coded["ctx"].data, clip.skeleton).rotations,
                          dec.decode(coded["zstd"].data, clip.skeleton).rotations)
    return {"path": pick.path, "frames": clip.num_frames, "bytes": {k: c.size for k, c in coded.items()}, "times": out}


def report(sets: dict[str, dict], speed: dict, clip: dict, ids: dict, zparams: list[dict]) -> tuple[str, bool]:
    rows = []
    for s in sets.values():
        b = s["bits_per_value"]
        rows.append([s["set"], s["clips"], s["values"], b["h0_pooled"], b["h0_per_stream"], *(b[k] for k in CODERS),
                     *(s["payload_bytes"][k] for k in CODERS), s["ctx_vs_zstd"],
                     s["ctx_per_value"]["letters"], s["ctx_per_value"]["raw_bits"], s["ctx_per_value"]["in_zero_streams"]])
    kinds = [[s["set"], k, d["streams"], d["values"], d["h0_per_stream"], d["ctx_ideal"]]
             for s in sets.values() for k, d in s["ctx_per_kind"].items()]
    ablation = [[s["set"], *(8 * s["ctx_lane_target_bytes"][t] / s["values"] for t in s["ctx_lane_target_bytes"]),
                 8 * s["ctx_without_priors_bytes"] / s["values"], s["bits_per_value"]["ctx"]] for s in sets.values()]
    t, it = clip["times"], ids["times"]
    wins = all(sets[k]["ctx_vs_zstd"] < 1 for k in ("acl-auto", "dev"))
    payload = t["ctx: decode_into"]["cpu_p50_ms"] / t["zstd: decode_into"]["cpu_p50_ms"]
    payload_wall = t["ctx: decode_into"]["p50_ms"] / t["zstd: decode_into"]["p50_ms"]
    ctx = next(v for k, v in it.items() if k.startswith("ctx ("))  # the coder's default thread count
    by_id_ratio = ctx["p50_ms"] / it["zstd"]["p50_ms"]
    by_id_cpu = ctx["cpu_p50_ms"] / it["zstd"]["cpu_p50_ms"]
    fast = max(payload, by_id_ratio, by_id_cpu) <= 1.2
    default = wins and fast
    verdict = (
        f"**ctx {'becomes' if default else 'does not become'} the default coder.** It codes the residuals "
        f"{100 * (1 - sets['acl-auto']['ctx_vs_zstd']):.1f} % smaller than zstd-19 on the ACL set and "
        f"{100 * (1 - sets['dev']['ctx_vs_zstd']):.1f} % smaller on the dev corpus "
        f"({'wins on both' if wins else 'not a win on both'}). The {clip['frames']}-frame CMU clip's payload "
        f"({clip['values']} values) decodes into the decoder's rows in {t['ctx: decode_into']['cpu_p50_ms']:.2f} ms "
        f"CPU time on one core (zstd {t['zstd: decode_into']['cpu_p50_ms']:.2f} ms: {payload:.2f}x; wall {payload_wall:.2f}x), "
        f"and the clip decodes by id in {ctx['p50_ms']:.2f} ms p50 (zstd {it['zstd']['p50_ms']:.2f} ms: "
        f"{by_id_ratio:.2f}x; CPU time {by_id_cpu:.2f}x): "
        + ("both within the 1.2x asked." if fast else "not within the 1.2x of zstd asked, so the default stays zstd.")
    )
    md = [
        verdict, "",
        "## Bits per residual value and payload bytes", "",
        "pooled H0: one histogram per clip; per-stream H0: the bound of a static model per stream (no model cost); "
        "zstd = zstd-19 as the encoder codes today; ctx letters: rANS symbols (one a coded value) and raw bits per value; "
        "zero streams: the share of values in streams that are all zero (one flag bit each).", "",
        md_table(["set", "clips", "values", "H0 pooled", "H0 per stream", *(f"{k} bits/v" for k in CODERS),
                  *(f"{k} B" for k in CODERS), "ctx / zstd", "ctx letters/v", "ctx raw bits/v", "zero streams"], rows),
        "", "## ctx per stream kind (ideal code length, one lane a stream)", "",
        md_table(["set", "kind", "streams", "values", "H0 per stream", "ctx bits/value"], kinds),
        "", "## Lane grouping and priors, re-measured (ctx bits/value, lane table included)", "",
        "Lanes are runs of consecutive streams of at least this many values; 16384 is the format's. Without priors: "
        "every table starts flat (each letter 1/16) with count 0.", "",
        md_table(["set", "1 (a stream a lane)", "4096", "16384", "a clip a lane", "16384, no priors", "ctx (coder)"], ablation),
        "", "## Speed on the CPU (values/s, one run side by side)", "",
        md_table(["coder", "encode values/s", "decode values/s", "encode s", "decode s"],
                 [[k, d["encode_values_per_s"], d["decode_values_per_s"], d["encode_s"], d["decode_s"]] for k, d in speed.items()]),
        "", "Coders through their `StreamCoder` wrappers, clip by clip over the dev set (best of the repeats); the last "
        "row runs the ctx kernels once over every dev clip's lanes (the device pipeline's call).", "",
        "## zstd's parameters (level 19: payload bytes and encode seconds, best of the repeats, taking turns)", "",
        "`entropy.compression_parameters`: in the frames of small values (stream groups 0-2), where a level looks "
        "for 3-byte matches (18-22), the coder's matches start at 4 bytes and its search goes 4 deep at most.", "",
        md_table(["set", "zstd's parameters B", "the coder's B", "change", "zstd's s", "the coder's s", "speed-up"],
                 [[r["set"], r["stock B"], r["coder B"], f"{100 * (r['coder B'] / r['stock B'] - 1):+.2f} %",
                   r["stock s"], r["coder s"], r["stock s"] / r["coder s"]] for r in zparams]),
        "", f"## Decode of one clip's payload: {clip['path']} ({clip['frames']} frames, {clip['streams']} streams, {clip['values']} values)", "",
        "The calls take turns, run after run, on the shared machine; `decode` gives an array a stream, `decode_into` "
        "fills rows of the decoder's buffer (its entropy stage). CPU time is the process's (all threads).", "",
        md_table(["coder: call", "bytes", "wall p50 ms", "wall p99 ms", "wall min ms", "CPU p50 ms", "CPU min ms"],
                 [[k, clip["bytes"][k.split(":")[0]], d["p50_ms"], d["p99_ms"], d["min_ms"], d["cpu_p50_ms"], d["cpu_min_ms"]]
                  for k, d in t.items()]),
        "", f"ctx on it: {clip['ctx_per_value']['letters']:.3f} letters and {clip['ctx_per_value']['raw_bits']:.3f} raw bits "
        f"a value; {100 * clip['ctx_per_value']['in_zero_streams']:.1f} % of its values sit in all-zero streams.", "",
        f"## Decode by id: {ids['path']} ({ids['frames']} frames, default settings)", "",
        "`Decoder.decode` of the clip coded with each coder (whole clip: container, header, entropy stage, integration "
        "and geometry kernels), taking turns; ctx with the coder's default threads (half the CPUs, at most 8) and on "
        "two threads (its lanes split over two Warp launches).", "",
        md_table(["coder", "clip bytes", "p50 ms", "p99 ms", "min ms", "CPU p50 ms", "CPU min ms"],
                 [[k, ids["bytes"][k.split(" ")[0].rstrip(",")], d["p50_ms"], d["p99_ms"], d["min_ms"], d["cpu_p50_ms"], d["cpu_min_ms"]]
                  for k, d in it.items()]),
        "", "## Design iterations", "",
        "The coder today (prototype in C, ideal code length, priors fitted on one half of each set's clips and "
        "coding the other half; ACL 'auto' / dev residuals as this run reads them: zstd-19 2.184 / 2.756, per-stream H0 "
        "2.005 / 2.391). Kept: "
        "the rows marked +.", "",
        md_table(["change", "ACL bits/value", "dev bits/value"],
                 [[d, "-" if a is None else a, "-" if b is None else b] for d, a, b in RANS_ITERATIONS]),
        "", "Its decode speed, step by step (the CMU clip's payload, best CPU ms of 100-300 runs on this shared 2-core "
        "machine; the binary design below took 7.3-9.8 ms in the same runs):", "",
        md_table(["change", "decode ms"], [[d, ms] for d, ms in SPEED_ITERATIONS]),
        "", "The first design, adaptive binary models with a range coder (2.75 modelled bins and 0.85 raw bits a value "
        "on the CMU clip; about 340 instructions and 1.3 mispredicted branches a value: 6.7-9.8 ms for that payload), "
        "numpy prototype, ideal code length, ACL 'auto' residuals:", "",
        md_table(["change", "ACL bits/value", "dev bits/value"],
                 [[d, "-" if a is None else a, "-" if b is None else b] for d, a, b in BINARY_ITERATIONS]),
    ]
    return "\n".join(md), default


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, default=0, help="only the first N clips of each set")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs over a whole set (best kept)")
    parser.add_argument("--clip-repeats", type=int, default=200, help="timed decodes of the CMU clip, each call")
    parser.add_argument("--fit-priors", action="store_true", help="print the ctx priors fitted to the dev set and stop")
    args = parser.parse_args()
    t0 = time.perf_counter()
    if args.fit_priors:
        for row in fit_priors(dev_set(args.limit)):
            print("    (" + ", ".join(str(int(x)) for x in row) + "),")
        return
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
    zparams = zstd_parameters(clips, args.repeats)
    clip = clip_decode(clips["dev"], args.clip_repeats)
    ids = by_id(clips["dev"], args.clip_repeats)
    md, default = report(sets, speed, clip, ids, zparams)
    iterations = {name: [{"change": d, "acl_bits_per_value": a, "dev_bits_per_value": b} for d, a, b in table]
                  for name, table in (("rans", RANS_ITERATIONS), ("binary", BINARY_ITERATIONS))}
    write_results("coder", {"device": cpu_name(), "sets": sets, "speed": speed, "clip_decode": clip, "decode_by_id": ids,
                            "zstd_parameters": zparams,
                            "ctx_becomes_default": default, "iterations": iterations,
                            "speed_iterations_ms": dict(SPEED_ITERATIONS), "seconds": time.perf_counter() - t0},
                  md, "Residual coders: ctx vs zstd-19 and rANS")
    print(md.split("\n")[0])


if __name__ == "__main__":
    main()
