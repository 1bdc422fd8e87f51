"""``mocap-archive``: the command line over :mod:`mocap_archive.archive`.

Only parses and checks arguments, picks the device and calls the public API. Messages and
progress go to stderr, results to stdout (``--json`` for machine-readable output). Exit codes:
0 ok, 1 some clips or files failed (or the archive is damaged, or the system refused: disk
full, permissions), 2 usage errors. No traceback reaches a user: every error is one line, and
``--debug`` (or ``MOCAP_ARCHIVE_DEBUG=1``) shows the traceback of an unexpected one.

Subcommands register themselves with :func:`command`; adding one is a ``configure(parser)``
function plus a decorated ``run(args) -> int``. Each ``run`` imports what it calls, so ``ls``,
``query`` and ``info`` never load Warp; commands that run kernels call :func:`warp_device`
before they write anything.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mocap_archive import __version__
from mocap_archive.codec.entropy import CODER_IDS, check_encoder, coder_names
from mocap_archive.codec.settings import METRICS, PREDICTORS, RDOQ, REPRESENTATIONS, WRITABLE_VERSIONS, CodecSettings
from mocap_archive.errors import ArchiveExistsError, ClipNotFoundError, MocapArchiveError, SettingsError

if TYPE_CHECKING:
    from mocap_archive.archive import Archive, PackProgress, PackReport
    from mocap_archive.archive.export import ExportProgress
    from mocap_archive.codec import DecodedClip

__all__ = ["main", "build_parser", "command", "warp_device", "output_path", "frame_range"]

EXIT_OK, EXIT_FAILURES, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
DEVICES = ("auto", "cuda", "cpu", "numpy")
DEBUG_ENV = "MOCAP_ARCHIVE_DEBUG"
#: misuse, reported with exit code 2 (fix the command); other library errors give 1
_USAGE_ERRORS = (SettingsError, ArchiveExistsError, ClipNotFoundError, FileNotFoundError)
_SUMMARY_COLUMNS = ["clip_id", "frames", "fps", "joints", "duration", "coded_bytes", "bvh_bytes", "max_error"]
#: metres per unit, for --units and the unit suffixes of --error-bound / --shell-distance
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}
ACL_SHELL_DISTANCE_M = 0.03  # ACL's default shell distance, 3 cm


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


def _bytes(n: float) -> str:
    """Decimal units, as the pack summary's MB: 850 B, 10.6 KB, 433.8 KB, 1.33 MB."""
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if abs(n) >= size:
            return f"{n / size:.{2 if unit != 'KB' else 1}f} {unit}"
    return f"{int(n)} B"


def _trimmed(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


#: how a column is shown in text tables, by name; --json keeps the raw numbers
_FORMATS: dict[str, Callable[[Any], str]] = {
    **dict.fromkeys(("coded_bytes", "bvh_bytes", "acl_raw_bytes", "shard_bytes", "length", "bytes"), _bytes),
    **dict.fromkeys(("max_error", "max_position_error", "mean_position_error", "error_bound", "bound"),
                    lambda v: f"{v:.3g}"),
    **dict.fromkeys(("duration", "duration_s"), lambda v: f"{v:.2f} s"),
    **dict.fromkeys(("vs_bvh", "vs_acl_raw", "ratio_vs_bvh", "ratio_vs_acl_raw"), lambda v: f"{v:.1f}x"),
    "fps": lambda v: _trimmed(v, 2),  # 120.0000480000192 -> 120, 29.97 stays
    "frame_time": lambda v: f"{v:.6g} s",
}
_ERROR_NOTE = "errors are in the files' length unit"


def _cell(column: str, value: Any) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and column in _FORMATS:
        return _FORMATS[column](value)
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, datetime):
        return value.isoformat(timespec="seconds")
    if isinstance(value, list):
        return "; ".join(map(str, value))
    return str(value)


