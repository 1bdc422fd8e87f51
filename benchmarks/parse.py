"""MOTION parsing throughput: ``read_bvh`` against ``np.loadtxt``, same run.

Input: the cmu-cgspeed-120hz dev files (the longest real clips), or a generated 120 Hz file
when the dev data is absent. MB/s counts only MOTION-block bytes (the rows after
``Frame Time:``), single thread, best of several repeats. Also times the MOTION kernel alone
(``kernels.parse.parse_lines``) and the whole-file read less it, so a miss says which part
limits. Writes benchmarks/results/parse.md and parse.json. The target: read_bvh >= 200 MB/s.

    python benchmarks/parse.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from mocap_archive.bvh import parse_bvh_text, write_bvh
from mocap_archive.clip import Clip
from mocap_archive.devdata import dev_bvh_files
from mocap_archive.kernels.parse import parse_lines
from mocap_archive.skeleton import Skeleton

RESULTS = Path(__file__).resolve().parent / "results"


def cpu_name() -> str:
    name = platform.processor()
    if not name and Path("/proc/cpuinfo").exists():
        lines = [ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("model name")]
        name = lines[0].split(":", 1)[1].strip() if lines else ""
    return f"CPU: {name or platform.machine()}/{os.cpu_count()}"


def motion_block(data: bytes) -> bytes:
    """The bytes after the ``Frame Time:`` line (what the MOTION parser really reads)."""
    data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    start = data.lower().index(b"frame time")
    return data[data.index(b"\n", start) + 1 :]


def generated_inputs() -> list[tuple[str, bytes]]:
    """A 43-joint, 132-channel, 3000-frame clip in %.6g, like the CMU 120 Hz files."""
    joints = 43
    channels = [("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")]
    channels += [("Zrotation", "Xrotation", "Yrotation")] * (joints - 1)
    sk = Skeleton(tuple(f"j{k}" for k in range(joints)), np.arange(joints) - 1,
                  np.full((joints, 3), 1.5), tuple(channels))
    motion = np.random.default_rng(0).normal(scale=60.0, size=(3000, sk.num_channels))
    clip = Clip(sk, motion, 1 / 120, "0.00833333")
    return [("generated.bvh", write_bvh(clip, None, precision=6).encode())]


def best_times(fns: dict[str, object], repeats: int) -> dict[str, float]:
    """Best wall time of each function, run interleaved so that load from other processes
    on the machine hits all of them alike."""
    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()  # type: ignore[operator]
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    files = dev_bvh_files("cmu-cgspeed-120hz")
    inputs = [(str(p.name), p.read_bytes()) for p in files] if files else generated_inputs()
    source = "dev cmu-cgspeed-120hz" if files else "generated (dev data absent)"
    motion_bytes = sum(len(motion_block(data)) for _, data in inputs)
    blocks = [motion_block(data).splitlines() for _, data in inputs]
    clips = [parse_bvh_text(data, name) for name, data in inputs]
    for clip, lines in zip(clips, blocks):  # same numbers, or the comparison means nothing
        assert np.loadtxt(lines[: clip.num_frames], ndmin=2).tobytes() == clip.motion.tobytes()

    written = [write_bvh(c, None) for c in clips]
    raw = [motion_block(data) for _, data in inputs]
    times = best_times(
        {
            "ours": lambda: [parse_bvh_text(data, name) for name, data in inputs],
            "kernel": lambda: [parse_lines(b, c.motion.shape[1]) for b, c in zip(raw, clips)],
            "loadtxt": lambda: [np.loadtxt(b, ndmin=2) for b in blocks],
            "write": lambda: [write_bvh(c, None) for c in clips],
        },
        args.repeats,
    )
    t_ours, t_loadtxt, t_write = times["ours"], times["loadtxt"], times["write"]
    written_bytes = sum(len(motion_block(w.encode())) for w in written)

    rest_ms = (t_ours - times["kernel"]) / len(inputs) * 1e3
    rows = [
        ("read_bvh (whole file, MOTION bytes counted)", motion_bytes / t_ours / 1e6),
        ("MOTION kernel alone (kernels.parse.parse_lines)", motion_bytes / times["kernel"] / 1e6),
        ("np.loadtxt (MOTION lines only)", motion_bytes / t_loadtxt / 1e6),
        ("write_bvh, exact digits (MOTION bytes written)", written_bytes / t_write / 1e6),
    ]
    script = Path(sys.argv[0]).resolve().relative_to(Path(__file__).resolve().parent.parent).as_posix()
    command = "python " + " ".join([script, *sys.argv[1:]])
    record = {
        "device": cpu_name(),
        "command": command,
        "input": source,
        "files": len(inputs),
        "motion_mb": round(motion_bytes / 1e6, 3),
        "frames": int(sum(c.num_frames for c in clips)),
        "repeats": args.repeats,
        "load_average_1min": round(os.getloadavg()[0], 2),  # other work on the machine skews MB/s
        "mb_per_s": {name: round(rate, 1) for name, rate in rows},
        "speedup_vs_loadtxt": round(t_loadtxt / t_ours, 2),
        "target_mb_per_s": 200.0,
        "target_met": motion_bytes / t_ours / 1e6 >= 200.0,
        "rest_of_read_ms_per_file": round(rest_ms, 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pyarrow": __import__("pyarrow").__version__,
    }
    table = "\n".join(
        ["| what | MB/s |", "|---|---|"] + [f"| {name} | {rate:.1f} |" for name, rate in rows]
    )
    md = (
        "# MOTION parse throughput\n\n"
        f"- device: {record['device']} (single thread; 1-min load average "
        f"{record['load_average_1min']} at the end of the run, from other processes)\n"
        f"- command: `{command}`\n"
        f"- input: {source}, {len(inputs)} files, {record['frames']} frames, "
        f"{record['motion_mb']} MB of MOTION text; best of {args.repeats}\n\n"
        f"{table}\n\nread_bvh vs np.loadtxt: {record['speedup_vs_loadtxt']}x "
        "(identical float64 values, checked in the run).\n\n"
        f"Target read_bvh >= 200 MB/s per core: {'met' if record['target_met'] else 'MISSED'}. "
        f"Besides the MOTION kernel, a read spends {rest_ms:.2f} ms per file (HIERARCHY and header lines, "
        "checks, clip assembly).\n"
    )
    print(md)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "parse.md").write_text(md)
    (RESULTS / "parse.json").write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
