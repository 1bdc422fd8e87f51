"""What rate-distortion-optimised quantisation (RDOQ, issue 12 item 4) would buy: a host
prototype, not (yet) a codec stage.

The bound is on world positions (or shell vertices), not on each channel, and after the gain
search the median frame uses about half of it. A decoded frame depends only on that frame's
integers (prediction only changes how they are coded), so each frame may take cheaper integers
wherever its own exact error stays within the bound. Here, after the verified gain search:

1. per frame and stream, the integer within one of the current one that minimises the
   estimated bits of the residuals it touches (its own and the next two frames', under the
   predictor the predict stage picks on the search's integers; the cost estimate of
   ``kernels.predict``);
2. the frame takes all of them if its decoded error (``codec.reconstruct`` + FK, the decoder's
   numpy maths) stays within the bound; else each change alone is measured, the changes are
   ranked by bits saved per error, and the longest passing prefix is kept (bisection);
3. frames of one parity at a time, all at once (the other parity fixed: a schedule a kernel
   can run one thread a frame), for ``--rounds`` rounds.

Every clip is then decoded from its bytes by the decoder and re-measured (``max shell cm``).
Clips and settings as ``benchmarks/acl.py`` at 0.01 cm (shell, auto representation).

    python benchmarks/rdoq.py [--limit N] [--rounds R] [--coder NAME]

Writes benchmarks/results/rdoq.json and rdoq.md (rdoq-CODER.* for another coder).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from _common import ACL_SHELL_CM, acl_clips, cpu_name, md_table, measured_errors, write_results

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings  # noqa: E402
from mocap_archive.codec.entropy import DEFAULT_CODER, coder_names, get_coder  # noqa: E402
from mocap_archive.codec.reconstruct import reconstruct  # noqa: E402
from mocap_archive.codec.stages import analyse, code, plan, predict, search_gains  # noqa: E402
from mocap_archive.codec.stages.search import MARGIN  # noqa: E402
from mocap_archive.devdata import dev_bvh_root  # noqa: E402
from mocap_archive.ids import DAMPED, LINEAR  # noqa: E402
from mocap_archive.kernels.fk import fk_numpy  # noqa: E402
from mocap_archive.kernels.predict import choose_predictors_numpy, residual_units  # noqa: E402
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


def refine(q0: np.ndarray, predictors: np.ndarray, error: FrameError, limit: float, segment: int,
           rounds: int) -> np.ndarray:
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
        seg_first = ((f - 1) % segment) == 0  # frame f - 1 starts a segment: predicted by "last"
        pred = np.where(seg_first[:, None], q[f - 1], _predicted(q[f - 1], q[np.maximum(f - 2, 0)], lin, dam))
        n1 = (f + 1 < frames) & ((f + 1) % segment != 0)
        n2 = n1 & (f + 2 < frames) & ((f + 2) % segment != 0)
        f1, f2 = np.minimum(f + 1, frames - 1), np.minimum(f + 2, frames - 1)

        def bits(v: np.ndarray) -> np.ndarray:
            c = residual_units(v - pred)
            c = c + np.where(n1[:, None], residual_units(q[f1] - _predicted(v, q[f - 1], lin, dam)), 0)
            return c + np.where(n2[:, None], residual_units(q[f2] - _predicted(q[f1], v, lin, dam)), 0)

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


def run_clip(row: dict, coder_name: str, rounds: int) -> dict:
    clip = read_bvh(dev_bvh_root() / row["path"])
    scale = row["scale_to_cm"]
    s = CodecSettings(error_bound=TARGET_CM / scale, metric="shell", shell_distance=ACL_SHELL_CM / scale,
                      coder=coder_name)
    coder = get_coder(coder_name)
    t0 = time.perf_counter()
    a = analyse([clip], None)
    before, after = [], []
    for rep in ("local", "two-angle"):
        p = plan(a, s, rep)
        quantized = search_gains(p, s)
        before.append(predict(quantized, s))
        b, q = p.batch, quantized.q.copy()
        steps = quantized.steps()[p.stream_group]
        s0, s1 = b.stream_start[0], b.stream_start[1]
        block = q[b.value_start[0] : b.value_start[1]].reshape(-1, s1 - s0)
        error = FrameError(p, 0, steps[s0:s1], s.shell_distance)
        block[:] = refine(block, choose_predictors_numpy(block)[0], error, s.error_bound * MARGIN, s.segment_frames, rounds)
        after.append(predict(dataclasses.replace(quantized, q=q), s))
    old, new = code(before, coder, s.error_bound)[0], code(after, coder, s.error_bound)[0]
    err = measured_errors(clip, new.data, ACL_SHELL_CM / scale)
    return {"path": row["path"], "frames": clip.num_frames, "acl_bytes": row["compressed_bytes"], "bytes": old.size,
            "rdoq_bytes": new.size, "max_shell_cm": err["max_shell"] * scale,
            "within_bound": err["max_shell"] * scale <= TARGET_CM * (1 + 1e-9), "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--limit", type=int, default=0, help="only the first N clips of the ACL table")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the two parities")
    ap.add_argument("--coder", default=DEFAULT_CODER, choices=coder_names(),
                    help="entropy coder; a non-default one writes rdoq-CODER.{json,md}")
    args = ap.parse_args()
    rows = acl_clips(args.limit)
    if rows is None:
        return
    t0 = time.perf_counter()
    clips = []
    for row in rows:
        clips.append(run_clip(row, args.coder, args.rounds))
        c = clips[-1]
        print(f"{c['path'][-48:]:48s} {c['bytes']:8d} -> {c['rdoq_bytes']:8d} B  {c['max_shell_cm']:.4f} cm", flush=True)
    acl = sum(c["acl_bytes"] for c in clips)
    old, new = sum(c["bytes"] for c in clips), sum(c["rdoq_bytes"] for c in clips)
    kept = sum(min(c["bytes"], c["rdoq_bytes"]) for c in clips)  # an encoder coding both and keeping the smaller
    totals = {"acl_bytes": acl, "bytes": old, "rdoq_bytes": new, "smaller_bytes": kept, "change": new / old - 1.0,
              "vs_acl": old / acl, "rdoq_vs_acl": new / acl, "smaller_vs_acl": kept / acl,
              "within": sum(c["within_bound"] for c in clips), "clips": len(clips)}
    record = {"coder": args.coder, "rounds": args.rounds, "clips": clips, "totals": totals,
              "seconds": time.perf_counter() - t0}
    table = md_table(["clip", "frames", "bytes", "with RDOQ", "change", "max shell cm", "within", "s"],
                     [[c["path"], c["frames"], c["bytes"], c["rdoq_bytes"], f"{100 * (c['rdoq_bytes'] / c['bytes'] - 1):+.1f} %",
                       f"{c['max_shell_cm']:.4f}", c["within_bound"], f"{c['seconds']:.1f}"] for c in clips])
    body = (f"Coder {args.coder}, {args.rounds} rounds; numpy on {cpu_name()}; run {record['seconds']:.0f} s.\n\n"
            f"**Total: {old} -> {new} B ({100 * totals['change']:+.2f} %), {totals['vs_acl']:.4f}x -> "
            f"{totals['rdoq_vs_acl']:.4f}x ACL's bytes; {totals['within']}/{totals['clips']} clips within "
            f"{TARGET_CM} cm re-measured on the decoded bytes.** Keeping per clip the smaller of the two (as the "
            f"code stage keeps the smaller representation): {kept} B = {totals['smaller_vs_acl']:.4f}x ACL.\n\n"
            "The bit estimate of step 1 is the predictor choice's (log2(1 + 2|r|)); it is zstd's kind of cost. ctx's "
            "adaptive contexts price a residual by its neighbours', which this estimate does not see.\n\n" + table)
    write_results("rdoq" if args.coder == DEFAULT_CODER else f"rdoq-{args.coder}", record, body, "RDO quantisation: what it would buy (host prototype)")


if __name__ == "__main__":
    main()
