"""Rate vs distortion of every representation and predictor (the paper's Table 1 and Fig. 4).

On the cmu-cgspeed-120hz dev clips (``--all``: a sample of ``--per-set`` clips of every dev
set), for representation local / two-angle, predictor last (the paper's SPBLF), linear, damped,
accel, half-accel, auto, ik (the paper's IKBP) and ik-velocity (IK only on two-angle), over a range of bounds eps
(file units, position metric). All predictors of one representation share the quantization
grid (the steps depend on eps only), so the grid is searched once per (clip, representation,
eps) and each predictor codes the same integers; the first clip checks that these bytes equal
``Encoder.encode``'s. Every figure is measured on the bytes decoded by the real decoder.

    python benchmarks/rd.py [--all] [--eps 0.003,0.01,0.03,0.1,0.3] [--per-set 3]

Writes benchmarks/results/rd.json, rd.md, rd.png and filmstrip.png (matplotlib optional).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from _common import (
    ACL_SHELL_CM,
    acl_table,
    cpu_name,
    dev_sets,
    md_table,
    measured_errors,
    relative_path,
    require_dev_files,
    scale_to_cm,
    write_results,
)

import numpy as np  # noqa: E402

from mocap_archive.bvh import read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, Encoder  # noqa: E402
from mocap_archive.codec.chains import motion_chains  # noqa: E402
from mocap_archive.codec.entropy import per_stream_entropy_bits  # noqa: E402
from mocap_archive.codec.stages import analyse, code, plan, predict, search_gains  # noqa: E402

PREDICTORS = {"local": ["last", "linear", "damped", "accel", "half-accel", "auto"],
              "two-angle": ["last", "linear", "damped", "accel", "half-accel", "auto", "ik", "ik-velocity"]}
POSITIONS = ("root", "child", "grandchild", "end effector")
SPBLF, IKBP = ("two-angle", "last"), ("two-angle", "ik")


def limb_chains(clip) -> list[tuple[int, int, int, int]]:
    """(root, child, grandchild, end effector) joints of the two-angle layout's motion chains of
    at least three links, the trunk (the chain holding a skeleton root) left out."""
    layout = plan(analyse([clip]), CodecSettings(), "two-angle").layouts[0].layout
    roots = set(int(r) for r in clip.skeleton.roots)
    out = []
    for ch in motion_chains(layout):
        if len(ch.joints) >= 3 and ch.base not in roots:
            out.append((ch.joints[0], ch.joints[1], ch.joints[2], ch.end_effector))
    return out


def code_all_predictors(clip, rep: str, eps: float, predictors: list[str]):
    """One grid search, then every predictor on the same integers: {predictor: (EncodedClip,
    regular residual streams)}."""
    settings = CodecSettings(error_bound=eps, representation=rep, predictor="last")
    quantized = search_gains(plan(analyse([clip]), settings, rep), settings)
    streams = quantized.plan.layouts[0].layout.num_streams
    out = {}
    for p in predictors:
        enc = Encoder(settings.with_(predictor=p))
        predicted = predict(quantized, enc.settings)
        coded = code(predicted, enc.coder, eps)[0]
        # the residual streams of the clip's segments one after the other (key frames left out)
        residuals = np.concatenate([r for _, r in predicted.clip_streams(0, predicted.host_residuals()[0])])
        out[p] = (coded, residuals[:, :streams], enc)  # the IK clips' end-effector streams follow
    return out


def measure_clip(path: Path, eps_list: list[float], table, check: bool) -> dict:
    clip = read_bvh(path)
    rel = relative_path(path)
    shell = ACL_SHELL_CM / scale_to_cm(rel, table)
    chains = limb_chains(clip)
    joints, frames = clip.skeleton.num_joints, clip.num_frames
    rows = []
    for eps in eps_list:
        for rep, preds in PREDICTORS.items():
            t0 = time.perf_counter()
            coded = code_all_predictors(clip, rep, eps, preds)
            if check:
                for p in ("last", preds[-1]):
                    ref = Encoder(CodecSettings(error_bound=eps, representation=rep, predictor=p)).encode(clip)
                    assert ref.data == coded[p][0].data, f"shortcut differs from Encoder.encode ({rep}, {p})"
            for p, (enc, regular, encoder) in coded.items():
                err = measured_errors(clip, enc.data, shell)
                values = max(regular.size, 1)
                resid_bytes = len(encoder.coder.encode([regular[:, i] for i in range(regular.shape[1])]))
                ei = err["per_joint_mean"]
                table1 = {pos: float(np.mean([ei[c[k]] for c in chains])) if chains else None
                          for k, pos in enumerate(POSITIONS)}
                rows.append({
                    "clip": rel, "eps": eps, "representation": rep, "predictor": p,
                    "frames": frames, "joints": joints, "values": int(regular.size),
                    "bytes_total": enc.size, "bytes_residual": resid_bytes,
                    "bits_per_value_residual": 8 * resid_bytes / values,
                    "h0_bits_per_value": per_stream_entropy_bits([regular[:, i] for i in range(regular.shape[1])]) / values,
                    "bits_per_value_total": 8 * enc.size / values,
                    "bits_per_joint_frame_total": 8 * enc.size / (joints * frames),
                    "E": err["E"], "max_error": err["max_position"], "max_shell": err["max_shell"],
                    "E_chain": table1, "encoder_max_error": enc.max_error,
                    "ik_chains": enc.predictors.get("ik", 0) + enc.predictors.get("ik-velocity", 0),
                })
            print(f"  {rel} eps={eps} {rep}: {time.perf_counter() - t0:.1f}s "
                  + " ".join(f"{r['predictor']}={r['bytes_total']}" for r in rows[-len(preds):]), flush=True)
            check = False
    return {"clip": rel, "frames": frames, "joints": joints, "limb_chains": len(chains),
            "shell_distance": shell, "rows": rows}


def aggregate(rows: list[dict]) -> list[dict]:
    """Sum bits over clips, mean errors over clips, per (representation, predictor, eps)."""
    keys = sorted({(r["representation"], r["predictor"], r["eps"]) for r in rows})
    out = []
    for rep, pred, eps in keys:
        rs = [r for r in rows if (r["representation"], r["predictor"], r["eps"]) == (rep, pred, eps)]
        values = sum(r["values"] for r in rs)
        samples = sum(r["joints"] * r["frames"] for r in rs)
        chain = {pos: float(np.mean([r["E_chain"][pos] for r in rs if r["E_chain"][pos] is not None] or [np.nan]))
                 for pos in POSITIONS}
        out.append({
            "representation": rep, "predictor": pred, "eps": eps, "clips": len(rs),
            "bytes_total": sum(r["bytes_total"] for r in rs),
            "bits_per_value_residual": 8 * sum(r["bytes_residual"] for r in rs) / values,
            "h0_bits_per_value": sum(r["h0_bits_per_value"] * r["values"] for r in rs) / values,
            "bits_per_value_total": 8 * sum(r["bytes_total"] for r in rs) / values,
            "bits_per_joint_frame_total": 8 * sum(r["bytes_total"] for r in rs) / samples,
            "E": float(np.mean([r["E"] for r in rs])),
            "max_error": max(r["max_error"] for r in rs),
            "max_shell": max(r["max_shell"] for r in rs),
            "E_chain": chain,
        })
    return out


def interp_error_at_bits(curve: list[dict], bits: float, key: str) -> float | None:
    """E of an RD curve at ``bits`` (log-log interpolation; None outside the curve)."""
    pts = sorted((c[key], c["E"]) for c in curve)
    b = np.array([p[0] for p in pts])
    e = np.array([p[1] for p in pts])
    if not (b.min() <= bits <= b.max()):
        return None
    return float(np.exp(np.interp(np.log(bits), np.log(b), np.log(e))))


def claim_statement(agg: list[dict]) -> tuple[str, dict]:
    """Compare SPBLF and IKBP at equal error (same eps) and at equal bits (interpolated)."""
    def curve(cfg):
        return sorted((c for c in agg if (c["representation"], c["predictor"]) == cfg), key=lambda c: c["eps"])

    spblf, ikbp = curve(SPBLF), curve(IKBP)
    facts = {"equal_error": [], "equal_bits": []}
    for s, k in zip(spblf, ikbp):
        facts["equal_error"].append({
            "eps": s["eps"], "E_spblf": s["E"], "E_ikbp": k["E"],
            "bits_residual_spblf": s["bits_per_value_residual"], "bits_residual_ikbp": k["bits_per_value_residual"],
            "bits_total_spblf": s["bits_per_value_total"], "bits_total_ikbp": k["bits_per_value_total"],
        })
    for key in ("bits_per_value_residual", "bits_per_value_total"):
        for k in ikbp:
            e_s = interp_error_at_bits(spblf, k[key], key)
            facts["equal_bits"].append({"accounting": key, "bits": k[key], "E_ikbp": k["E"], "E_spblf_interp": e_s,
                                        "ratio_spblf_over_ikbp": None if e_s is None else e_s / k["E"]})
    ratios_res = [f["bits_residual_ikbp"] / f["bits_residual_spblf"] for f in facts["equal_error"]]
    ratios_tot = [f["bits_total_ikbp"] / f["bits_total_spblf"] for f in facts["equal_error"]]
    eb = [f["ratio_spblf_over_ikbp"] for f in facts["equal_bits"] if f["ratio_spblf_over_ikbp"] is not None]
    holds = bool(eb) and min(eb) > 2.0
    text = (
        f"**Does the paper's claim hold here (IKBP far below SPBLF in error at equal bits)? "
        f"{'Yes' if holds else 'No'}.** In this codec every predictor of a representation codes the same "
        "integers on one quantization grid (the steps follow from eps, not from the predictor), so at "
        "equal eps the decoded motion, E, E_i and max error are identical for SPBLF and IKBP and only the "
        "bits differ. At equal error IKBP spends "
        f"{min(ratios_res):.2f}-{max(ratios_res):.2f}x SPBLF's bits on the residual streams alone "
        f"(the paper's accounting, end-effector streams left out) and {min(ratios_tot):.2f}-{max(ratios_tot):.2f}x "
        "counting every byte of the coded clip. "
    )
    if eb:
        text += (f"Interpolating the RD curves, SPBLF's error at IKBP's bits is {min(eb):.2f}-{max(eb):.2f}x IKBP's "
                 "(>1 means IKBP is better). ")
    else:
        text += "The curves do not overlap in bits, so no equal-bits comparison could be interpolated. "
    text += (
        "The paper does not say whether its SPBLF predicts from the decoded or the original previous frame; "
        "an open-loop predictor lets quantization error pile up along the chain and over the frames (its "
        "Table 1 has SPBLF errors growing toward the end effector and not falling steadily with bits), which "
        "would explain its gap. Here both run closed loop against one verified bound, so drift favours "
        "neither, and IK can win only by making residuals smaller"
        + (": here IK's angle residuals are larger than the last frame's even before the end-effector "
           "streams it must also send." if min(ratios_res) > 1 else
           ", and the end-effector streams it must also send outweigh what it saves." if min(ratios_tot) > 1 else ".")
    )
    return text, facts


def plot_rd(agg: list[dict], best_cfg: tuple[str, str], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: rd.png not written")
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {SPBLF: ("SPBLF (two-angle, last)", "tab:blue", "o"), IKBP: ("IKBP (two-angle, ik)", "tab:red", "s"),
              best_cfg: (f"best ({best_cfg[0]}, {best_cfg[1]})", "tab:green", "^")}
    for ax, key, label in ((axes[0], "bits_per_value_residual", "bits / coded value, residual streams only"),
                           (axes[1], "bits_per_joint_frame_total", "bits / (joint x frame), whole coded clip")):
        for cfg, (name, color, marker) in styles.items():
            c = sorted((x for x in agg if (x["representation"], x["predictor"]) == cfg), key=lambda x: x["eps"])
            ax.plot([x[key] for x in c], [x["E"] for x in c], marker=marker, color=color, label=name)
        ax.set_xlabel(label)
        ax.set_ylabel("E (mean joint position error, file units)")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("RD curves, cmu-cgspeed-120hz dev clips (cf. the paper's Fig. 4)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_filmstrip(path_bvh: Path, eps: float, path: Path) -> str | None:
    """Original (top) vs decoded (bottom) stick figures at 10 frames, SPBLF at a coarse bound."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    clip = read_bvh(path_bvh)
    enc = Encoder(CodecSettings(error_bound=eps, representation=SPBLF[0], predictor=SPBLF[1])).encode(clip)
    err = measured_errors(clip, enc.data, 3.0)
    orig, dec = clip.world_positions(), err["decoded"]
    picks = np.linspace(0, min(clip.num_frames - 1, 240), 10).astype(int)
    parents = clip.skeleton.parents
    fig, axes = plt.subplots(2, len(picks), figsize=(2 * len(picks), 4.6), sharey=True)
    lo, hi = orig[..., 1].min(), orig[..., 1].max()
    for col, f in enumerate(picks):
        for row, (pos, color) in enumerate(((orig, "black"), (dec, "tab:red"))):
            ax = axes[row, col]
            centre = orig[f, clip.skeleton.roots[0], 0]
            for j, p in enumerate(parents):
                if p >= 0:
                    ax.plot(pos[f, [p, j], 0] - centre, pos[f, [p, j], 1], color=color, lw=1.2)
            ax.set_xlim(-(hi - lo) * 0.6, (hi - lo) * 0.6)
            ax.set_ylim(lo - 2, hi + 2)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"frame {f + 1}", fontsize=8)
    axes[0, 0].set_ylabel("original")
    axes[1, 0].set_ylabel("decoded")
    fig.suptitle(f"{relative_path(path_bvh)}: SPBLF at eps={eps} (E={err['E']:.3g}, max {err['max_position']:.3g}, "
                 f"{8 * enc.size / (clip.num_frames * clip.skeleton.num_joints):.3g} bits/joint-frame); cf. the paper's Fig. 5",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return f"eps={eps}, E={err['E']:.4g}, max={err['max_position']:.4g}, {enc.size} bytes"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--all", action="store_true", help="also every other dev set (a sample per set)")
    parser.add_argument("--per-set", type=int, default=3, help="clips per other dev set with --all")
    parser.add_argument("--eps", default="0.003,0.01,0.03,0.1,0.3")
    parser.add_argument("--limit", type=int, default=0, help="at most this many CMU clips (0: all)")
    parser.add_argument("--filmstrip-eps", type=float, default=1.0)
    args = parser.parse_args()
    eps_list = [float(x) for x in args.eps.split(",")]
    table = acl_table()
    cmu = require_dev_files("cmu-cgspeed-120hz")
    cmu = cmu[: args.limit] if args.limit else cmu
    t_start = time.perf_counter()
    per_clip = [measure_clip(p, eps_list, table, check=(i == 0)) for i, p in enumerate(cmu)]
    others = {}
    if args.all:
        rng = np.random.default_rng(0)
        for s in dev_sets():
            if s == "cmu-cgspeed-120hz":
                continue
            files = require_dev_files(s)
            pick = sorted(rng.choice(len(files), size=min(args.per_set, len(files)), replace=False))
            others[s] = [measure_clip(files[i], eps_list, table, check=False) for i in pick]
            others[s] = {"sampled": f"{len(pick)} of {len(files)} clips (seeded)", "clips": others[s]}
    agg = aggregate([r for c in per_clip for r in c["rows"]])
    rd_agg = {"cmu-cgspeed-120hz": agg}
    for s, v in others.items():
        rd_agg[s] = aggregate([r for c in v["clips"] for r in c["rows"]])

    # the winner: fewest total bytes summed over the bounds, on CMU; and per eps
    cfgs = sorted({(a["representation"], a["predictor"]) for a in agg})
    totals = {cfg: sum(a["bytes_total"] for a in agg if (a["representation"], a["predictor"]) == cfg) for cfg in cfgs}
    best = min(totals, key=totals.get)
    per_eps_best = {eps: min((a for a in agg if a["eps"] == eps), key=lambda a: a["bytes_total"]) for eps in eps_list}
    statement, facts = claim_statement(agg)

    out_dir = Path(__file__).resolve().parent / "results"
    out_dir.mkdir(parents=True, exist_ok=True)
    plotted = plot_rd(agg, best, out_dir / "rd.png")
    film = plot_filmstrip(cmu[0], args.filmstrip_eps, out_dir / "filmstrip.png")

    md = [f"Clips: {len(cmu)} cmu-cgspeed-120hz dev clips ({sum(c['frames'] for c in per_clip)} frames, "
          f"{per_clip[0]['joints']} joints with End Sites, {per_clip[0]['limb_chains']} limb chains of >= 3 links)"
          + ("; --all: " + ", ".join(f"{s} {v['sampled']}" for s, v in others.items()) if others else "")
          + f". Bound: position metric, eps in file units (cm here). Run time {time.perf_counter() - t_start:.0f} s.",
          "",
          "Accountings: *resid* = coded bits of the regular residual streams alone (end-effector streams of IK "
          "left out, as the paper appears to count) per coded value (streams x (frames-1)); *H0* = per-stream "
          "order-0 entropy of those residuals per value; *total* = every byte of the coded clip, per value and per "
          "joint-frame (End Sites counted). E = paper's mean position error; max = max position error; shell = "
          "ACL's shell max at 3 cm. All measured on the decoded clip.", "", statement, "",
          f"**The benchmark picks the default: representation `{best[0]}`, predictor `{best[1]}`** (fewest bytes "
          "summed over all bounds on CMU). Per bound: "
          + ", ".join(f"eps {e}: {b['representation']}/{b['predictor']}" for e, b in per_eps_best.items()) + ".", ""]
    for set_name, rows in rd_agg.items():
        md += [f"## {set_name}", "", md_table(
            ["rep", "pred", "eps", "resid b/val", "H0 b/val", "total b/val", "total b/jf", "bytes", "E", "max", "shell",
             "E root", "E child", "E grandchild", "E end eff."],
            [[a["representation"], a["predictor"], a["eps"], a["bits_per_value_residual"], a["h0_bits_per_value"],
              a["bits_per_value_total"], a["bits_per_joint_frame_total"], a["bytes_total"], a["E"], a["max_error"],
              a["max_shell"], *[a["E_chain"][p] for p in POSITIONS]] for a in rows]), ""]
    md += ["## SPBLF vs IKBP at equal bits (CMU, interpolated on SPBLF's curve)", "", md_table(
        ["accounting", "IKBP bits", "E IKBP", "E SPBLF at those bits", "SPBLF/IKBP"],
        [[f["accounting"], f["bits"], f["E_ikbp"], f["E_spblf_interp"] if f["E_spblf_interp"] is not None else "outside",
          f["ratio_spblf_over_ikbp"] if f["ratio_spblf_over_ikbp"] is not None else "-"] for f in facts["equal_bits"]]), ""]
    md += [f"Figures: rd.png {'written' if plotted else 'not written (no matplotlib)'}; filmstrip.png "
           + (f"({relative_path(cmu[0])}, {film})" if film else "not written") + "."]
    record = {
        "device": cpu_name(), "eps": eps_list, "best": {"representation": best[0], "predictor": best[1]},
        "best_per_eps": {str(e): [b["representation"], b["predictor"]] for e, b in per_eps_best.items()},
        "claim": statement, "claim_facts": facts, "aggregate": rd_agg,
        "clips": per_clip, "other_sets": others, "filmstrip": film,
    }
    write_results("rd", record, "\n".join(md), "Rate vs distortion (paper's Table 1 / Fig. 4)", out_dir)
    print("\n".join(md[:8]))


if __name__ == "__main__":
    main()
