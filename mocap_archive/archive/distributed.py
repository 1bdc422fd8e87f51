"""Packing a library over a Ray cluster: ``pack_distributed(sources, out_dir, address=...)``.

The work is spread, the commit is not:

* **read tasks** (CPU) read, hash and parse chunks of BVH files; each parsed clip is its own
  Ray object, so it goes from the reading node straight to the encoding one;
* the **driver** decides, in source order and with the very rules of :func:`pack`, which files
  are packed, duplicates (same sha256) or failures (unreadable, id collision, bad BVH), and
  groups the packed ones into encode batches;
* **encode actors**, one per GPU (``num_gpus=1``, Warp initialised inside the actor, device
  ``"cuda"``) or, on a cluster without GPUs, one per CPU (``num_cpus=1``, the numpy path),
  encode a batch and write it to shard files of their own straight into the archive folder
  (``shards/shard-w<worker>-<batch>-<generation>-<part>-<token>.bin``), fsynced, and return the
  batch's index rows;
* the driver, holding the archive's writer lock all along, commits **one** index and manifest at
  the end, through the same commit as :func:`pack` (new Parquet files, then the manifest rename).

So a worker that fails for good leaves the archive as it was (the manifest is never switched;
the driver deletes the shards nothing references before it raises), and a retried task
never duplicates clips: results are kept per batch (a retry replaces, never adds) and rows are
deduplicated by clip id and sha256 at commit. The archive is the one :func:`pack` makes of the
same files: the same clip ids, reports (packed, duplicates, failed, in the same order), index
rows (all columns but ``shard``, ``offset`` and ``packed_at``) and coded bytes.

Every node must see the sources and the archive folder at the same path (a shared filesystem),
and have mocap-archive installed (``pip install 'mocap-archive[ray]'``). On a cluster::

    # on the head node
    ray start --head                        # port 6379; add --num-gpus N to override detection
    # on every other node
    ray start --address=HEAD:6379
    # on any node (the driver)
    mocap-archive pack /shared/mocap -o /shared/archive --ray auto        # --workers N to cap

From outside the cluster use Ray Client, ``--ray ray://HEAD:10001``; ``--ray local`` starts a
one-machine cluster for the length of the pack. Python::

    from mocap_archive.archive.distributed import pack_distributed
    report = pack_distributed(["/shared/mocap"], "/shared/archive", address="auto")

Ray is imported only here, lazily: the local path never needs it.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from mocap_archive.archive.index import ClipRecord, clip_row, skeleton_row
from mocap_archive.archive.layout import ShardEntry, now_utc, writer_lock
from mocap_archive.archive.pack import (
    DEFAULT_BATCH_CLIPS,
    DEFAULT_BATCH_SAMPLES,
    DuplicateFile,
    FailedFile,
    PackedClip,
    PackProgress,
    PackReport,
    _Claims,
    _Packer,
    _prepare_new_archive,
    _size,
)
from mocap_archive.archive.shards import DEFAULT_SHARD_BYTES, ShardWriter, checksum
from mocap_archive.archive.sources import discover
from mocap_archive.archive.state import State, begin_write
from mocap_archive.codec import CodecSettings
from mocap_archive.errors import BVHParseError, MocapArchiveError, SettingsError

__all__ = [
    "pack_distributed",
    "DistributedPackError",
    "RayNotInstalledError",
    "DEFAULT_DISTRIBUTED_BATCH_SAMPLES",
    "INSTALL_HINT",
]

#: frames x joints per encode task: smaller than a local batch, so work spreads over workers
DEFAULT_DISTRIBUTED_BATCH_SAMPLES = 1 << 19
#: files per encode task at most, however short they are
DEFAULT_BATCH_FILES = 32
#: files per read task
DEFAULT_READ_FILES = 16
INSTALL_HINT = "pip install 'mocap-archive[ray]'"


class RayNotInstalledError(MocapArchiveError, ImportError):
    """Distributed packing was asked for, but Ray is not installed."""


class DistributedPackError(MocapArchiveError):
    """A worker failed for good (after Ray's retries); the archive was left as it was."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayNotInstalledError(
            f"distributed packing needs Ray, which is not installed: {INSTALL_HINT} (or leave out --ray to pack locally)"
        ) from None
    return ray


# ---- what runs on the workers -------------------------------------------------------------