def _print_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    """Aligned text columns on stdout, numbers with units and right-aligned."""
    cells = [[_cell(c, r[c]) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    numeric = [bool(rows) and all(isinstance(r[c], (int, float)) for r in rows) for c in columns]
    for line in [list(columns)] + cells:
        sys.stdout.write("  ".join(v.rjust(w) if num else v.ljust(w) for v, w, num in zip(line, widths, numeric)).rstrip() + "\n")


class _Progress:
    """One ``\\r`` status line on a terminal, redrawn per file; nothing when stderr is not a
    terminal (logs and pipes get the result lines only)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.stream: IO[str] = sys.stderr
        self.on = self.stream.isatty()
        self.start = time.monotonic()
        self.width = 0

    def show(self, text: str) -> None:
        if not self.on:
            return
        line = f"{self.label}: {text}, {time.monotonic() - self.start:.0f}s"
        self.stream.write("\r" + line.ljust(self.width))
        self.stream.flush()
        self.width = len(line)

    def close(self) -> None:
        if self.on and self.width:
            self.stream.write("\n")
            self.width = 0

    def pack(self, p: PackProgress) -> None:
        """``on_progress`` of pack / append: files read, then encoded, batch by batch."""
        frac = p.bytes_done / p.bytes_total if p.bytes_total else 1.0
        bar = "#" * round(frac * 20)
        read = max(p.files_read, p.files_done)
        self.show(
            f"[{bar.ljust(20, '.')}] {read}/{p.files_total} files read, {p.files_done} done: "
            f"{p.clips_packed} packed, {p.failed} failed"
        )


def _report_pack(report: PackReport, as_json: bool) -> int:
    if as_json:
        _print_json(report.to_dict())
    for d in report.duplicates:
        _message(f"duplicate: {d.source_path} has the same bytes as clip {d.duplicate_of!r}, skipped")
    for f in report.failed:
        where = f"{f.source_path}:{f.line}" if f.line is not None else f.source_path
        _message(f"failed: {where}: {f.reason} ({f.error})")
    if any(f.error == "ClipIdCollision" for f in report.failed):
        _message("hint: --source-names or --prefix NAME give clips from different sources different ids")
    t = report.totals()
    _message(
        f"{report.archive}: {t['clips']} clips packed, {len(report.duplicates)} duplicates, "
        f"{len(report.failed)} failed in {report.seconds:.1f}s; {_bytes(t['bvh_bytes'])} BVH -> "
        f"{_bytes(t['coded_bytes'])} ({t['ratio_vs_bvh']:.1f}x), max error {t['max_error']:.3g} "
        "(in the files' length unit)"
    )
    return EXIT_OK if report.ok else EXIT_FAILURES


# ---- devices --------------------------------------------------------------------------------

#: what Warp's native library prints on stderr when a machine has no NVIDIA driver
_NO_DRIVER_NOTICE = "Could not find or load the NVIDIA CUDA driver"


@contextmanager
def _native_stderr_filtered(drop: str) -> Iterator[None]:
    """Capture file descriptor 2 (C code's stderr, which ``sys.stderr`` cannot redirect) and
    pass on every line but those containing ``drop``."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            kept = [ln for ln in captured.read().decode(errors="replace").splitlines(True) if drop not in ln]
            sys.stderr.write("".join(kept))


def warp_device(name: str) -> str | None:
    """The kernel device for ``--device NAME``, checked before anything is written: None for
    the numpy path, else "cuda" or "cpu" (``auto``: cuda when Warp sees a GPU). Warp's notice
    about a missing NVIDIA driver is shown only when ``cuda`` was asked for."""
    import mocap_archive.kernels  # noqa: F401  (configures Warp: quiet, warnings only)
    import warp as wp

    if name == "cuda":
        wp.init()
        if wp.get_cuda_device_count() == 0:
            raise SettingsError("--device cuda: no CUDA device (Warp found no NVIDIA GPU or driver); use --device cpu")
        return "cuda"
    with _native_stderr_filtered(_NO_DRIVER_NOTICE):  # the numpy path still runs a few CPU kernels
        wp.init()
    if name == "numpy":
        return None
    return "cuda" if name == "auto" and wp.get_cuda_device_count() > 0 else "cpu"


def _device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", choices=DEVICES, default="auto",
                   help="Warp kernels on cuda or cpu, 'auto' (cuda when Warp sees a GPU, else cpu; "
                        "the default), or the numpy reference path")


# ---- codec options --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Length:
    """A length as typed: a number, with a unit suffix or in the files' own unit (None)."""

    value: float
    unit: str | None
    text: str

    def __str__(self) -> str:
        return self.text


def _coder(name: str) -> str:
    """An entropy coder that encodes; a decode-only legacy one ("ctx1") is refused with why."""
    if name in CODER_IDS:
        try:
            check_encoder(name)
        except SettingsError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return name  # unknown names: argparse lists the choices


def _length(text: str) -> _Length:
    """``0.01`` (the files' unit) or ``3cm``, ``0.5 mm``, ``1in``: a positive length."""
    raw = text.strip()
    unit = next((u for u in sorted(UNITS, key=len, reverse=True) if raw.lower().endswith(u)), None)
    number = raw[: -len(unit)].strip() if unit else raw
    try:
        value = float(number)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a positive number, optionally with a unit ({', '.join(UNITS)}), got {text!r}"
        ) from None
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return _Length(value, unit, text)


def _in_file_units(length: _Length, units: str | None, flag: str) -> float:
    if length.unit is None:
        return length.value
    if units is None:
        raise SettingsError(f"{flag} {length}: a unit needs --units (the length unit of the BVH files)")
    return length.value * UNITS[length.unit] / UNITS[units]


def _codec_args(p: argparse.ArgumentParser, *, defaults: bool = True) -> None:
    """Codec options shared by the commands that encode; ``defaults=False`` (append) leaves
    unset options None, so only options the user typed are compared with the archive's."""
    d = CodecSettings()

    def default(value: Any) -> Any:
        return value if defaults else None

    p.add_argument("--units", choices=list(UNITS), default=None,
                   help="the BVH files' length unit, when known (BVH does not record it): lets "
                        "--error-bound and --shell-distance take a unit, as in 0.5mm or 3cm")
    p.add_argument("--error-bound", type=_length, default=default(_Length(d.error_bound, None, str(d.error_bound))),
                   metavar="EPS",
                   help=f"largest world-space error of any joint or End Site (or shell vertex) in any frame, "
                        f"in the files' length unit, or with a unit and --units (default {d.error_bound})")
    p.add_argument("--metric", choices=METRICS, default=default(d.metric),
                   help="what the bound holds on: 'position' of every joint and End Site (default), or "
                        "'shell', ACL's error on virtual vertices --shell-distance out along each joint's "
                        "axes, which bounds twist too")
    p.add_argument("--shell-distance", type=_length, default=None, metavar="DIST",
                   help="with --metric shell: how far out the shell vertices sit, in the files' unit or with "
                        "a unit and --units (default: ACL's 3cm when --units is given, else "
                        f"{d.shell_distance:g} file units)")
    p.add_argument("--representation", choices=REPRESENTATIONS, default=default(d.representation),
                   help="how rotations are coded: 'local' rotation vectors relative to the decoded parent, "
                        "'two-angle' (the paper's link direction plus twist), or 'auto' (both, keeping the "
                        "smaller per clip; the default)")
    p.add_argument("--predictor", choices=PREDICTORS, default=default(d.predictor), metavar="NAME",
                   help=f"temporal predictor, one of {', '.join(PREDICTORS)} (default {d.predictor}: the "
                        "cheapest of last/linear/damped/accel/half-accel per stream; ik and ik-velocity need two-angle)")
    p.add_argument("--coder", type=_coder, choices=coder_names(), default=default(d.coder),
                   help=f"entropy coder of the residual streams (default {d.coder}; rans needs "
                        "pip install 'mocap-archive[rans]')")
    p.add_argument("--segment-frames", type=int, default=default(d.segment_frames), metavar="K",
                   help=f"seekable segments: clips of at least 2K frames are cut into segments of about K "
                        f"frames that decode on their own, so 'get --frames' reads only what it needs "
                        f"(default {d.segment_frames}; 0: one segment a clip)")
    p.add_argument("--rdoq", choices=RDOQ, default=default(d.rdoq),
                   help="rate-distortion-optimised quantisation: move each frame's integers by one where "
                        "that saves bits and the frame stays within the bound; priced as 'units' (zstd's "
                        "kind of estimate), 'context' (ctx's) or 'both' (two codings, the smaller kept). "
                        "With both and zstd, 10-11 %% smaller on the ACL and dev clips, at about 5x the "
                        f"encode time on a CPU (default {d.rdoq})")
    p.add_argument("--format-version", type=int, choices=WRITABLE_VERSIONS, default=default(d.format_version),
                   metavar="N", help="the newest clip format the archive may need: 4 leaves out the accel "
                                     "predictors, so that readers of clip format 4 decode every clip "
                                     f"(3-6 %% larger); default {d.format_version}, each clip in the oldest "
                                     "format that holds it")


def _codec_values(args: argparse.Namespace) -> dict[str, Any]:
    """The codec options typed (or defaulted), as CodecSettings fields."""
    values: dict[str, Any] = {}
    if args.error_bound is not None:
        values["error_bound"] = _in_file_units(args.error_bound, args.units, "--error-bound")
    if args.shell_distance is not None:
        values["shell_distance"] = _in_file_units(args.shell_distance, args.units, "--shell-distance")
    elif args.units is not None and (args.metric == "shell"):
        values["shell_distance"] = ACL_SHELL_DISTANCE_M / UNITS[args.units]
    for name in ("metric", "representation", "predictor", "coder", "segment_frames", "rdoq", "format_version"):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    return values


def _codec_settings(args: argparse.Namespace) -> CodecSettings:
    settings = CodecSettings(**_codec_values(args))
    if settings.metric == "shell" and args.units is None and args.shell_distance is None:
        _message(f"note: shell vertices sit {settings.shell_distance:g} file units out; give --units "
                 "(for ACL's 3 cm) or --shell-distance")
    return settings


def _settings_line(codec: dict[str, Any]) -> str:
    shell = f" at {codec['shell_distance']:g} file units" if codec.get("metric") == "shell" else ""
    return (
        f"error bound {codec['error_bound']:g} file units, metric {codec['metric']}{shell}, "
        f"representation {codec['representation']}, predictor {codec['predictor']}, coder {codec['coder']}"
        + (f", rdoq {codec['rdoq']}" if codec.get("rdoq", "off") != "off" else "")
    )


def _naming_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prefix", default="", metavar="NAME",
                   help="start every clip id with NAME/ (e.g. --prefix cmu: 01/01_01 becomes cmu/01/01_01), "
                        "so libraries from several sources can share one archive")
    p.add_argument("--source-names", action="store_true",
                   help="start each clip id with its source folder's name: 'pack col/a col/b' gives a/take "
                        "and b/take instead of two clashing 'take' ids")


