"""What rate-distortion-optimised quantisation (RDOQ, issue 12 item 4) would buy: a host
prototype, not (yet) a codec stage.

The bound is on world positions (or shell vertices), not on each channel, and after the gain
search the median frame uses about half of it. A decoded frame depends only on that frame's
integers (prediction only changes how they are coded), so each frame may take cheaper integers
wherever its own exact error stays within the bound. Here, after the verified gain search:

1. per frame and stream, the integer within one of the current one that minimises the
   estimated bits of the residuals it touches (its own and the next two frames', and the
   contexts of the two after, under the predictor the predict stage picks on the search's
   integers). Two estimates (``--costs``): ``units``, the predictor choice's ``log2(1 + 2|r|)``
   (``kernels.predict``: zstd's kind of cost), and ``context``, ctx's magnitude classes in
   context (:class:`ContextCost`);
2. the frame takes all of them if its decoded error (``codec.reconstruct`` + FK, the decoder's
   numpy maths) stays within the bound; else each change alone is measured, the changes are
   ranked by bits saved per error, and the longest passing prefix is kept (bisection);
3. frames of one parity at a time, all at once (the other parity fixed: a schedule a kernel
   can run one thread a frame), for ``--rounds`` rounds.

Every coding is then decoded from its bytes by the decoder and re-measured (``max shell cm``),
and each clip keeps the smallest of its codings (without RDOQ and with each estimate), as the
code stage keeps the smaller of two representations.
Clips and settings as ``benchmarks/acl.py`` at 0.01 cm (shell, auto representation).

    python benchmarks/rdoq.py [--limit N] [--rounds R] [--coder NAME] [--costs units,context] [--dev N]

``--dev N`` adds N dev clips (of at most ``--dev-max-frames``), evenly spread over the corpus,
at ``levers.py``'s dev bound.

Writes benchmarks/results/rdoq.json and rdoq.md (rdoq-CODER.* for another coder).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
from _common import ACL_SHELL_CM, acl_clips, clip_extent, cpu_name, md_table, measured_errors, relative_path, write_results

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings  # noqa: E402
from mocap_archive.codec.entropy import DEFAULT_CODER, coder_names, get_coder  # noqa: E402
from mocap_archive.codec.reconstruct import reconstruct  # noqa: E402
from mocap_archive.codec.stages import analyse, code, plan, predict, search_gains  # noqa: E402
from mocap_archive.codec.stages.search import MARGIN  # noqa: E402
from mocap_archive.devdata import dev_bvh_files, dev_bvh_root  # noqa: E402
from mocap_archive.errors import MocapArchiveError  # noqa: E402
from mocap_archive.ids import DAMPED, LINEAR  # noqa: E402
from mocap_archive.kernels.fk import fk_numpy  # noqa: E402
from mocap_archive.kernels.predict import COST_UNIT, choose_predictors_numpy, residual_units  # noqa: E402
from mocap_archive.metrics import shell_vertices  # noqa: E402

TARGET_CM = 0.01


class FrameError:
    """Exact error of any frames of one clip of a plan, given their integers ``(n, S)``."""

    def __init__(self, p, c: int, steps: np.ndarray, shell: float) -> None:
        b = p.batch
        self.layout, self.fixed, self.poles = p.layouts[c].layout, p.fixed[c], p.poles[c]
        self.steps, self.shell = steps, shell
        frames, joints = int(b.frame_start[c + 1] - b.frame_start[c]), self.layout.skeleton.num_joints
        s0, s1 = b.sample_start[c], b.sample_start[c + 1]
        self.true_pos = b.true_pos[s0:s1].reshape(frames, joints, 3)
        self.true_rot = b.true_rot[s0:s1].reshape(frames, joints, 4)

    def __call__(self, q: np.ndarray, frames: np.ndarray) -> np.ndarray:
        lrot, ltrans = reconstruct(self.layout, q * self.steps[None, :], self.fixed, self.poles)
        gpos, grot = fk_numpy(self.layout.skeleton.parents, lrot, ltrans)
        tpos, trot = self.true_pos[frames], self.true_rot[frames]
        if self.shell > 0:
            d = shell_vertices(gpos, grot, self.shell) - shell_vertices(tpos, trot, self.shell)
            return np.linalg.norm(d, axis=-1).max(axis=(1, 2), initial=0.0)
        return np.linalg.norm(gpos - tpos, axis=-1).max(axis=1, initial=0.0)


def _predicted(prev: np.ndarray, prev2: np.ndarray, lin: np.ndarray, dam: np.ndarray) -> np.ndarray:
    d = prev - prev2
    return prev + np.where(lin, d, np.where(dam, np.floor_divide(d, 2), 0))


class UnitCost:
    """The predictor choice's estimate, ``log2(1 + 2|r|)`` a residual: zstd's kind of cost."""

    def __call__(self, r: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
        return residual_units(r)


def _bit_length(r: np.ndarray) -> np.ndarray:
    return np.frexp(np.abs(r).astype(np.float64))[1].astype(np.int64)  # 0 for 0, exact below 2**53


class ContextCost:
    """ctx's kind of cost: its magnitude class ``min(bitlen |r|, 15)`` priced in the context of
    the larger class of the two previous residuals (capped at 7), from the class statistics of
    the clip's frame-to-frame differences (all streams pooled), plus the sign and the bits below
    the leading one. It leaves out ctx's LMS step and its adaptation."""

    def __init__(self, q: np.ndarray) -> None:
        c = np.minimum(_bit_length(np.diff(q, axis=0)), 15)
        ctx = np.zeros_like(c)
        ctx[1:] = c[:-1]
        ctx[2:] = np.maximum(ctx[2:], c[:-2])
        counts = np.ones((8, 16))
        np.add.at(counts, (np.minimum(ctx, 7).ravel(), c.ravel()), 1)
        self.table = np.rint(-np.log2(counts / counts.sum(axis=1, keepdims=True)) * COST_UNIT).astype(np.int64)

    def __call__(self, r: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
        c = np.minimum(_bit_length(r), 15)
        ctx = np.minimum(np.maximum(np.minimum(_bit_length(r1), 15), np.minimum(_bit_length(r2), 15)), 7)
        return self.table[ctx, c] + c * COST_UNIT


def refine(q0: np.ndarray, predictors: np.ndarray, error: FrameError, limit: float, segment: int,
           rounds: int, cost: UnitCost | ContextCost) -> np.ndarray:
    """Clip integers ``q0 (F, S)`` (verified: every frame within ``limit``) -> cheaper ones,
    every frame still within ``limit`` (see the module docstring)."""
    frames, streams = q0.shape
    q = q0.copy()
    lin, dam = predictors == LINEAR, predictors == DAMPED
    for parity in [0, 1] * rounds:
        f = np.arange(1, frames)
        f = f[(f % 2 == parity) & (f % segment != 0)]
        if not len(f):
            continue

        def residual(k: int, v: np.ndarray) -> np.ndarray:
            """Residuals of frames ``f + k`` with rows ``f`` set to ``v`` (0 outside the clip
            and on a segment's first frame, whose integers are sent as they are)."""
            row = lambda j: v if j == 0 else q[np.clip(f + j, 0, frames - 1)]  # noqa: E731
            fk = f + k
            after_start = ((fk - 1) % segment == 0)[:, None]  # predicted by "last"
            r = row(k) - np.where(after_start, row(k - 1), _predicted(row(k - 1), row(k - 2), lin, dam))
            return np.where(((fk >= 1) & (fk < frames) & (fk % segment != 0))[:, None], r, 0)

        def bits(v: np.ndarray) -> np.ndarray:
            """Estimated cost of the residuals (and contexts) that row ``f`` touches."""
            r = {k: residual(k, v) for k in range(-2, 5)}
            return sum(cost(r[k], r[k - 1], r[k - 2]) for k in range(5))

        base = q[f].copy()
        base_bits = bits(base)
        best, best_bits = base.copy(), base_bits.copy()
        for dv in (-1, 1):
            v_bits = bits(base + dv)
            better = v_bits < best_bits
            best, best_bits = np.where(better, base + dv, best), np.where(better, v_bits, best_bits)
        changed = best != base
        rows = np.flatnonzero(changed.any(axis=1))
        if not len(rows):
            continue
        ok = error(best[rows], f[rows]) <= limit
        q[f[rows[ok]]] = best[rows[ok]]
        bad = rows[~ok]
        if not len(bad):
            continue
        fi, ci = np.nonzero(changed[bad])  # each change of a failing frame alone
        single = base[bad][fi]
        single[np.arange(len(fi)), ci] = best[bad][fi, ci]
        e = error(single, f[bad][fi])
        score = np.full(changed[bad].shape, -np.inf)
        saved = (base_bits - best_bits)[bad][fi, ci].astype(np.float64)
        score[fi, ci] = np.where(e <= limit, saved / np.maximum(e, 1e-300), -np.inf)
        order = np.argsort(-score, axis=1, kind="stable")
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.broadcast_to(np.arange(streams), order.shape), axis=1)
        lo, hi = np.zeros(len(bad), np.int64), (score > -np.inf).sum(axis=1)
        while (lo < hi).any():  # the longest passing prefix of each frame's ranking
            act = np.flatnonzero(lo < hi)
            mid = (lo[act] + hi[act] + 1) // 2
            trial = np.where(rank[act] < mid[:, None], best[bad][act], base[bad][act])
            passed = error(trial, f[bad][act]) <= limit
            lo[act] = np.where(passed, mid, lo[act])
            hi[act] = np.where(passed, hi[act], mid - 1)
        q[f[bad]] = np.where(rank < lo[:, None], best[bad], base[bad])
    return q


