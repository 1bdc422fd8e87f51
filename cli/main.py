"""``mocap-archive``: the command line over :mod:`mocap_archive.archive`.

Only parses arguments, picks the device and calls the public API. Messages and progress go
to stderr, results to stdout (``--json`` for machine-readable output). Exit codes: 0 ok,
1 some clips or files failed (or the archive is damaged), 2 usage errors.

Subcommands register themselves with :func:`command`; adding one is a ``configure(parser)``
function plus a decorated ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, TextIO

from mocap_archive import __version__
from mocap_archive.archive import Archive, PackProgress, PackReport, append, pack
from mocap_archive.archive.demo import run_demo
from mocap_archive.archive.export import FORMATS, ExportProgress, export_clips, write_decoded
from mocap_archive.codec import CodecSettings, DecodedClip
from mocap_archive.codec.settings import METRICS, PREDICTORS, REPRESENTATIONS
from mocap_archive.errors import ArchiveExistsError, ClipNotFoundError, MocapArchiveError, SettingsError
from mocap_archive.preview import preview_clip

__all__ = ["main", "build_parser", "command"]

EXIT_OK, EXIT_FAILURES, EXIT_USAGE = 0, 1, 2
DEVICES = ("auto", "cuda", "cpu", "numpy")
#: misuse, reported with exit code 2 (fix the command); other library errors give 1
_USAGE_ERRORS = (SettingsError, ArchiveExistsError, ClipNotFoundError, FileNotFoundError)
_SUMMARY_COLUMNS = ["clip_id", "frames", "fps", "joints", "duration", "coded_bytes", "bvh_bytes", "max_error"]


@dataclass(frozen=True)
class _Command:
    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


_COMMANDS: list[_Command] = []


def command(
    name: str, help: str, configure: Callable[[argparse.ArgumentParser], None]
) -> Callable[[Callable[[argparse.Namespace], int]], Callable[[argparse.Namespace], int]]:
    """Register ``run`` as subcommand ``name``; ``configure`` adds its arguments."""

    def register(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        _COMMANDS.append(_Command(name, help, configure, run))
        return run

    return register


# ---- output helpers -------------------------------------------------------------------------


def _message(text: str) -> None:
    print(text, file=sys.stderr)


def _json_default(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _print_json(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2, default=_json_default)
    sys.stdout.write("\n")


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, datetime):
        return value.isoformat(timespec="seconds")
    if isinstance(value, list):
        return "; ".join(map(str, value))
    return str(value)


def _print_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    """Aligned text columns on stdout; numbers right-aligned."""
    cells = [[_cell(r[c]) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    numeric = [bool(rows) and all(isinstance(r[c], (int, float)) for r in rows) for c in columns]
    for line in [list(columns)] + cells:
        sys.stdout.write("  ".join(v.rjust(w) if num else v.ljust(w) for v, w, num in zip(line, widths, numeric)).rstrip() + "\n")


class _ProgressBar:
    """A ``\\r`` bar on a terminal; otherwise a plain line every few seconds (logs stay readable)."""

    def __init__(self, *, every_s: float = 5.0) -> None:
        self.stream: TextIO = sys.stderr
        self.tty = self.stream.isatty()
        self.every_s = every_s
        self.start = self.last = time.monotonic()

    def __call__(self, p: PackProgress) -> None:
        now = time.monotonic()
        frac = p.bytes_done / p.bytes_total if p.bytes_total else 1.0
        text = (
            f"{p.files_done}/{p.files_total} files, {p.bytes_done / 1e6:.1f}/{p.bytes_total / 1e6:.1f} MB, "
            f"{p.clips_packed} packed, {p.failed} failed, {now - self.start:.0f}s"
        )
        if self.tty:
            width = 30
            filled = int(round(frac * width))
            self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {frac:4.0%} {text}")
            if p.files_done == p.files_total:
                self.stream.write("\n")
            self.stream.flush()
        elif now - self.last >= self.every_s or p.files_done == p.files_total:
            self.stream.write(f"pack: {frac:.0%} {text}\n")
            self.last = now


def _report_pack(report: PackReport, as_json: bool) -> int:
    if as_json:
        _print_json(report.to_dict())
    for d in report.duplicates:
        _message(f"duplicate: {d.source_path} has the same bytes as clip {d.duplicate_of!r}, skipped")
    for f in report.failed:
        where = f"{f.source_path}:{f.line}" if f.line is not None else f.source_path
        _message(f"failed: {where}: {f.reason} ({f.error})")
    t = report.totals()
    _message(
        f"{report.archive}: {t['clips']} clips packed, {len(report.duplicates)} duplicates, "
        f"{len(report.failed)} failed in {report.seconds:.1f}s; {t['bvh_bytes'] / 1e6:.2f} MB BVH -> "
        f"{t['coded_bytes'] / 1e6:.3f} MB ({t['ratio_vs_bvh']:.1f}x), max error {t['max_error']:.4g}"
    )
    return EXIT_OK if report.ok else EXIT_FAILURES


# ---- pack / append --------------------------------------------------------------------------


def _device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", choices=DEVICES, default="auto",
                   help="Warp kernels on cuda or cpu, 'auto' (cuda when Warp sees a GPU, else cpu; "
                        "the default), or the numpy reference path")


def _device(name: str) -> str | None:
    """The encoder's device argument: None for the numpy reference path."""
    if name == "numpy":
        return None
    if name == "auto":
        import warp as wp

        return "cuda" if wp.get_cuda_device_count() > 0 else "cpu"
    return name