# ---- pack / append --------------------------------------------------------------------------


def _pack_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="BVH files, folders (recursive) or globs")
    p.add_argument("-o", "--output", required=True, metavar="ARCHIVE", help="archive folder to create")
    _codec_args(p)
    _device_arg(p)
    _naming_args(p)
    p.add_argument("--shard-size", type=float, default=256, metavar="MB", help="shard file size (default 256)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing archive")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="pack on a Ray cluster: 'auto' (the one this node is in), 'local' (start one here) or "
                        "ray://HOST:10001; GPU actors encode with Warp on cuda, CPU actors with numpy, unless "
                        "--device says otherwise (needs pip install 'mocap-archive[ray]')")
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
    if args.workers is not None and args.workers < 1:
        raise SettingsError(f"--workers must be at least 1, got {args.workers}")
    out = Path(args.output)
    if (out / "manifest.json").exists() and not args.overwrite:
        raise ArchiveExistsError(f"{out} is an archive already; add --overwrite to replace it")
    common = dict(settings=settings, shard_bytes=int(args.shard_size * (1 << 20)), overwrite=args.overwrite,
                  prefix=args.prefix, source_names=args.source_names)
    progress = _Progress("pack")
    if args.ray:  # the cluster's devices, not this machine's, run the kernels
        from mocap_archive.archive.distributed import pack_distributed

        device = None if args.device == "numpy" else args.device

        def run() -> PackReport:
            return pack_distributed(args.sources, out, address=args.ray, workers=args.workers, device=device,
                                    on_progress=progress.pack, **common)
    else:
        from mocap_archive.archive import pack

        local = warp_device(args.device)

        def run() -> PackReport:
            return pack(args.sources, out, device=local, on_progress=progress.pack, **common)

    try:
        report = run()
    finally:
        progress.close()
    return _report_pack(report, args.json)


