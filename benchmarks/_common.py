"""Helpers shared by the benchmark scripts: imports without an install, device names, dev clips,
the ACL reference table, error measurement on decoded clips, timing and result files.

Every result file (``<name>.json`` + ``<name>.md``) records the command line and the device.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"


def _ensure_kernels_importable() -> None:
    """``mocap_archive.kernels`` lives in ``kernels/`` (mapped by the install); with only
    ``PYTHONPATH`` set to the repo, register it by hand."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    try:
        import mocap_archive.kernels  # noqa: F401
        return
    except ModuleNotFoundError:
        pass
    for name, folder in (("mocap_archive.kernels", "kernels"), ("mocap_archive.cli", "cli")):
        init = REPO / folder / "__init__.py"
        if not init.exists() or name in sys.modules:
            continue
        spec = importlib.util.spec_from_file_location(name, init, submodule_search_locations=[str(init.parent)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)  # type: ignore[union-attr]


_ensure_kernels_importable()

import numpy as np  # noqa: E402

from mocap_archive.clip import Clip  # noqa: E402
from mocap_archive.codec import Decoder  # noqa: E402
from mocap_archive.devdata import DEV_DATA_MISSING, dev_archive_path, dev_bvh_files, dev_bvh_root  # noqa: E402
from mocap_archive.metrics import position_errors, shell_vertices  # noqa: E402

ACL_CSV = "reference/acl-on-dev-clips.csv"
ACL_SHELL_CM = 3.0  # ACL's virtual vertex distance


# ---------------------------------------------------------------------------- devices


def cpu_name() -> str:
    name = ""
    if Path("/proc/cpuinfo").exists():
        lines = [ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("model name")]
        name = lines[0].split(":", 1)[1].strip() if lines else ""
    return f"CPU: {name or platform.processor() or platform.machine()} ({os.cpu_count()} cores)"


def device_name(device: str | None = None) -> str:
    """Words for a device: "cpu"/None -> the CPU model; "cuda" -> the GPU's name (via Warp)."""
    if device is None or device == "cpu" or device == "numpy":
        return cpu_name()
    import warp as wp

    wp.init()
    d = wp.get_device(device)
    mem = getattr(d, "total_memory", 0) or 0
    return f"GPU: {d.name} ({mem / 2**30:.0f} GiB), host {cpu_name()}"


def cuda_available() -> bool:
    try:
        import warp as wp

        wp.init()
        return wp.get_cuda_device_count() > 0
    except Exception:  # noqa: BLE001 - no CUDA driver, no warp-clang, ...
        return False


def versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "numpy": np.__version__}
    for mod in ("warp", "pyarrow", "zstandard"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            pass
    return out


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ---------------------------------------------------------------------------- data


def require_dev_files(subset: str | None = None) -> list[Path]:
    """Dev BVH paths of ``subset``; exits with a clear message when the dev data is absent."""
    files = dev_bvh_files(subset)
    if not files:
        print(f"SKIPPED: {DEV_DATA_MISSING}" + (f" (or it has no '{subset}' set)" if subset else ""))
        raise SystemExit(0)
    return files


def dev_sets() -> list[str]:
    root = dev_bvh_root()
    return sorted(p.name for p in root.iterdir() if p.is_dir()) if root else []


def relative_path(path: Path) -> str:
    """A dev file's path below ``bvh/`` (the ACL table's ``path``)."""
    root = dev_bvh_root()
    try:
        return path.relative_to(root).as_posix() if root else path.as_posix()
    except ValueError:
        return path.as_posix()


def shared_dir() -> Path | None:
    """``shared/`` beside or inside the repo, else the folder holding the dev tarball's ``data/``
    (a worktree elsewhere finds it through ``MOCAP_ARCHIVE_DEV_DATA``)."""
    archive = dev_archive_path()
    for cand in (REPO / "shared", REPO.parent / "shared", *([archive.parent.parent] if archive else [])):
        if (cand / "reference").is_dir():
            return cand
    return None


def acl_table() -> list[dict[str, Any]]:
    """Rows of ``acl-on-dev-clips.csv`` (numbers as floats/ints), or [] when absent."""
    shared = shared_dir()
    if shared is None or not (shared / ACL_CSV).is_file():
        return []
    rows = []
    with open(shared / ACL_CSV, newline="") as fh:
        for row in csv.DictReader(fh):
            for k in ("bones", "samples", "raw_bytes", "compressed_bytes"):
                row[k] = int(row[k])
            for k in ("rate_hz", "ratio", "max_error_cm", "p99_error_cm", "scale_to_cm"):
                row[k] = float(row[k])
            rows.append(row)
    return rows


def acl_clips(limit: int = 0) -> list[dict[str, Any]] | None:
    """The first ``limit`` (0: all) rows of :func:`acl_table` whose clips are at hand, or None
    after printing why the benchmark skips (no dev data, no table)."""
    table = acl_table()
    if not table or dev_bvh_root() is None:
        print(f"SKIPPED: {DEV_DATA_MISSING if dev_bvh_root() is None else 'acl-on-dev-clips.csv not found'}")
        return None
    return table[:limit] if limit else table


def scale_to_cm(rel_path: str, table: list[dict[str, Any]] | None = None) -> float:
    """cm per file unit: the ACL table's value for this clip, else for its set, else 1."""
    table = acl_table() if table is None else table
    for row in table:
        if row["path"] == rel_path:
            return row["scale_to_cm"]
    top = rel_path.split("/", 1)[0]
    same = [row["scale_to_cm"] for row in table if row["path"].split("/", 1)[0] == top]
    return same[0] if same else 1.0


# ---------------------------------------------------------------------------- errors


def measured_errors(clip: Clip, data: bytes, shell_distance: float) -> dict[str, Any]:
    """Errors of ``data`` decoded with the real decoder against ``clip`` (file units).

    Returns per-joint E_i (``per_joint_mean``), E, max position error and ACL's shell max.
    """
    dec = Decoder().decode(data, clip.skeleton)
    gpos, grot = clip.world()
    dpos, drot = dec.world()
    pos = position_errors(gpos, dpos)
    shell = position_errors(shell_vertices(gpos, grot, shell_distance), shell_vertices(dpos, drot, shell_distance))
    return {
        "per_joint_mean": pos.per_joint_mean,
        "E": pos.mean,
        "max_position": pos.max,
        "max_shell": shell.max,
        "decoded": dpos,
    }


# ---------------------------------------------------------------------------- timing, output


def best_time(fn: Callable[[], Any], repeats: int = 3, warmup: int = 0) -> float:
    """Best wall time of ``fn`` over ``repeats`` runs after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def command_line() -> str:
    script = Path(sys.argv[0]).resolve()
    try:
        script_s = script.relative_to(REPO).as_posix()
    except ValueError:
        script_s = script.as_posix()
    return " ".join(["python", script_s, *(_shown(a) for a in sys.argv[1:])])


def _shown(arg: str) -> str:
    """A command-line argument as result files record it: an absolute path relative to the
    repo, or by its name alone when it lies outside (a machine's own paths are not kept)."""
    if not arg.startswith("/"):
        return arg
    try:
        return Path(arg).resolve().relative_to(REPO).as_posix()
    except ValueError:
        return Path(arg).name


def clip_extent(clip: Clip) -> float:
    """The largest side of the box the clip's joints sweep (at least 1e-3): what bounds relative
    to a clip's size (``bounds.py``, ``levers.py``) scale with, whatever its length unit."""
    return max(float(np.ptp(clip.world_positions().reshape(-1, 3), axis=0).max()), 1e-3)


def md_table(headers: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    return obj


def results_name(base: str, coder: str, *tags: str) -> str:
    """A results file's name: ``base``, then ``-CODER`` for a coder other than the default, then
    each non-empty tag (``-rdoq``, a device)."""
    from mocap_archive.codec.entropy import DEFAULT_CODER

    return "-".join([base, *([] if coder == DEFAULT_CODER else [coder]), *(t for t in tags if t)])


def write_results(name: str, record: dict[str, Any], body_md: str, title: str, out_dir: Path | None = None) -> Path:
    """Write ``<name>.json`` (record + command + device + versions) and ``<name>.md``."""
    out = Path(out_dir) if out_dir else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    record = {"command": command_line(), "device": record.pop("device", cpu_name()), **record}
    record.setdefault("versions", versions())
    record.setdefault("load_average_1min", round(os.getloadavg()[0], 2))
    head = (
        f"# {title}\n\n- device: {record['device']}\n- command: `{record['command']}`\n"
        f"- 1-min load average at the end: {record['load_average_1min']} (shared machine: compare only "
        "figures from one run)\n\n"
    )
    # profiles and paths name files relative to the repository, not this machine's folders
    here = str(REPO) + "/"
    (out / f"{name}.json").write_text(json.dumps(_jsonable(record), indent=1).replace(here, "") + "\n")
    (out / f"{name}.md").write_text((head + body_md.rstrip()).replace(here, "") + "\n")
    return out