COSTS = {"units": lambda q: UnitCost(), "context": ContextCost}


def run_clip(clip, s: CodecSettings, rounds: int, costs: list[str]) -> dict:
    """One clip at ``s``: its bytes, and with RDOQ under each bit estimate of ``costs``, each
    coding's largest shell error (file units) re-measured on its decoded bytes."""
    coder = get_coder(s.coder)
    t0 = time.perf_counter()
    a = analyse([clip], None)
    before, after = [], {name: [] for name in costs}
    for rep in ("local", "two-angle"):
        p = plan(a, s, rep)
        quantized = search_gains(p, s)
        before.append(predict(quantized, s))
        b = p.batch
        steps = quantized.steps()[p.stream_group]
        s0, s1 = b.stream_start[0], b.stream_start[1]
        error = FrameError(p, 0, steps[s0:s1], s.shell_distance)
        for name in costs:
            q = quantized.q.copy()
            block = q[b.value_start[0] : b.value_start[1]].reshape(-1, s1 - s0)
            block[:] = refine(block, choose_predictors_numpy(block)[0], error, s.error_bound * MARGIN,
                              s.segment_frames, rounds, COSTS[name](block))
            after[name].append(predict(dataclasses.replace(quantized, q=q), s))
    out = {"frames": clip.num_frames, "bytes": code(before, coder, s.error_bound)[0].size, "rdoq": {}}
    for name, cands in after.items():
        enc = code(cands, coder, s.error_bound)[0]
        err = measured_errors(clip, enc.data, s.shell_distance)["max_shell"]
        out["rdoq"][name] = {"bytes": enc.size, "max_error": err, "within_bound": err <= s.error_bound * (1 + 1e-9)}
    out["smallest"] = min([out["bytes"], *(r["bytes"] for r in out["rdoq"].values())])
    out["seconds"] = time.perf_counter() - t0
    return out