def _read_files(files: list[tuple[int, str, str]]) -> tuple:
    """Read task: hash and parse each (index, path, clip id). Returns the metadata list first
    (small, read by the driver), then one parsed :class:`Clip` (or None) per file.

    Failures are recorded as :func:`pack` records them (OSError; BVHParseError with its line;
    other library errors and ValueError), but not decided here: the driver checks duplicates
    and id collisions first, in source order, as the local pack does.
    """
    from mocap_archive.bvh import read_bvh

    metas: list[dict] = []
    clips: list[Any] = []
    for index, path, clip_id in files:
        meta: dict[str, Any] = {"index": index, "path": path, "clip_id": clip_id}
        clip = None
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            meta["io_error"] = str(exc)
        else:
            meta["sha256"] = hashlib.sha256(data).hexdigest()
            meta["bvh_bytes"] = len(data)
            try:
                clip = read_bvh(data, name=path)
                meta["skeleton"] = skeleton_row(clip.skeleton)
            except BVHParseError as exc:
                meta["failure"] = (type(exc).__name__, exc.reason, exc.line)
                clip = None
            except (MocapArchiveError, ValueError) as exc:  # ValueError: a hierarchy BVH cannot express
                meta["failure"] = (type(exc).__name__, str(exc), None)
                clip = None
            else:
                meta["samples"] = clip.num_frames * clip.skeleton.num_joints
        metas.append(meta)
        clips.append(clip)
    return (metas, *clips)


@dataclass(frozen=True)
class _BatchResult:
    """What an encode task hands back: per clip (file index, outcome), and its shard files."""

    batch: int
    worker: int
    packed: list[tuple[int, dict, PackedClip]]
    failed: list[tuple[int, FailedFile]]
    shards: list[ShardEntry]


class _EncodeWorker:
    """Encode actor: one per GPU (or CPU). Holds an :class:`Encoder`; writes its own shards."""

    def __init__(
        self,
        root: str,
        generation: int,
        settings: dict,
        device: str | None,
        worker: int,
        shard_bytes: int,
        fault: dict | None = None,
    ) -> None:
        from mocap_archive.codec import Encoder

        if device is not None:  # the Warp kernels: initialise Warp in this process
            import warp as wp

            wp.config.quiet = True
            wp.init()
        self.root = Path(root)
        self.generation = generation
        self.settings = CodecSettings.from_dict(settings)
        self.encoder = Encoder(self.settings)
        self.device = device
        self.worker = worker
        self.shard_bytes = shard_bytes
        self.fault = fault

    def encode(self, batch: int, items: list[dict], *clips: Any) -> _BatchResult:
        """Encode one batch (``items``: index, path, clip_id, sha256, bvh_bytes; ``clips`` arrive
        resolved) into new shard files. Everything it writes is under fresh names and only
        referenced through its return value, so running it again is harmless."""
        results = self.encoder.encode_batch(list(clips), device=self.device)
        packed_at = now_utc()
        packed: list[tuple[int, dict, PackedClip]] = []
        failed: list[tuple[int, FailedFile]] = []
        stem = f"shard-w{self.worker:02d}-{batch:05d}"
        with ShardWriter(self.root, self.generation, shard_bytes=self.shard_bytes, stem=stem) as shards:
            for item, clip, enc in zip(items, clips, results):
                if isinstance(enc, MocapArchiveError):
                    failed.append((item["index"], FailedFile(item["path"], item["clip_id"], type(enc).__name__, str(enc))))
                    continue
                shard, offset = shards.write(enc.data)
                self._maybe_fail(batch)
                rec = ClipRecord(
                    item["clip_id"], item["path"], item["sha256"], item["bvh_bytes"], shard, offset, checksum(enc.data)
                )
                row = clip_row(rec, clip, enc, self.settings, packed_at)
                packed.append(
                    (
                        item["index"],
                        row,
                        PackedClip(
                            item["clip_id"], item["path"], enc.frames, enc.joints, item["bvh_bytes"], enc.size,
                            enc.acl_raw_bytes, enc.max_error, self.settings.error_bound,
                        ),
                    )
                )
        return _BatchResult(batch, self.worker, packed, failed, list(shards.entries))

    def _maybe_fail(self, batch: int) -> None:
        """Test hook: die (``crash``, once per marker file: Ray restarts the actor and retries) or
        raise (``raise``: a failure for good) after half-writing a shard of batch ``fault["batch"]``."""
        f = self.fault
        if not f or batch != f["batch"]:
            return
        if f["kind"] == "raise":
            raise RuntimeError(f"injected failure in worker {self.worker}, batch {batch}")
        marker = Path(f["marker"])
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(1)