def _append_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="BVH files, folders (recursive) or globs")
    _codec_args(p, defaults=False)
    _device_arg(p)
    _naming_args(p)
    p.add_argument("--json", action="store_true", help="print the append report as JSON on stdout")


@command("append", "add BVH files to an archive, coded with the archive's own settings "
                   "(new shards; committed data untouched)", _append_args)
def _append(args: argparse.Namespace) -> int:
    from mocap_archive.archive import append
    from mocap_archive.archive.layout import read_manifest

    codec = CodecSettings.from_dict(read_manifest(Path(args.archive)).codec).to_dict()  # older: defaults filled in
    typed = _codec_values(args)
    differ = [k for k, v in typed.items() if codec.get(k) != v]
    if differ:
        flags = ", ".join(f"--{k.replace('_', '-')} {typed[k]}" for k in differ)
        raise SettingsError(
            f"append codes with the archive's settings ({_settings_line(codec)}); {flags} differs: "
            "pack a new archive to change them"
        )
    device = warp_device(args.device)
    _message(f"append: coding with the archive's settings: {_settings_line(codec)}")
    progress = _Progress("append")
    try:
        report = append(args.archive, args.sources, device=device, prefix=args.prefix,
                        source_names=args.source_names, on_progress=progress.pack)
    finally:
        progress.close()
    return _report_pack(report, args.json)