def _codec_args(p: argparse.ArgumentParser) -> None:
    """Codec options shared by the commands that encode."""
    defaults = CodecSettings()
    p.add_argument("--error-bound", type=float, default=defaults.error_bound, metavar="EPS",
                   help=f"largest world-space error, in the files' length unit (default {defaults.error_bound})")
    p.add_argument("--metric", choices=METRICS, default=defaults.metric)
    p.add_argument("--representation", choices=REPRESENTATIONS, default=defaults.representation)
    p.add_argument("--predictor", choices=PREDICTORS, default=defaults.predictor, metavar="NAME",
                   help=f"one of {', '.join(PREDICTORS)} (default {defaults.predictor})")
    _device_arg(p)


def _codec_settings(args: argparse.Namespace) -> CodecSettings:
    return CodecSettings(
        error_bound=args.error_bound, metric=args.metric, representation=args.representation, predictor=args.predictor
    )


def _pack_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="BVH files, folders (recursive) or globs")
    p.add_argument("-o", "--output", required=True, metavar="ARCHIVE", help="archive folder to create")
    _codec_args(p)
    p.add_argument("--shard-size", type=float, default=256, metavar="MB", help="shard file size (default 256)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing archive")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="pack on a Ray cluster: 'auto' (the one this node is in), 'local' (start one here) or "
                        "ray://HOST:10001; GPU actors encode with Warp on cuda, CPU actors with numpy, unless "
                        "--device cpu/cuda (needs pip install 'mocap-archive[ray]')")
    p.add_argument("--workers", type=int, metavar="N",
                   help="with --ray: encode workers (default one per GPU, else one per CPU)")
    p.add_argument("--json", action="store_true", help="print the pack report as JSON on stdout")


@command("pack", "pack BVH files into a new archive", _pack_args)
def _pack(args: argparse.Namespace) -> int:
    settings = _codec_settings(args)
    if not args.shard_size > 0:
        raise SettingsError("--shard-size must be positive")
    if args.workers is not None and not args.ray:
        raise SettingsError("--workers needs --ray ADDRESS (a local pack runs in this process)")
    if args.ray:
        from mocap_archive.archive.distributed import pack_distributed

        report = pack_distributed(
            args.sources,
            args.output,
            address=args.ray,
            settings=settings,
            workers=args.workers,
            device="auto" if args.device in ("auto", "numpy") else args.device,
            shard_bytes=int(args.shard_size * (1 << 20)),
            overwrite=args.overwrite,
            on_progress=_ProgressBar(),
        )
        return _report_pack(report, args.json)
    report = pack(
        args.sources,
        args.output,
        settings=settings,
        device=_device(args.device),
        shard_bytes=int(args.shard_size * (1 << 20)),
        overwrite=args.overwrite,
        on_progress=_ProgressBar(),
    )
    return _report_pack(report, args.json)