# ---- the driver ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Plan:
    workers: int
    gpus: bool
    device: str | None
    read_cpus: float  # per read task; 0 when the actors hold every CPU


def _plan(resources: dict[str, float], workers: int | None, use_gpus: bool | None, device: str | None) -> _Plan:
    """How many encode actors of which kind, from the cluster's resources."""
    gpus = int(resources.get("GPU", 0))
    cpus = int(resources.get("CPU", 0))
    on_gpus = gpus > 0 if use_gpus is None else use_gpus
    if workers is not None and workers < 1:
        raise SettingsError(f"workers must be at least 1, got {workers}")
    if on_gpus:
        if gpus < 1:
            raise SettingsError("use_gpus=True, but the Ray cluster has no GPUs")
        n = workers or gpus
        if n > gpus:
            raise SettingsError(f"{n} GPU workers asked for, but the Ray cluster has {gpus} GPUs")
    else:
        if cpus < 1:
            raise SettingsError("the Ray cluster has no CPUs")
        n = workers or cpus
        if n > cpus:
            raise SettingsError(f"{n} workers asked for, but the Ray cluster has {cpus} CPUs")
    if device == "auto":
        device = "cuda" if on_gpus else None
    # each actor holds one CPU; reads get CPUs of their own where some are left, else share them
    return _Plan(n, on_gpus, device, 1.0 if cpus - n >= 1 else 0.0)


@contextmanager
def _connected(ray: Any, address: str | None) -> Iterator[None]:
    """Connect to (or start) a cluster for the pack; reuse a connection the caller already made."""
    if ray.is_initialized():
        yield
        return
    try:
        if address == "local":
            ray.init(include_dashboard=False)
        else:
            ray.init(address=address)
    except ConnectionError as exc:
        raise DistributedPackError(
            f"no Ray cluster at {address!r} ({exc}); start one with `ray start --head`, or use address 'local'"
        ) from None
    try:
        yield
    finally:
        ray.shutdown()


def pack_distributed(
    sources: Sequence[str | Path] | str | Path,
    out_dir: str | Path,
    *,
    address: str | None = "auto",
    settings: CodecSettings | None = None,
    workers: int | None = None,
    use_gpus: bool | None = None,
    device: str | None = "auto",
    shard_bytes: int = DEFAULT_SHARD_BYTES,
    clip_ids: Sequence[str] | None = None,
    prefix: str = "",
    source_names: bool = False,
    overwrite: bool = False,
    batch_samples: int = DEFAULT_DISTRIBUTED_BATCH_SAMPLES,
    batch_files: int = DEFAULT_BATCH_FILES,
    read_files: int = DEFAULT_READ_FILES,
    retries: int = 2,
    on_progress: Callable[[PackProgress], None] | None = None,
    _fault: dict | None = None,
) -> PackReport:
    """:func:`pack` over a Ray cluster; returns the same :class:`PackReport`.

    Args:
        address: ``"auto"`` (the cluster this node belongs to), ``"local"`` (start a one-machine
            cluster for this call), ``"ray://host:10001"`` (Ray Client) or any ``ray.init``
            address. A Ray connection already made in this process is used as it is.
        workers: encode actors (default one per GPU, else one per CPU of the cluster).
        use_gpus: GPU actors (None: when the cluster has GPUs).
        device: the encoder device inside the actors; ``"auto"``: ``"cuda"`` on GPU actors,
            None (the numpy reference path, as :func:`pack`'s default) on CPU actors.
        batch_samples, batch_files: size of one encode task (frames x joints, files); one task
            writes one shard file (more past ``shard_bytes``).
        read_files: files per read task.
        retries: Ray retries of a read task, and restarts / task retries of an encode actor
            whose process dies.
    """
    ray = _import_ray()
    settings = settings or CodecSettings()
    if shard_bytes < 1 or batch_samples < 1 or batch_files < 1 or read_files < 1:
        raise SettingsError("shard_bytes, batch_samples, batch_files and read_files must be positive")
    root = Path(out_dir)
    files = discover(sources, clip_ids=clip_ids, prefix=prefix, source_names=source_names)
    problems = [f for f in files if f.problem is not None]  # unlistable folders and the like
    files = [f for f in files if f.problem is None]
    created = _prepare_new_archive(root, overwrite)
    with writer_lock(root):
        committed = begin_write(root, archive_required=False)
        packer = _Packer(root, settings, start=State.empty(), committed=committed, created=created)
        with packer.transaction(), _connected(ray, address):
            start = time.perf_counter()
            plan = _plan(ray.cluster_resources(), workers, use_gpus, device)
            run = _Run(ray, plan, root, packer, files, shard_bytes, retries, on_progress, _fault)
            try:
                run.go(batch_samples, batch_files, read_files)
            except ray.exceptions.RayError as exc:
                raise DistributedPackError(f"distributed pack failed, {root} left as it was: {exc}") from None
            finally:
                run.stop()
            run.finish(packer)
            for f in problems:
                packer._fail(f, "SourceError", f.problem)
            packer._commit(SimpleNamespace(entries=run.shard_entries))
            packer.report.seconds = time.perf_counter() - start
        return packer.report