# ---- query / ls / info ----------------------------------------------------------------------


def _columns_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--columns", metavar="A,B",
                   help="comma-separated index columns to show (default: "
                        f"{','.join(_SUMMARY_COLUMNS)}; every column with --json); 'info ARCHIVE CLIP' "
                        "lists them all")


def _query_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("--where", metavar="EXPR",
                   help="a filter over index columns, e.g. \"frames > 1000 and fps >= 100\" or "
                        "\"clip_id LIKE 'cmu/%%'\"")
    _columns_arg(p)
    p.add_argument("--json", action="store_true", help="rows as a JSON array on stdout")


def _query_rows(args: argparse.Namespace, where: str | None) -> int:
    from mocap_archive.archive.reader import Archive

    archive = Archive.open(args.archive)
    columns = [c.strip() for c in args.columns.split(",") if c.strip()] if args.columns else None
    if columns is None and not args.json:
        columns = _SUMMARY_COLUMNS
    table = archive.query(where, columns)
    if args.json:
        _print_json(table.to_pylist())
    else:
        _print_table(table.to_pylist(), table.column_names)
        note = f"; {_ERROR_NOTE}" if any("error" in c for c in table.column_names) else ""
        _message(f"{table.num_rows} of {len(archive)} clips{note}")
    return EXIT_OK


@command("query", "list index rows matching a where-expression", _query_args)
def _query(args: argparse.Namespace) -> int:
    return _query_rows(args, args.where)


def _ls_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    _columns_arg(p)
    p.add_argument("--json", action="store_true", help="rows as a JSON array on stdout")


@command("ls", "list all clips (query without --where)", _ls_args)
def _ls(args: argparse.Namespace) -> int:
    return _query_rows(args, None)


def _info_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("clip_id", nargs="?", metavar="CLIP_ID", help="one clip's index row (default: the archive)")
    p.add_argument("--json", action="store_true", help="the summary as a JSON object on stdout")


@command("info", "summary of the archive, or of one clip", _info_args)
def _info(args: argparse.Namespace) -> int:
    from mocap_archive.archive.reader import Archive

    info = Archive.open(args.archive).info(args.clip_id)
    if args.json:
        _print_json(info)
    else:
        width = max(map(len, info))
        for key, value in info.items():
            shown = json.dumps(value) if isinstance(value, (dict, list)) else _cell(key, value)
            print(f"{key.ljust(width)}  {shown}")
        _message(_ERROR_NOTE)
    return EXIT_OK


# ---- get / verify ---------------------------------------------------------------------------


def frame_range(text: str) -> tuple[int | None, int | None]:
    """``A:B`` as typed (either side may be empty, negatives count from the end)."""
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return (int(start) if start.strip() else None, int(stop) if stop.strip() else None)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected A:B (frame numbers, B excluded; -100: is the last 100), got {text!r}"
        ) from None


def _frames_of(wanted: tuple[int | None, int | None] | None, frames: int, clip_id: str) -> slice | None:
    """The frames ``--frames`` selects of a clip of ``frames`` frames, refusing an empty pick."""
    if wanted is None:
        return None
    start, stop, _ = slice(*wanted).indices(frames)
    if stop <= start:
        shown = f"{'' if wanted[0] is None else wanted[0]}:{'' if wanted[1] is None else wanted[1]}"
        raise SettingsError(f"--frames {shown} selects no frames of {clip_id!r}, which has {frames} (0:{frames})")
    return slice(start, stop)