def _append_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="BVH files, folders (recursive) or globs")
    _device_arg(p)
    p.add_argument("--json", action="store_true")


@command("append", "add BVH files to an archive (new shards; committed data untouched)", _append_args)
def _append(args: argparse.Namespace) -> int:
    report = append(args.archive, args.sources, device=_device(args.device), on_progress=_ProgressBar())
    return _report_pack(report, args.json)


# ---- query / ls / info ----------------------------------------------------------------------


def _query_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("--where", metavar="EXPR", help="e.g. \"frames > 1000 and fps == 120\" or \"clip_id LIKE 'cmu/%%'\"")
    p.add_argument("--columns", metavar="A,B", help="columns to show (default: a summary; all with --json)")
    p.add_argument("--json", action="store_true", help="rows as a JSON array on stdout")


def _query_rows(args: argparse.Namespace, where: str | None) -> int:
    archive = Archive.open(args.archive)
    columns = [c.strip() for c in args.columns.split(",") if c.strip()] if args.columns else None
    if columns is None and not args.json:
        columns = _SUMMARY_COLUMNS
    table = archive.query(where, columns)
    if args.json:
        _print_json(table.to_pylist())
    else:
        _print_table(table.to_pylist(), table.column_names)
        _message(f"{table.num_rows} of {len(archive)} clips")
    return EXIT_OK


@command("query", "list index rows matching a where-expression", _query_args)
def _query(args: argparse.Namespace) -> int:
    return _query_rows(args, args.where)


def _ls_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("--columns", metavar="A,B")
    p.add_argument("--json", action="store_true")


@command("ls", "list all clips (query without --where)", _ls_args)
def _ls(args: argparse.Namespace) -> int:
    return _query_rows(args, None)


def _info_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("clip_id", nargs="?", metavar="CLIP_ID")
    p.add_argument("--json", action="store_true")


@command("info", "summary of the archive, or of one clip", _info_args)
def _info(args: argparse.Namespace) -> int:
    info = Archive.open(args.archive).info(args.clip_id)
    if args.json:
        _print_json(info)
    else:
        width = max(map(len, info))
        for key, value in info.items():
            print(f"{key.ljust(width)}  {json.dumps(value) if isinstance(value, (dict, list)) else _cell(value)}")
    return EXIT_OK


# ---- get / verify ---------------------------------------------------------------------------


def _frame_range(text: str) -> slice:
    """``A:B`` (either side may be empty) as a slice of frames."""
    try:
        start, stop = text.split(":")
        return slice(int(start) if start else None, int(stop) if stop else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A:B (frame numbers), got {text!r}") from None


def _get_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("clip_id", metavar="CLIP_ID")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="OUT.bvh, or OUT.npz for arrays")
    p.add_argument("--frames", type=_frame_range, metavar="A:B", help="only frames [A, B)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")


@command("get", "decode one clip to BVH or .npz", _get_args)
def _get(args: argparse.Namespace) -> int:
    out = Path(args.output)
    kind = out.suffix.lower()
    if kind not in (".bvh", ".npz"):
        raise SettingsError(f"output must end in .bvh or .npz, got {out.name!r}")
    if out.exists() and not args.overwrite:
        raise ArchiveExistsError(f"{out} exists; pass --overwrite to replace it")
    decoded = _decode_one(Archive.open(args.archive), args.clip_id, args.frames, world=kind == ".npz")
    write_decoded(decoded, out, kind[1:], source=args.clip_id)
    _message(f"{args.clip_id}: {decoded.num_frames} frames -> {out}")
    return EXIT_OK


def _verify_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("--json", action="store_true")


@command("verify", "check every clip's checksum and decode it", _verify_args)
def _verify(args: argparse.Namespace) -> int:
    report = Archive.open(args.archive).verify()
    if args.json:
        _print_json(report.to_dict())
    for problem in report.problems:
        _message(f"problem: {problem}")
    for clip_id, reason in report.damaged.items():
        _message(f"damaged: {clip_id}: {reason}")
    _message(f"{report.archive}: {report.clips_checked} clips checked, {len(report.damaged)} damaged")
    return EXIT_OK if report.ok else EXIT_FAILURES