class _Run:
    """The driver's state over one distributed pack."""

    def __init__(self, ray, plan, root, packer: _Packer, files, shard_bytes, retries, on_progress, fault) -> None:
        self.ray = ray
        self.plan = plan
        self.root = root
        self.files = files
        self.on_progress = on_progress
        self.sizes = [_size(f.path) for f in files]
        self.claims: _Claims = packer.claims
        self.skeleton_ids: set[str] = set()
        self.skeleton_rows: list[dict] = []
        self.duplicates: list[DuplicateFile] = []
        self.read_failed: list[tuple[int, FailedFile]] = []
        self.local_close: dict[int, int] = {}  # file index -> index of the file closing its local batch
        self.results: dict[int, _BatchResult] = {}
        self.batch_files: dict[int, list[int]] = {}
        self.done_files = 0
        self.done_bytes = 0
        self.reported = -1  # files_done of the last progress report
        self.shard_entries: list[ShardEntry] = []
        opts: dict[str, Any] = {"max_restarts": retries, "max_task_retries": retries, "num_cpus": 1}
        if plan.gpus:
            opts["num_gpus"] = 1
        actor_cls = ray.remote(_EncodeWorker).options(**opts)
        self.actors = [
            actor_cls.remote(str(root), packer.generation, packer.settings.to_dict(), plan.device, k, shard_bytes, fault)
            for k in range(plan.workers)
        ]
        self.in_flight: dict[Any, tuple[int, int]] = {}  # encode future -> (batch, actor)
        self.load = [0] * plan.workers
        self.read = ray.remote(_read_files)
        self.read_opts = {"num_cpus": plan.read_cpus, "max_retries": retries}

    # -- scheduling

    def go(self, batch_samples: int, batch_files: int, read_files: int) -> None:
        ray = self.ray
        chunks = [
            [(i, str(self.files[i].path), self.files[i].clip_id) for i in range(s, min(s + read_files, len(self.files)))]
            for s in range(0, len(self.files), read_files)
        ]
        # reads in flight: parsing is ~20x cheaper than encoding, so two keep CPU actors fed;
        # where reads have CPUs of their own (GPU actors), Ray spreads more over them
        window = 2 * self.plan.workers + 1 if self.plan.read_cpus else 2
        reads: dict[int, list[Any]] = {}
        submitted = 0
        batch: list[tuple[dict, Any]] = []
        samples = 0
        local = _LocalBatches(self.local_close)
        for c in range(len(chunks)):
            while submitted < len(chunks) and submitted < c + window:
                reads[submitted] = self.read.options(num_returns=len(chunks[submitted]) + 1, **self.read_opts).remote(chunks[submitted])
                submitted += 1
            refs = reads.pop(c)
            metas = ray.get(refs[0])
            for meta, clip_ref in zip(metas, refs[1:]):
                if not self._decide(meta):
                    self._file_done(meta["index"])
                    continue
                local.add(meta["index"], meta["samples"])
                batch.append((meta, clip_ref))
                samples += meta["samples"]
                if samples >= batch_samples or len(batch) >= batch_files:
                    self._submit(batch)
                    batch, samples = [], 0
            self._poll(0)
        if batch:
            self._submit(batch)
        local.close(len(self.files) - 1)
        while self.in_flight:
            self._poll(None)
        if self.reported != len(self.files):  # files decided after the last batch, or none at all
            self._progress()

    def _decide(self, meta: dict) -> bool:
        """:meth:`_Packer._read`'s decisions, in source order; True when the file is to be packed."""
        i, path, clip_id = meta["index"], meta["path"], meta["clip_id"]
        if "io_error" in meta:
            self.read_failed.append((i, FailedFile(path, clip_id, "OSError", meta["io_error"])))
            return False
        sha = meta["sha256"]
        outcome = self.claims.decide(path, clip_id, sha)
        if isinstance(outcome, DuplicateFile):
            self.duplicates.append(outcome)
            return False
        if isinstance(outcome, FailedFile):
            self.read_failed.append((i, outcome))
            return False
        if "failure" in meta:
            error, reason, line = meta["failure"]
            self.read_failed.append((i, FailedFile(path, clip_id, error, reason, line)))
            return False
        sk = meta["skeleton"]
        if sk["skeleton_id"] not in self.skeleton_ids:
            self.skeleton_rows.append(sk)
            self.skeleton_ids.add(sk["skeleton_id"])
        self.claims.claim(clip_id, sha)
        return True

    def _submit(self, batch: list[tuple[dict, Any]]) -> None:
        while min(self.load) >= 2:  # keep at most two tasks queued per actor: memory stays bounded
            self._poll(None)
        k = self.load.index(min(self.load))
        b = len(self.batch_files)
        keys = ("index", "path", "clip_id", "sha256", "bvh_bytes")
        items = [{key: meta[key] for key in keys} for meta, _ in batch]
        self.batch_files[b] = [m["index"] for m, _ in batch]
        fut = self.actors[k].encode.remote(b, items, *[ref for _, ref in batch])
        self.in_flight[fut] = (b, k)
        self.load[k] += 1

    def _poll(self, timeout: float | None) -> None:
        if not self.in_flight:
            return
        ready, _ = self.ray.wait(list(self.in_flight), num_returns=1, timeout=timeout)
        for fut in ready:
            b, k = self.in_flight.pop(fut)
            self.load[k] -= 1
            self.results[b] = self.ray.get(fut)  # keyed by batch: a retried task replaces, never adds
            for i in self.batch_files[b]:
                self._file_done(i)
            self._progress()

    def _file_done(self, i: int) -> None:
        self.done_files += 1
        self.done_bytes += self.sizes[i]

    def _progress(self) -> None:
        if self.on_progress is None:
            return
        self.reported = self.done_files
        packed = sum(len(r.packed) for r in self.results.values())
        failed = len(self.read_failed) + sum(len(r.failed) for r in self.results.values())
        self.on_progress(
            PackProgress(self.done_files, len(self.files), self.done_bytes, sum(self.sizes), packed, failed)
        )

    def stop(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor, no_restart=True)
        self.actors = []

    # -- assembling the report and the commit

    def finish(self, packer: _Packer) -> None:
        """Rows, report and shard list in :func:`pack`'s order; rows deduplicated by id and sha256."""
        packed = sorted((p for r in self.results.values() for p in r.packed), key=lambda p: p[0])
        seen_ids: set[str] = set()
        seen_sha: set[str] = set()
        for _, row, clip in packed:
            if row["clip_id"] in seen_ids or row["source_sha256"] in seen_sha:
                continue  # cannot happen with one result per batch; a guard against double counting
            seen_ids.add(row["clip_id"])
            seen_sha.add(row["source_sha256"])
            packer.rows.append(row)
            packer.report.packed.append(clip)
        packer.skeleton_rows = list(self.skeleton_rows)
        # the local pack reports a read failure when it reads the file, an encode failure after
        # the last file of its local batch has been read
        keyed = [((i, 0, i), f) for i, f in self.read_failed]
        keyed += [((self.local_close[i], 1, i), f) for r in self.results.values() for i, f in r.failed]
        packer.report.failed = [f for _, f in sorted(keyed, key=lambda kf: kf[0])]
        packer.report.duplicates = list(self.duplicates)
        entries = [e for b in sorted(self.results) for e in self.results[b].shards]
        for e in entries:  # a worker's shard the driver cannot see means no shared filesystem
            if _size(self.root / e.file) != e.bytes:
                raise DistributedPackError(
                    f"shard {e.file} written by a worker is not at {self.root / e.file} with {e.bytes} bytes: "
                    "the archive folder must be on a filesystem every Ray node sees at the same path"
                )
        self.shard_entries = entries


class _LocalBatches:
    """Where :func:`pack`'s batches (of :data:`DEFAULT_BATCH_SAMPLES`) would close, so encode
    failures can be reported in the local order."""

    def __init__(self, close: dict[int, int]) -> None:
        self.close_of = close
        self.open: list[int] = []
        self.samples = 0

    def add(self, index: int, samples: int) -> None:
        self.open.append(index)
        self.samples += samples
        if self.samples >= DEFAULT_BATCH_SAMPLES or len(self.open) >= DEFAULT_BATCH_CLIPS:
            self.close(index)

    def close(self, last: int) -> None:
        for i in self.open:
            self.close_of[i] = last
        self.open, self.samples = [], 0
