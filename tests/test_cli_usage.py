"""The command line as a user meets it, run in subprocesses: one-line errors and exit codes,
device checks, outputs of ``get``, clip naming, codec flags, progress, tables, help texts."""

from __future__ import annotations

import json
import os
import pty
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mocap_archive.bvh import read_bvh, write_bvh
from mocap_archive.cli.main import build_parser, main
from mocap_archive.codec.entropy import coder_names
from mocap_archive.synthetic import synthetic_library

REPO = Path(__file__).resolve().parent.parent
CLIP = "synthetic/idle_000"  # the first clip write_library writes


def cli(*argv: str, stdout=subprocess.PIPE, stderr=subprocess.PIPE) -> subprocess.CompletedProcess:
    """``python -m mocap_archive.cli.main ARGV`` as a user runs it (a fresh interpreter)."""
    env = {**os.environ, "WARP_CACHE_PATH": str(REPO / ".cache" / "warp")}
    env.pop("MOCAP_ARCHIVE_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "mocap_archive.cli.main", *argv], stdout=stdout,
                          stderr=stderr, text=True, timeout=300, cwd=REPO, env=env)


def python(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "WARP_CACHE_PATH": str(REPO / ".cache" / "warp")}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO, env=env)


def one_error_line(proc: subprocess.CompletedProcess, *words: str) -> str:
    """The run failed with no traceback, and its last stderr line is an error naming ``words``."""
    assert "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert "error" in last and all(w in last for w in words), proc.stderr
    return last


def write_library(folder: Path, clips: int = 2, seed: int = 3) -> Path:
    for clip in synthetic_library(clips, seed=seed, seconds=(0.5, 0.8)):
        path = folder / f"{clip.source}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bvh(clip, path)
    return folder


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    return write_library(tmp_path_factory.mktemp("usage") / "src")