# ---- demo -----------------------------------------------------------------------------------


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", help="keep the files here (default: a temporary folder, removed)")
    p.add_argument("--clips", type=int, default=12, metavar="N", help="synthetic clips (default 12)")


@command("demo", "pack a synthetic library and show sizes and errors", _demo_args)
def _demo(args: argparse.Namespace) -> int:
    if args.clips < 1:
        raise SettingsError("--clips must be at least 1")
    if args.out:
        return _run_demo(Path(args.out), args.clips)
    with tempfile.TemporaryDirectory(prefix="mocap-archive-demo-") as tmp:
        return _run_demo(Path(tmp), args.clips)


def _run_demo(out: Path, clips: int) -> int:
    _message(f"demo: {clips} synthetic clips in {out}")
    result = run_demo(out, clips=clips, on_progress=_ProgressBar())
    rows = [
        {
            "clip": c.clip_id,
            "frames": c.frames,
            "bvh_bytes": c.bvh_bytes,
            "coded_bytes": c.coded_bytes,
            "vs_bvh": c.bvh_bytes / c.coded_bytes,
            "vs_acl_raw": c.acl_raw_bytes / c.coded_bytes,
            "max_error": c.max_error,
            "bound": c.error_bound,
        }
        for c in result.report.packed
    ]
    t = result.report.totals()
    rows.append(
        {
            "clip": "TOTAL",
            "frames": t["frames"],
            "bvh_bytes": t["bvh_bytes"],
            "coded_bytes": t["coded_bytes"],
            "vs_bvh": t["ratio_vs_bvh"],
            "vs_acl_raw": t["ratio_vs_acl_raw"],
            "max_error": t["max_error"],
            "bound": result.error_bound,
        }
    )
    _print_table(rows, list(rows[0]))
    print(f"\nquery {result.query!r}: {len(result.query_matches)} of {len(result.report.packed)} clips")
    print(
        f"decoded {result.roundtrip_clip!r} -> {result.roundtrip_path.name}; re-read max world error "
        f"{result.roundtrip_max_error:.4g} (bound {result.error_bound})"
    )
    return _report_pack(result.report, as_json=False)


# ---- bulk decode: export, preview -----------------------------------------------------------

DECODE_DEVICES = ("auto", "cuda", "cpu")


def _decode_device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", choices=DECODE_DEVICES, default="auto",
                   help="where integration and geometry run: cuda, cpu, or 'auto' (cuda when Warp sees a GPU)")


def _decode_one(archive: Archive, clip_id: str, frames: slice | None, *, world: bool) -> DecodedClip:
    """One clip through the batch path (a batch of one), raising on a damaged clip."""
    return archive.decode_many([clip_id], frames=frames, world=world).clip(0)


class _ClipsBar:
    """A ``\\r`` bar of clips done, on a terminal only (a log gets just the summary line)."""

    def __init__(self, what: str) -> None:
        self.stream: TextIO = sys.stderr
        self.tty = self.stream.isatty()
        self.what = what
        self.start = time.monotonic()

    def __call__(self, p: ExportProgress) -> None:
        if not self.tty:
            return
        frac = p.clips_done / p.clips_total if p.clips_total else 1.0
        filled = int(round(frac * 30))
        self.stream.write(f"\r{self.what}: [{'#' * filled}{'.' * (30 - filled)}] {frac:4.0%} {p.clips_done}/"
                          f"{p.clips_total} clips, {p.failed} failed, {time.monotonic() - self.start:.0f}s")
        if p.clips_done == p.clips_total:
            self.stream.write("\n")
        self.stream.flush()


def _export_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("out_dir", metavar="OUT_DIR", help="folder for the files (clip 'a/b' becomes OUT_DIR/a/b.bvh)")
    p.add_argument("--where", metavar="EXPR", help="only the clips of this query (see 'query'); default all")
    p.add_argument("--format", choices=FORMATS, default="bvh", help="bvh (default) or npz (arrays, world positions)")
    p.add_argument("--overwrite", action="store_true", help="replace files that exist")
    _decode_device_arg(p)
    p.add_argument("--json", action="store_true", help="print the export report as JSON on stdout")