def output_path(text: str, overwrite: bool, suffixes: Sequence[str]) -> Path | None:
    """Check ``-o`` before any work: None for ``-`` (stdout); else a path whose ending (any
    case) is one of ``suffixes``, in an existing folder, not a folder itself, and new unless
    ``overwrite`` (a symlink, dangling or not, counts as existing and is replaced, not followed)."""
    if text == "-":
        return None
    out = Path(text)
    if out.is_dir():
        raise SettingsError(f"-o {text} is a folder; give a file name, such as {out / ('clip' + suffixes[0])}")
    if out.suffix.lower() not in suffixes:
        raise SettingsError(f"-o {text}: the name must end in {' or '.join(suffixes)} (or be - for stdout)")
    parent = out.parent
    if not parent.is_dir():
        raise SettingsError(f"-o {text}: the folder {parent} does not exist")
    if os.path.lexists(out) and not overwrite:
        raise ArchiveExistsError(f"{out} exists; add --overwrite to replace it")
    return out


def _get_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("clip_id", metavar="CLIP_ID")
    p.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="OUT.bvh, OUT.npz for numpy arrays, or - for BVH on stdout")
    p.add_argument("--frames", type=frame_range, metavar="A:B",
                   help="only frames A to B-1, counted from 0; negative counts from the end (--frames -100: "
                        "is the last 100); an empty range is an error")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")


@command("get", "decode one clip to BVH or .npz", _get_args)
def _get(args: argparse.Namespace) -> int:
    from mocap_archive.archive.export import write_decoded
    from mocap_archive.archive.reader import Archive
    from mocap_archive.bvh import write_bvh

    out = output_path(args.output, args.overwrite, (".bvh", ".npz"))
    archive = Archive.open(args.archive)
    frames = _frames_of(args.frames, archive.row(args.clip_id)["frames"], args.clip_id)
    warp_device("cpu")  # the decoder's kernels run on the CPU
    fmt = "bvh" if out is None else out.suffix.lower()[1:]
    decoded = _decode_one(archive, args.clip_id, frames, world=fmt == "npz")
    if out is None:
        sys.stdout.write(write_bvh(decoded.to_clip(source=args.clip_id), None))
        sys.stdout.flush()
    else:
        write_decoded(decoded, out, fmt, source=args.clip_id)  # atomic: a symlink at OUT is replaced
    span = "" if frames is None else f" (frames {frames.start}:{frames.stop})"
    _message(f"{args.clip_id}: {decoded.num_frames} frames{span} -> {'stdout' if out is None else out}")
    return EXIT_OK


def _verify_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("--sources", nargs="?", const="", metavar="FOLDER",
                   help="also decode every clip and measure it against its source BVH file with the archive's "
                        "metric and bound: the file the index names, or the one with its SHA-256 under FOLDER")
    p.add_argument("--json", action="store_true", help="the verify report as JSON on stdout")


@command("verify", "check every clip's checksum and decode it", _verify_args)
def _verify(args: argparse.Namespace) -> int:
    from mocap_archive.archive.reader import Archive

    archive = Archive.open(args.archive)
    warp_device("cpu")
    report = archive.verify()
    sources = None
    if args.sources is not None:
        progress = _Progress("verify --sources")
        try:
            sources = archive.check_sources(args.sources or None, on_progress=lambda r, done: progress.show(
                f"{done}/{r.clips} clips measured, {len(r.over_bound)} over their bound"))
        finally:
            progress.close()
    if args.json:
        _print_json({**report.to_dict(), "sources": sources.to_dict()} if sources else report.to_dict())
    for problem in report.problems:
        _message(f"problem: {problem}")
    for clip_id, reason in report.damaged.items():
        _message(f"damaged: {clip_id}: {reason}")
    _message(f"{report.archive}: {report.clips_checked} clips checked, {len(report.damaged)} damaged")
    if sources is None:
        return EXIT_OK if report.ok else EXIT_FAILURES
    for clip_id, (err, bound) in sources.over_bound.items():
        _message(f"over its bound: {clip_id}: max error {err:.6g} > {bound:g} against its source")
    for clip_id, why in sources.unchecked.items():
        _message(f"not checked: {clip_id}: {why}")
    _message(f"{report.archive}: {sources.checked} of {sources.clips} stored clips measured against their sources, "
             f"{len(sources.over_bound)} over their bound (worst max error / bound {sources.worst_ratio:.4f})")
    return EXIT_OK if report.ok and sources.ok else EXIT_FAILURES