@pytest.fixture(scope="module")
def archive(src: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("usage") / "lib.mca"
    proc = cli("pack", str(src), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "CUDA driver" not in proc.stderr  # Warp's notice is not for users who did not ask for cuda
    assert "\r" not in proc.stderr and len(proc.stderr.splitlines()) == 1  # the summary; no progress off a terminal
    return out


# ---- no traceback reaches a user ---------------------------------------------------------


def test_a_clip_too_large_to_code_is_one_failed_line_without_numpy_warnings(src: Path, tmp_path: Path) -> None:
    """Values near the float64 limit overflow in numpy on their way to the clip's clear error:
    the user sees that error, not numpy's warnings, and the other clips are packed."""
    lib = tmp_path / "lib"
    for path in src.rglob("*.bvh"):
        (lib / path.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
        (lib / path.relative_to(src)).write_bytes(path.read_bytes())
    lines = next(src.rglob("*.bvh")).read_text().splitlines(keepends=True)
    at = [i for i, line in enumerate(lines) if line.strip().startswith("OFFSET")][1]  # a child joint's link
    lines[at] = lines[at][: lines[at].index("OFFSET")] + "OFFSET 0 1e308 0\n"
    (lib / "huge.bvh").write_text("".join(lines))
    proc = cli("pack", str(lib), "-o", str(tmp_path / "out.mca"))
    assert "Warning" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    failed = [line for line in proc.stderr.splitlines() if line.startswith("failed:")]
    assert len(failed) == 1 and "huge.bvh" in failed[0], proc.stderr
    assert f"{len(list(src.rglob('*.bvh')))} clips packed" in proc.stderr, proc.stderr


def test_os_errors_are_one_line_exit_1(archive: Path) -> None:
    with open("/dev/full", "w") as full:  # every write: ENOSPC, as on a full disk
        proc = cli("get", str(archive), CLIP, "-o", "-", stdout=full)
    assert proc.returncode == 1
    one_error_line(proc, "No space left on device")


def test_unexpected_errors_are_one_line_with_a_debug_hint(archive: Path) -> None:
    code = (
        "import sys\n"
        "from mocap_archive.archive import reader\n"
        "reader.Archive.info = lambda self, clip_id=None: 1 / 0\n"
        "from mocap_archive.cli.main import main\n"
        f"sys.exit(main(sys.argv[1:] or ['info', {str(archive)!r}]))\n"
    )
    proc = python(code)
    assert proc.returncode == 1
    last = one_error_line(proc, "ZeroDivisionError", "--debug")
    assert "internal error" in last
    debug = subprocess.run([sys.executable, "-c", code, "--debug", "info", str(archive)], capture_output=True,
                           text=True, timeout=300, cwd=REPO)
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "ZeroDivisionError" in debug.stderr


@pytest.mark.skipif(os.path.exists("/dev/nvidia0"), reason="this machine has a GPU")
def test_device_cuda_without_a_gpu_creates_nothing(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "new.mca"
    proc = cli("pack", str(src), "-o", str(out), "--device", "cuda")
    assert proc.returncode == 2
    one_error_line(proc, "no CUDA device")
    assert not out.exists()


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads through Linux /proc")
def test_commands_leave_no_native_worker_threads(archive: Path, tmp_path: Path) -> None:
    """A native worker thread still alive at exit aborts the interpreter ("terminate called
    without an active exception", rc 134: 1 in ~60 runs of a failing ``get``); Arrow's pools,
    started by ``pq.read_table`` and ``Table.filter``, were those threads. Counted in a fresh
    interpreter, after the imports (numpy's OpenBLAS and pyarrow's jemalloc threads are C
    threads that exit cleanly)."""
    out = tmp_path / "t.bvh"
    code = (
        "import os, numpy, pyarrow, warp\n"
        "from mocap_archive.cli.main import main\n"
        "count = lambda: len(os.listdir('/proc/self/task'))\n"
        "before = count()\n"
        f"main(['ls', {str(archive)!r}])\n"
        f"main(['query', {str(archive)!r}, '--where', 'frames > 2 and fps >= 10'])\n"
        f"main(['info', {str(archive)!r}])\n"
        f"main(['get', {str(archive)!r}, 'no/such', '-o', {str(out)!r}])\n"
        f"main(['get', {str(archive)!r}, {CLIP!r}, '-o', {str(out)!r}])\n"
        f"main(['verify', {str(archive)!r}])\n"
        "print('threads', before, count())\n"
    )
    proc = python(code)
    assert proc.returncode == 0, proc.stderr
    before, after = proc.stdout.split("threads")[-1].split()
    assert after == before, proc.stdout


# ---- get: where the output goes ----------------------------------------------------------


def test_get_output_paths(archive: Path, tmp_path: Path) -> None:
    proc = cli("get", str(archive), CLIP, "-o", str(tmp_path), "--overwrite")
    assert proc.returncode == 2
    one_error_line(proc, "is a folder")
    proc = cli("get", str(archive), CLIP, "-o", str(tmp_path / "no" / "such" / "x.bvh"))
    assert proc.returncode == 2
    one_error_line(proc, "does not exist")
    assert "Errno" not in proc.stderr

    upper = tmp_path / "up.NPZ"  # any case of the ending, and the exact name given
    assert cli("get", str(archive), CLIP, "-o", str(upper)).returncode == 0
    assert upper.is_file() and not (tmp_path / "up.NPZ.npz").exists()
    assert np.load(upper)["rotations"].ndim == 3
    proc = cli("get", str(archive), CLIP, "-o", str(upper))
    assert proc.returncode == 2 and "--overwrite" in one_error_line(proc)

    target = tmp_path / "elsewhere.bvh"
    link = tmp_path / "link.bvh"
    link.symlink_to(target)  # dangling
    proc = cli("get", str(archive), CLIP, "-o", str(link))
    assert proc.returncode == 2 and not target.exists()
    assert cli("get", str(archive), CLIP, "-o", str(link), "--overwrite").returncode == 0
    assert not target.exists() and not link.is_symlink() and read_bvh(link).num_frames > 0
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_get_to_stdout_and_frame_ranges(archive: Path, src: Path, tmp_path: Path) -> None:
    frames = read_bvh(src / f"{CLIP}.bvh").num_frames
    proc = cli("get", str(archive), CLIP, "-o", "-")
    assert proc.returncode == 0
    assert read_bvh(proc.stdout.encode()).num_frames == frames
    proc = cli("get", str(archive), CLIP, "-o", "-", "--frames", "-5:")  # needs no '='
    assert proc.returncode == 0 and read_bvh(proc.stdout.encode()).num_frames == 5
    for empty in ("400:100", f"{frames}:{frames + 10}", "3:3"):
        out = tmp_path / "x.bvh"
        proc = cli("get", str(archive), CLIP, "-o", str(out), "--frames", empty)
        assert proc.returncode == 2 and not out.exists(), (empty, proc.stderr)
        one_error_line(proc, "--frames", "selects no frames")


# ---- pack and append ---------------------------------------------------------------------


def test_usage_errors_name_the_flags(src: Path, archive: Path, tmp_path: Path) -> None:
    proc = cli("pack", str(src), "-o", str(tmp_path / "a.mca"), "--error-bound", "-1")
    assert proc.returncode == 2 and "--error-bound" in proc.stderr and "error_bound" not in proc.stderr
    proc = cli("pack", str(src), "-o", str(archive))
    assert proc.returncode == 2
    assert "--overwrite" in one_error_line(proc) and "overwrite=True" not in proc.stderr
    proc = cli("ls", str(tmp_path / "missing.mca"))
    assert proc.returncode == 2 and "Errno" not in one_error_line(proc, "no archive")


def test_nothing_to_pack_and_no_silent_skips(src: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    (empty / "notes.txt").write_text("no clips here")
    proc = cli("pack", str(empty), "-o", str(tmp_path / "e.mca"))
    assert proc.returncode == 2 and not (tmp_path / "e.mca").exists()
    one_error_line(proc, "no BVH files")

    lib = write_library(tmp_path / "lib", clips=1)
    (lib / "loop").symlink_to(lib)  # a link back to its own ancestor
    (lib / "gone.bvh").symlink_to(tmp_path / "missing.bvh")
    proc = cli("pack", str(lib), "-o", str(tmp_path / "l.mca"), "--json")
    assert proc.returncode == 1
    failed = {Path(f["source_path"]).name: f["reason"] for f in json.loads(proc.stdout)["failed"]}
    assert "symlink loop" in failed["loop"] and "broken symlink" in failed["gone.bvh"]
    assert len(json.loads(proc.stdout)["packed"]) == 1
    assert f"failed: {lib / 'loop'}: symlink loop" in proc.stderr


def test_clip_ids_from_several_sources(tmp_path: Path) -> None:
    for name, seed in (("a", 1), ("b", 2)):
        (tmp_path / "col" / name).mkdir(parents=True)
        write_bvh(synthetic_library(1, seed=seed, seconds=(0.5, 0.6))[0], tmp_path / "col" / name / "take.bvh")
    a, b = str(tmp_path / "col" / "a"), str(tmp_path / "col" / "b")
    proc = cli("pack", a, b, "-o", str(tmp_path / "x.mca"))
    assert proc.returncode == 1  # the second take.bvh fails; the message says how to name them apart
    assert f"failed: {b}/take.bvh: clip id 'take' is taken" in proc.stderr
    assert "--source-names or --prefix" in proc.stderr
    proc = cli("pack", a, b, "-o", str(tmp_path / "y.mca"), "--source-names", "--json")
    assert proc.returncode == 0, proc.stderr
    assert sorted(c["clip_id"] for c in json.loads(proc.stdout)["packed"]) == ["a/take", "b/take"]
    proc = cli("append", str(tmp_path / "y.mca"), a, "--prefix", "again", "--json")
    assert proc.returncode == 0, proc.stderr
    assert [d["clip_id"] for d in json.loads(proc.stdout)["duplicates"]] == ["again/take"]


def test_append_says_it_keeps_the_archive_settings(archive: Path, tmp_path: Path) -> None:
    extra = write_library(tmp_path / "extra", clips=1, seed=11)
    proc = cli("append", str(archive), str(extra), "--error-bound", "0.5")
    assert proc.returncode == 2
    one_error_line(proc, "--error-bound", "archive's settings")
    proc = cli("append", str(archive), str(extra), "--error-bound", "0.01", "--prefix", "extra")  # the same: fine
    assert proc.returncode == 0, proc.stderr
    assert "coding with the archive's settings: error bound 0.01" in proc.stderr


def test_shell_distance_and_units(src: Path, tmp_path: Path) -> None:
    one = str(sorted(src.rglob("*.bvh"))[0])

    def codec(*flags: str) -> dict:
        out = tmp_path / f"s{len(list(tmp_path.iterdir()))}.mca"
        proc = cli("pack", one, "-o", str(out), "--metric", "shell", "--device", "numpy", *flags)
        assert proc.returncode == 0, proc.stderr
        return json.loads((out / "manifest.json").read_text())["codec"]

    assert codec("--shell-distance", "2")["shell_distance"] == 2.0
    assert codec("--units", "in")["shell_distance"] == pytest.approx(3 / 2.54)  # ACL's 3 cm
    got = codec("--units", "m", "--shell-distance", "5cm", "--error-bound", "1mm")
    assert got["shell_distance"] == pytest.approx(0.05) and got["error_bound"] == pytest.approx(0.001)
    proc = cli("pack", one, "-o", str(tmp_path / "bad.mca"), "--metric", "shell", "--shell-distance", "3cm")
    assert proc.returncode == 2 and not (tmp_path / "bad.mca").exists()
    one_error_line(proc, "--units")


def test_progress_on_a_terminal(tmp_path: Path) -> None:
    lib = write_library(tmp_path / "lib", clips=3)
    parent, child = pty.openpty()
    try:
        proc = cli("pack", str(lib), "-o", str(tmp_path / "p.mca"), stderr=child)
    finally:
        os.close(child)
    chunks = []
    while True:
        try:
            data = os.read(parent, 1 << 16)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    os.close(parent)
    shown = b"".join(chunks).decode()
    assert proc.returncode == 0, shown
    states = {s.rsplit(",", 1)[0] for s in shown.split("\r") if s.startswith("pack: [")}  # less the time
    assert len(states) >= 3, shown  # redrawn per file, not once at 100 %


# ---- reading commands --------------------------------------------------------------------


def test_reading_commands_do_not_import_warp(archive: Path) -> None:
    for argv in (["ls", str(archive)], ["query", str(archive), "--where", "frames > 1"], ["info", str(archive)]):
        proc = python(f"import sys\nfrom mocap_archive.cli.main import main\nrc = main({argv!r})\n"
                      "print('warp' in sys.modules, rc)")
        assert proc.stdout.strip().splitlines()[-1] == "False 0", (argv, proc.stderr)


def test_tables_show_units(archive: Path) -> None:
    proc = cli("ls", str(archive))
    assert proc.returncode == 0
    header, *rows = proc.stdout.splitlines()
    assert rows and all(" KB" in r and " s " in r for r in rows)
    raw = json.loads(cli("ls", str(archive), "--json").stdout)
    assert all(isinstance(r["coded_bytes"], int) for r in raw)
    assert "length unit" in proc.stderr
    info = cli("info", str(archive)).stdout
    assert "ratio_vs_bvh" in info and "x\n" in info and " KB" in info


# ---- the parser --------------------------------------------------------------------------


def test_every_option_has_help_and_bench_is_registered() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0])))
    assert "bench" in sub.choices
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.option_strings and action.dest != "help":
                assert action.help, (name, action.option_strings)
    proc = cli("bench", "--help")  # registered before main() runs
    assert proc.returncode == 0 and "--coder" in proc.stdout
    coder = next(a for a in sub.choices["pack"]._actions if a.dest == "coder")
    assert tuple(coder.choices) == coder_names()


def test_device_numpy_with_ray_is_honoured(monkeypatch, src: Path, tmp_path: Path) -> None:
    import mocap_archive.archive.distributed as distributed

    seen = {}

    def fake(sources, out, **kw):
        seen.update(kw)
        raise distributed.SettingsError("stop here")

    monkeypatch.setattr(distributed, "pack_distributed", fake)
    assert main(["pack", str(src), "-o", str(tmp_path / "r.mca"), "--ray", "local", "--device", "numpy"]) == 2
    assert seen["device"] is None


def test_demo_says_where_its_files_went(tmp_path: Path) -> None:
    proc = cli("demo", "--clips", "1")
    assert proc.returncode == 0, proc.stderr
    assert "temporary folder, removed" in proc.stderr and "--out" in proc.stderr
    assert ".bvh" not in proc.stdout.splitlines()[-1]  # names no file that is gone
    proc = cli("demo", "--clips", "1", "--out", str(tmp_path))
    written = proc.stdout.strip().splitlines()[-1].split("-> ")[1].split(";")[0]
    assert Path(written).is_file()