@command("export", "decode all clips (or a query's) to a folder of BVH or NPZ files", _export_args)
def _export(args: argparse.Namespace) -> int:
    archive = Archive.open(args.archive)
    ids = archive.query(args.where, ["clip_id"]).column("clip_id").to_pylist() if args.where else None
    report = export_clips(archive, args.out_dir, ids, fmt=args.format, overwrite=args.overwrite,
                          device=_device(args.device), on_progress=_ClipsBar("export"))
    if args.json:
        _print_json(report.to_dict())
    for clip_id, reason in report.failed.items():
        _message(f"failed: {clip_id}: {reason}")
    _message(f"{report.out_dir}: {len(report.written)} clips written, {len(report.failed)} failed")
    return EXIT_OK if report.ok else EXIT_FAILURES


def _size(text: str) -> tuple[int, int]:
    """``WxH`` in pixels."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size must be 16..8192 pixels a side, got {text!r}")
    return w, h


def _preview_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("clip_id", metavar="CLIP_ID")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="OUT.png (filmstrip) or OUT.gif (animation)")
    p.add_argument("--compare", metavar="FILE", help="the original BVH, drawn beside the decoded clip with the error")
    p.add_argument("--frames", type=int, metavar="N", help="frames shown (default 8 in a filmstrip, 100 in a GIF)")
    p.add_argument("--size", type=_size, metavar="WxH", help="image size in pixels (default by frames and views)")
    p.add_argument("--fps", type=float, metavar="F", help="GIF frame rate (default: the clip's speed)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")


@command("preview", "draw a clip as a filmstrip (.png) or a stick-figure animation (.gif)", _preview_args)
def _preview(args: argparse.Namespace) -> int:
    out = Path(args.output)
    if out.exists() and not args.overwrite:
        raise ArchiveExistsError(f"{out} exists; pass --overwrite to replace it")
    preview_clip(Archive.open(args.archive), args.clip_id, out, compare=args.compare, frames=args.frames,
                 size=args.size, fps=args.fps)
    _message(f"{args.clip_id} -> {out}")
    return EXIT_OK


# ---- entry point ----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mocap-archive", description="Error-bounded, GPU-batched archiver for BVH motion-capture libraries."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in _COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except _USAGE_ERRORS as exc:
        _message(f"mocap-archive {args.command}: error: {exc}")
        return EXIT_USAGE
    except MocapArchiveError as exc:
        _message(f"mocap-archive {args.command}: error: {exc}")
        return EXIT_FAILURES


if __name__ == "__main__":
    sys.exit(main())


# ---- bench ----------------------------------------------------------------------------------


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="*", metavar="SOURCE",
                   help="BVH files, folders or globs (default: a synthetic library)")
    p.add_argument("--clips", type=int, default=8, metavar="N", help="synthetic clips when no SOURCE (default 8)")
    _codec_args(p)
    p.add_argument("--json", action="store_true")


@command("bench", "size, error and speed beside simpler codecs (BVH, BVH+zstd, SPBLF)", _bench_args)
def _bench(args: argparse.Namespace) -> int:
    from mocap_archive.archive.sources import discover
    from mocap_archive.bench import error_summary, load_clips, run_bench
    from mocap_archive.synthetic import synthetic_library

    if args.sources:
        clips, texts, skipped = load_clips([s.path for s in discover(args.sources)])
    else:
        clips, texts, skipped = synthetic_library(args.clips, seed=0), None, []
    for line in skipped:
        _message(f"skipped {line}")
    if not clips:
        _message("bench: no clip could be read")
        return EXIT_FAILURES
    report = run_bench(clips, texts, settings=_codec_settings(args), device=_device(args.device))
    report.skipped = skipped
    if args.json:
        _print_json({"clips": report.clips, "frames": report.frames, "bvh_bytes": report.bvh_bytes,
                     "acl_raw_bytes": report.acl_raw_bytes, "results": report.rows(), "skipped": skipped})
    else:
        rows = report.rows()
        _print_table(rows, list(rows[0]))
        _message(error_summary(report))
    return EXIT_FAILURES if skipped else EXIT_OK