# ---- demo -----------------------------------------------------------------------------------


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", help="keep the files here (default: a temporary folder, removed)")
    p.add_argument("--clips", type=int, default=12, metavar="N", help="synthetic clips (default 12)")


@command("demo", "pack a synthetic library and show sizes and errors", _demo_args)
def _demo(args: argparse.Namespace) -> int:
    if args.clips < 1:
        raise SettingsError("--clips must be at least 1")
    warp_device("cpu")
    if args.out:
        return _run_demo(Path(args.out), args.clips, kept=True)
    with tempfile.TemporaryDirectory(prefix="mocap-archive-demo-") as tmp:
        return _run_demo(Path(tmp), args.clips, kept=False)


def _run_demo(out: Path, clips: int, *, kept: bool) -> int:
    from mocap_archive.archive.demo import run_demo

    where = str(out) if kept else "a temporary folder, removed at the end (--out DIR keeps the files)"
    _message(f"demo: {clips} synthetic clips in {where}")
    progress = _Progress("demo")
    try:
        result = run_demo(out, clips=clips, on_progress=progress.pack)
    finally:
        progress.close()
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
    written = f" -> {result.roundtrip_path}" if kept else ""
    print(
        f"decoded {result.roundtrip_clip!r} back to BVH{written}; re-read max world error "
        f"{result.roundtrip_max_error:.3g} (bound {result.error_bound:g}; {_ERROR_NOTE})"
    )
    return _report_pack(result.report, as_json=False)


# ---- bulk decode: export, preview -----------------------------------------------------------

DECODE_DEVICES = ("auto", "cuda", "cpu")


def _decode_device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", choices=DECODE_DEVICES, default="auto",
                   help="where integration and geometry run: cuda, cpu, or 'auto' (cuda when Warp sees a GPU)")


def _decode_one(archive: "Archive", clip_id: str, frames: slice | None, *, world: bool) -> "DecodedClip":
    """One clip through the batch path (a batch of one), raising on a damaged clip."""
    return archive.decode_many([clip_id], frames=frames, world=world).clip(0)


def _export_args(p: argparse.ArgumentParser) -> None:
    from mocap_archive.archive.export import FORMATS

    p.add_argument("archive", metavar="ARCHIVE")
    p.add_argument("out_dir", metavar="OUT_DIR", help="folder for the files (clip 'a/b' becomes OUT_DIR/a/b.bvh)")
    p.add_argument("--where", metavar="EXPR", help="only the clips of this query (see 'query'); default all")
    p.add_argument("--format", choices=FORMATS, default="bvh", help="bvh (default) or npz (arrays, world positions)")
    p.add_argument("--overwrite", action="store_true", help="replace files that exist")
    _decode_device_arg(p)
    p.add_argument("--json", action="store_true", help="print the export report as JSON on stdout")


@command("export", "decode all clips (or a query's) to a folder of BVH or NPZ files", _export_args)
def _export(args: argparse.Namespace) -> int:
    from mocap_archive.archive.export import export_clips
    from mocap_archive.archive.reader import Archive

    archive = Archive.open(args.archive)
    ids = archive.query(args.where, ["clip_id"]).column("clip_id").to_pylist() if args.where else None
    progress = _Progress("export")

    def shown(p: "ExportProgress") -> None:
        progress.show(f"{p.clips_done}/{p.clips_total} clips, {p.failed} failed")

    try:
        report = export_clips(archive, args.out_dir, ids, fmt=args.format, overwrite=args.overwrite,
                              device=warp_device(args.device), on_progress=shown)
    finally:
        progress.close()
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
    from mocap_archive.archive.reader import Archive
    from mocap_archive.preview import preview_clip

    out = output_path(args.output, args.overwrite, (".png", ".gif"))
    if out is None:
        raise SettingsError("preview needs a file: -o NAME.png or NAME.gif")
    warp_device("cpu")
    preview_clip(Archive.open(args.archive), args.clip_id, out, compare=args.compare, frames=args.frames,
                 size=args.size, fps=args.fps)
    _message(f"{args.clip_id} -> {out}")
    return EXIT_OK