def acl_clip(row: dict, coder: str, rounds: int, costs: list[str]) -> dict:
    """An ACL clip at 0.01 cm of its 3 cm shell, errors in cm."""
    scale = row["scale_to_cm"]
    s = CodecSettings(error_bound=TARGET_CM / scale, metric="shell", shell_distance=ACL_SHELL_CM / scale, coder=coder)
    out = run_clip(read_bvh(dev_bvh_root() / row["path"]), s, rounds, costs)
    for r in out["rdoq"].values():
        r["max_shell_cm"] = r.pop("max_error") * scale
    return {"path": row["path"], "acl_bytes": row["compressed_bytes"], **out}


def dev_sample(count: int, max_frames: int) -> list[Path]:
    """``count`` dev clips of at most ``max_frames`` frames, evenly spread over the sorted corpus."""
    files = [f for f in dev_bvh_files() if _frames(f) <= max_frames]
    return [files[i] for i in np.linspace(0, len(files) - 1, count).round().astype(int)] if files and count else []


def _frames(path: Path) -> int:
    try:
        return read_bvh(path).num_frames
    except MocapArchiveError:
        return 1 << 62


def dev_clip(path: Path, coder: str, rounds: int, costs: list[str]) -> dict:
    """A dev clip at ``levers.py``'s dev bound: shell error 1e-4 of the clip's extent, vertices
    at 0.03 of it; errors as a share of the bound."""
    clip = read_bvh(path)
    extent = clip_extent(clip)
    s = CodecSettings(error_bound=1e-4 * extent, metric="shell", shell_distance=0.03 * extent, coder=coder)
    out = run_clip(clip, s, rounds, costs)
    for r in out["rdoq"].values():
        r["error_share"] = r.pop("max_error") / s.error_bound
    return {"path": relative_path(path), **out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--limit", type=int, default=0, help="only the first N clips of the ACL table")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the two parities")
    ap.add_argument("--coder", default=DEFAULT_CODER, choices=coder_names(),
                    help="entropy coder; a non-default one writes rdoq-CODER.{json,md}")
    ap.add_argument("--dev", type=int, default=0, help="also N dev clips, evenly spread (levers.py's dev bound)")
    ap.add_argument("--dev-max-frames", type=int, default=1500, help="dev clips of at most this many frames")
    ap.add_argument("--costs", default=None, help=f"bit estimates to try, of {sorted(COSTS)} "
                    "(default: units for zstd, units,context for ctx)")
    args = ap.parse_args()
    costs = (args.costs or ("units,context" if args.coder == "ctx" else "units")).split(",")
    if not set(costs) <= set(COSTS):
        ap.error(f"--costs: choose from {sorted(COSTS)}")
    rows = acl_clips(args.limit)
    if rows is None:
        return
    t0 = time.perf_counter()
    clips = []
    for row in rows:
        clips.append(acl_clip(row, args.coder, args.rounds, costs))
        c = clips[-1]
        print(f"{c['path'][-48:]:48s} {c['bytes']:8d} -> " + ", ".join(
            f"{n} {r['bytes']} B ({r['max_shell_cm']:.4f} cm)" for n, r in c["rdoq"].items()), flush=True)
    acl = sum(c["acl_bytes"] for c in clips)
    old, smallest = sum(c["bytes"] for c in clips), sum(c["smallest"] for c in clips)
    totals = {"acl_bytes": acl, "bytes": old, "vs_acl": old / acl, "smallest_bytes": smallest,
              "smallest_vs_acl": smallest / acl, "clips": len(clips), "rdoq": {}}
    lines = []
    for name in costs:
        new = sum(c["rdoq"][name]["bytes"] for c in clips)
        within = sum(c["rdoq"][name]["within_bound"] for c in clips)
        totals["rdoq"][name] = {"bytes": new, "change": new / old - 1.0, "vs_acl": new / acl, "within": within}
        lines.append(f"- bit estimate `{name}`: {old} -> {new} B ({100 * (new / old - 1):+.2f} %), {old / acl:.4f}x -> "
                     f"{new / acl:.4f}x ACL's bytes; {within}/{len(clips)} clips within {TARGET_CM} cm re-measured on "
                     "the decoded bytes")
    dev = []
    for path in dev_sample(args.dev, args.dev_max_frames):
        dev.append(dev_clip(path, args.coder, args.rounds, costs))
        print(f"{dev[-1]['path'][-48:]:48s} {dev[-1]['bytes']:8d} -> " + ", ".join(
            f"{n} {r['bytes']} B ({r['error_share']:.4f} of eps)" for n, r in dev[-1]["rdoq"].items()), flush=True)
    record = {"coder": args.coder, "rounds": args.rounds, "costs": costs, "clips": clips, "totals": totals,
              "dev": dev, "seconds": time.perf_counter() - t0}
    headers = ["clip", "frames", "bytes", *(f"RDOQ {n}" for n in costs), *(f"max shell cm ({n})" for n in costs),
               "smallest", "s"]
    table = md_table(headers, [[c["path"], c["frames"], c["bytes"], *(c["rdoq"][n]["bytes"] for n in costs),
                                *(f"{c['rdoq'][n]['max_shell_cm']:.4f}" for n in costs), c["smallest"],
                                f"{c['seconds']:.1f}"] for c in clips])
    body = "\n".join([
        f"Coder {args.coder}, {args.rounds} rounds; numpy on {cpu_name()}; run {record['seconds']:.0f} s. Bit "
        "estimates: `units` = the predictor choice's log2(1 + 2|r|) (zstd's kind of cost), `context` = "
        "`ContextCost` (ctx's magnitude classes in context).", "", *lines, "",
        f"**Keeping per clip the smallest of these codings (as the code stage keeps the smaller representation): "
        f"{smallest} B = {smallest / acl:.4f}x ACL's bytes (a third: {acl / 3:.0f} B).**", "", table])
    if dev:
        d_old, d_small = sum(c["bytes"] for c in dev), sum(c["smallest"] for c in dev)
        body += "\n\n" + "\n".join([
            f"## {len(dev)} dev clips of at most {args.dev_max_frames} frames, evenly spread over the corpus",
            "", "Bound as `levers.py`'s dev set: shell error 1e-4 of each clip's extent (vertices at 0.03 of it); "
            "errors as a share of it, re-measured on the decoded bytes.", "",
            *(f"- bit estimate `{n}`: {d_old} -> {sum(c['rdoq'][n]['bytes'] for c in dev)} B "
              f"({100 * (sum(c['rdoq'][n]['bytes'] for c in dev) / d_old - 1):+.2f} %); "
              f"{sum(c['rdoq'][n]['within_bound'] for c in dev)}/{len(dev)} within" for n in costs),
            f"- smallest coding per clip: {d_small} B ({100 * (d_small / d_old - 1):+.2f} %)", "",
            md_table(["clip", "frames", "bytes", *(f"RDOQ {n}" for n in costs), *(f"error / eps ({n})" for n in costs),
                      "smallest", "s"],
                     [[c["path"], c["frames"], c["bytes"], *(c["rdoq"][n]["bytes"] for n in costs),
                       *(f"{c['rdoq'][n]['error_share']:.4f}" for n in costs), c["smallest"], f"{c['seconds']:.1f}"]
                      for c in dev])])
    write_results("rdoq" if args.coder == DEFAULT_CODER else f"rdoq-{args.coder}", record, body,
                  "RDO quantisation: what it would buy (host prototype)")


if __name__ == "__main__":
    main()