# ---- bench ----------------------------------------------------------------------------------


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="*", metavar="SOURCE",
                   help="BVH files, folders or globs (default: a synthetic library)")
    p.add_argument("--clips", type=int, default=8, metavar="N", help="synthetic clips when no SOURCE (default 8)")
    _codec_args(p)
    _device_arg(p)
    p.add_argument("--json", action="store_true", help="the results as JSON on stdout")


@command("bench", "size, error and speed beside simpler codecs (BVH, BVH+zstd, SPBLF)", _bench_args)
def _bench(args: argparse.Namespace) -> int:
    from mocap_archive.archive.sources import discover
    from mocap_archive.bench import error_summary, load_clips, run_bench
    from mocap_archive.synthetic import synthetic_library

    settings = _codec_settings(args)
    device = warp_device(args.device)
    progress = _Progress("bench")
    try:
        if args.sources:
            found = discover(args.sources)
            skipped = [f"{s.path}: {s.problem}" for s in found if s.problem]
            paths = [s.path for s in found if not s.problem]
            clips, texts, unread = load_clips(paths, lambda i, n: progress.show(f"reading {i}/{n} files"))
            skipped += unread
        else:
            clips, texts, skipped = synthetic_library(args.clips, seed=0), None, []
        for line in skipped:
            _message(f"skipped {line}")
        if not clips:
            _message("bench: no clip could be read")
            return EXIT_FAILURES
        report = run_bench(clips, texts, settings=settings, device=device,
                           on_stage=lambda name: progress.show(f"{name} on {len(clips)} clips"))
    finally:
        progress.close()
    report.skipped = skipped
    if args.json:
        _print_json({"clips": report.clips, "frames": report.frames, "bvh_bytes": report.bvh_bytes,
                     "acl_raw_bytes": report.acl_raw_bytes, "results": report.rows(), "skipped": skipped})
    else:
        rows = report.rows()
        _print_table(rows, list(rows[0]))
        _message(error_summary(report))
    return EXIT_FAILURES if skipped else EXIT_OK


# ---- entry point ----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mocap-archive", description="Error-bounded, GPU-batched archiver for BVH motion-capture libraries."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    debug_help = f"show the traceback of an unexpected error (or set {DEBUG_ENV}=1)"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in _COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
        p.set_defaults(run=cmd.run)
    return parser


def _join_dash_values(argv: list[str]) -> list[str]:
    """``--frames -100:`` as ``--frames=-100:``: argparse takes a value that starts with '-'
    (and is no plain number) for an option."""
    out: list[str] = []
    for arg in argv:
        if out and out[-1] == "--frames" and arg.startswith("-") and arg != "-":
            out[-1] = f"--frames={arg}"
        else:
            out.append(arg)
    return out


def _os_error_text(exc: OSError) -> str:
    """``/path: No space left on device`` rather than ``[Errno 28] ...``."""
    if exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return exc.strerror or str(exc)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(_join_dash_values(list(sys.argv[1:] if argv is None else argv)))
    debug = args.debug or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    where = f"mocap-archive {args.command}"
    try:
        return args.run(args)
    except _USAGE_ERRORS as exc:
        plain_os = isinstance(exc, OSError) and not isinstance(exc, MocapArchiveError)
        _message(f"{where}: error: {_os_error_text(exc) if plain_os else exc}")
        return EXIT_USAGE
    except MocapArchiveError as exc:
        _message(f"{where}: error: {exc}")
        return EXIT_FAILURES
    except OSError as exc:  # a full disk, a permission, a vanished file: the system's words, one line
        if isinstance(exc, BrokenPipeError):  # stdout closed early (get -o - | head): not an error of ours
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return EXIT_FAILURES
        _message(f"{where}: error: {_os_error_text(exc)}")
        return EXIT_FAILURES
    except KeyboardInterrupt:
        _message(f"{where}: interrupted")
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - the last resort: a bug of ours, said in one line
        if debug:
            raise
        _message(f"{where}: internal error: {type(exc).__name__}: {exc} "
                 f"(rerun with --debug or {DEBUG_ENV}=1 for the traceback, and please report it)")
        return EXIT_FAILURES


if __name__ == "__main__":
    sys.exit(main())
