"""Packing a library over a Ray cluster: ``pack_distributed(sources, out_dir, address=...)``.

The work is spread, the commit is not:

It runs the stages of :func:`pack` (:mod:`mocap_archive.archive.stages`) in other places:

* **read tasks** (CPU) run :func:`~.stages.read_source` on chunks of BVH files; each parsed
  clip is its own Ray object, so it goes from the reading node straight to the encoding one;
* the **driver** feeds the very :class:`~.transaction.Transaction` of :func:`pack`: it admits
  the files in source order (duplicates, aliases, id collisions, failures) and groups the
  admitted ones with a :class:`~.stages.Batcher`;
* **encode actors**, one per GPU (``num_gpus=1``, or a share with ``gpus_per_worker``; Warp
  initialised inside the actor, its device the GPU Ray assigned it) or, on a cluster without GPUs, one per CPU (``num_cpus=1``,
  the numpy path), run :func:`~.stages.encode_stage` and :func:`~.stages.write_stage` on a
  batch, into shard files of their own straight in the archive folder
  (``shards/shard-w<worker>-<batch>-<generation>-<part>-<token>.bin``), fsynced, and return
  the batch's :class:`~.stages.BatchResult`;
* the driver, holding the archive's writer lock all along, commits **one** index and manifest
  at the end (:meth:`Transaction.commit`, as :func:`pack` does).

So a worker that fails for good leaves the archive as it was (the manifest is never switched;
the driver deletes the shards nothing references before it raises), and a retried task never
duplicates clips: each batch's result is added once (a transaction refuses a batch twice), and
its shards are the ones that result lists. The archive is the one :func:`pack` makes of the
same files: the same clip ids, reports (packed, duplicates, failed, in source order), index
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

import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from mocap_archive.archive.layout import ShardEntry, writer_lock
from mocap_archive.archive.pack import prepare_new_archive
from mocap_archive.archive.report import EncodeWorker, PackProgress, PackReport
from mocap_archive.archive.shards import DEFAULT_SHARD_BYTES, ShardWriter
from mocap_archive.archive.sources import SourceFile, discover
from mocap_archive.archive.stages import Batch, Batcher, BatchResult, ReadFile, encode_stage, read_source, write_stage
from mocap_archive.archive.state import State, begin_write
from mocap_archive.archive.transaction import Transaction, file_size
from mocap_archive.codec import CodecSettings
from mocap_archive.errors import MocapArchiveError, SettingsError

__all__ = [
    "pack_distributed",
    "DistributedPackError",
    "RayNotInstalledError",
    "DEFAULT_DISTRIBUTED_BATCH_SAMPLES",
    "INSTALL_HINT",
    "plan_workers",
    "WorkerPlan",
    "worker_device",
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


def _read_files(files: list[tuple[int, SourceFile]]) -> tuple:
    """Read task: :func:`read_source` of each (index, file). Returns the reads without their
    clips first (small: the driver admits them), then one parsed :class:`Clip` (or None) per
    file, each its own object."""
    reads = [read_source(i, src) for i, src in files]
    return ([replace(r, clip=None) for r in reads], *[r.clip for r in reads])


def worker_device(device: str | None, gpu_ids: Sequence[str], visible: str | None) -> str | None:
    """An encode actor's Warp device: ``"cuda"`` means the GPU Ray assigned it. Ray limits the
    actor's ``CUDA_VISIBLE_DEVICES`` to that GPU, so it is the process's ``cuda:0``; where the
    variable lists more (or is unset: every GPU visible), the assigned GPU's place among them."""
    if device != "cuda" or not gpu_ids:
        return device
    gpu = str(gpu_ids[0])
    if visible is None:
        return f"cuda:{gpu}"
    listed = [v.strip() for v in visible.split(",")]
    if gpu not in listed:
        raise DistributedPackError(f"Ray assigned GPU {gpu}, but the worker sees CUDA_VISIBLE_DEVICES={visible!r}")
    return f"cuda:{listed.index(gpu)}"


class _EncodeActor:
    """Encode actor: one per GPU (or CPU). Holds an :class:`Encoder`; runs the encode and the
    write stage of a batch, into shard files of its own."""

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
        import ray

        from mocap_archive.codec import Encoder

        if device is not None:  # the Warp kernels: initialise Warp in this process
            import warp as wp

            wp.config.quiet = True
            wp.init()
        gpus = tuple(str(g) for g in ray.get_gpu_ids())
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        self.info = EncodeWorker(
            worker, worker_device(device, gpus, visible), ray.get_runtime_context().get_node_id(), os.getpid(), gpus, visible
        )
        self.root = Path(root)
        self.generation = generation
        self.encoder = Encoder(CodecSettings.from_dict(settings))
        self.shard_bytes = shard_bytes
        self.fault = fault

    def describe(self) -> EncodeWorker:
        return self.info

    def encode(self, number: int, reads: list[ReadFile], *clips: Any) -> BatchResult:
        """Encode and write one batch (``reads`` of its files, their ``clips`` arrive resolved).
        Everything it writes is under fresh names and only referenced through its return value,
        so running it again is harmless."""
        batch = Batch(number, [replace(r, clip=c) for r, c in zip(reads, clips)])
        coded = encode_stage(self.encoder, batch, self.info.device, threads=1)  # the actor holds one CPU
        del batch, clips
        t0 = time.perf_counter()
        with self._shards(number) as shards:
            result = write_stage(coded, shards, worker=self.info.worker)
        result.write_seconds = time.perf_counter() - t0  # the fsyncs included
        result.shards = list(shards.entries)
        return result

    def _shards(self, number: int) -> ShardWriter:
        stem = f"shard-w{self.info.worker:02d}-{number:05d}"
        if self.fault and self.fault["batch"] == number:
            label = f"worker {self.info.worker}, batch {number}"
            return _FaultyShards(self.root, self.generation, self.fault, label, shard_bytes=self.shard_bytes, stem=stem)
        return ShardWriter(self.root, self.generation, shard_bytes=self.shard_bytes, stem=stem)


class _FaultyShards(ShardWriter):
    """Test hook: after the first clip of a batch is written, die (``crash``, once per marker
    file: Ray restarts the actor and retries) or raise (``raise``: a failure for good)."""

    def __init__(self, root: Path, generation: int, fault: dict, label: str, **kw: Any) -> None:
        super().__init__(root, generation, **kw)
        self.fault, self.label = fault, label

    def write(self, data: bytes) -> tuple[str, int]:
        place = super().write(data)
        if self.fault["kind"] == "raise":
            raise RuntimeError(f"injected failure in {self.label}")
        marker = Path(self.fault["marker"])
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(1)
        return place


# ---- the driver ---------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerPlan:
    """How many encode actors of which kind, and the CPUs each read task asks for."""

    workers: int
    gpus: float  # per actor; 0 for CPU actors
    device: str | None
    read_cpus: float  # per read task; 0 when the actors hold every CPU


def plan_workers(
    resources: dict[str, float],
    workers: int | None,
    use_gpus: bool | None,
    device: str | None,
    gpus_per_worker: float = 1.0,
) -> WorkerPlan:
    """One encode actor per GPU of the cluster (``use_gpus``, default when it has any; with
    ``gpus_per_worker`` 0.5, two share each GPU), else one per CPU; ``workers`` caps them."""
    gpus = resources.get("GPU", 0)
    cpus = int(resources.get("CPU", 0))
    on_gpus = gpus > 0 if use_gpus is None else use_gpus
    if workers is not None and workers < 1:
        raise SettingsError(f"workers must be at least 1, got {workers}")
    if not 0 < gpus_per_worker <= 1 or (gpus_per_worker < 1 and round(1 / gpus_per_worker) * gpus_per_worker != 1):
        raise SettingsError(f"gpus_per_worker must be 1, 1/2, 1/3, ..., got {gpus_per_worker}")
    if on_gpus:
        if gpus < 1:
            raise SettingsError("use_gpus=True, but the Ray cluster has no GPUs")
        most = int(gpus / gpus_per_worker + 1e-9)
        n = workers or most
        if n > most:
            share = "" if gpus_per_worker == 1 else f" at {gpus_per_worker:g} GPU per worker"
            raise SettingsError(f"{n} GPU workers asked for, but the Ray cluster has {gpus:g} GPUs{share}")
    else:
        if cpus < 1:
            raise SettingsError("the Ray cluster has no CPUs")
        n = workers or cpus
        if n > cpus:
            raise SettingsError(f"{n} workers asked for, but the Ray cluster has {cpus} CPUs")
    if device == "auto":
        device = "cuda" if on_gpus else None
    # each actor holds one CPU; reads get CPUs of their own where some are left, else share them
    return WorkerPlan(n, gpus_per_worker if on_gpus else 0.0, device, 1.0 if cpus - n >= 1 else 0.0)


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
    gpus_per_worker: float = 1.0,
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
    """:func:`pack` over a Ray cluster; returns the same :class:`PackReport` (its ``workers``
    say where each actor ran, its ``timings`` the stage seconds summed over the cluster).

    Args:
        address: ``"auto"`` (the cluster this node belongs to), ``"local"`` (start a one-machine
            cluster for this call), ``"ray://host:10001"`` (Ray Client) or any ``ray.init``
            address. A Ray connection already made in this process is used as it is.
        workers: encode actors (default one per GPU, else one per CPU of the cluster).
        use_gpus: GPU actors (None: when the cluster has GPUs).
        gpus_per_worker: each GPU actor's share of a GPU (0.5: two actors per GPU, so one's
            host work overlaps the other's kernels).
        device: the encoder device inside the actors; ``"auto"``: ``"cuda"`` (the actor's own
            GPU) on GPU actors, None (the numpy reference path, as :func:`pack`'s default) on
            CPU actors.
        batch_samples, batch_files: size of one encode task (frames x joints, files); one task
            writes one shard file (more past ``shard_bytes``).
        read_files: files per read task.
        retries: Ray retries of a read task, and restarts / task retries of an encode actor
            whose process dies.
    """
    ray = _import_ray()
    settings = settings or CodecSettings()
    if shard_bytes < 1 or read_files < 1:
        raise SettingsError("shard_bytes and read_files must be positive")
    batcher = Batcher(batch_samples, batch_files)
    root = Path(out_dir)
    files = discover(sources, clip_ids=clip_ids, prefix=prefix, source_names=source_names)
    created = prepare_new_archive(root, overwrite)
    with writer_lock(root):
        committed = begin_write(root, archive_required=False)
        txn = Transaction(
            root, settings, start=State.empty(), committed=committed, files=files, created=created, on_progress=on_progress
        )
        with txn.aborting(), _connected(ray, address):
            plan = plan_workers(ray.cluster_resources(), workers, use_gpus, device, gpus_per_worker)
            run = _Run(ray, plan, txn, files, shard_bytes, retries, _fault)
            try:
                run.go(batcher, read_files)
                txn.report.workers = run.describe()
            except ray.exceptions.RayError as exc:
                raise DistributedPackError(f"distributed pack failed, {root} left as it was: {exc}") from None
            finally:
                run.stop()
            return txn.commit(run.shard_entries())


class _Run:
    """The driver's side of one distributed pack: read tasks, admission, encode tasks."""

    def __init__(
        self, ray: Any, plan: WorkerPlan, txn: Transaction, files: list[SourceFile], shard_bytes: int, retries: int,
        fault: dict | None,
    ) -> None:
        self.ray = ray
        self.plan = plan
        self.txn = txn
        self.files = files
        self.shards: dict[int, list[ShardEntry]] = {}  # per batch, from its one result
        opts: dict[str, Any] = {"max_restarts": retries, "max_task_retries": retries, "num_cpus": 1}
        if plan.gpus:
            opts["num_gpus"] = plan.gpus
        actor_cls = ray.remote(_EncodeActor).options(**opts)
        self.actors = [
            actor_cls.remote(str(txn.root), txn.generation, txn.settings.to_dict(), plan.device, k, shard_bytes, fault)
            for k in range(plan.workers)
        ]
        self.in_flight: dict[Any, int] = {}  # encode future -> actor
        self.load = [0] * plan.workers
        self.read = ray.remote(_read_files)
        self.read_opts = {"num_cpus": plan.read_cpus, "max_retries": retries}

    def go(self, batcher: Batcher, read_files: int) -> None:
        ray = self.ray
        chunks = [
            [(i, self.files[i]) for i in range(s, min(s + read_files, len(self.files)))]
            for s in range(0, len(self.files), read_files)
        ]
        # reads in flight: parsing is ~20x cheaper than encoding, so two keep CPU actors fed;
        # where reads have CPUs of their own (GPU actors), Ray spreads more over them
        window = 2 * self.plan.workers + 1 if self.plan.read_cpus else 2
        reads: dict[int, list[Any]] = {}
        clips: dict[int, Any] = {}  # file index -> its clip's object, until its batch is sent
        submitted = 0
        for c in range(len(chunks)):
            while submitted < len(chunks) and submitted < c + window:
                opts = {"num_returns": len(chunks[submitted]) + 1, **self.read_opts}
                reads[submitted] = self.read.options(**opts).remote(chunks[submitted])
                submitted += 1
            refs = reads.pop(c)
            for read, clip_ref in zip(ray.get(refs[0]), refs[1:]):
                if not self.txn.admit(read):
                    continue
                clips[read.index] = clip_ref
                if (batch := batcher.add(read)) is not None:
                    self._submit(batch, [clips.pop(f.index) for f in batch.files])
            self._poll(0)
        if (batch := batcher.flush()) is not None:
            self._submit(batch, [clips.pop(f.index) for f in batch.files])
        while self.in_flight:
            self._poll(None)
        self.txn.progress()
        stages = self.txn.timings.stages
        readers = max(1, int(self.ray.cluster_resources().get("CPU", 1)) - (self.plan.workers if self.plan.read_cpus else 0))
        timings = self.txn.timings
        timings.read_workers, timings.read_pool, timings.encode_workers = readers, "ray", self.plan.workers
        timings.busy("read", (stages.get("read", 0.0) + stages.get("parse", 0.0)) / readers)
        # an actor encodes, then writes its batch: one lane per actor
        timings.busy("encode", (stages.get("encode", 0.0) + stages.get("write", 0.0)) / self.plan.workers)

    def _submit(self, batch: Batch, clip_refs: list[Any]) -> None:
        while min(self.load) >= 2:  # keep at most two tasks queued per actor: memory stays bounded
            self._poll(None)
        k = self.load.index(min(self.load))
        reads = [replace(f, clip=None, skeleton=None) for f in batch.files]  # the clips travel as objects
        fut = self.actors[k].encode.remote(batch.number, reads, *clip_refs)
        self.in_flight[fut] = k
        self.load[k] += 1

    def _poll(self, timeout: float | None) -> None:
        if not self.in_flight:
            return
        ready, _ = self.ray.wait(list(self.in_flight), num_returns=1, timeout=timeout)
        for fut in ready:
            self.load[self.in_flight.pop(fut)] -= 1
            result: BatchResult = self.ray.get(fut)
            self.txn.add(result)  # once per batch: a retried task returns one result
            self.shards[result.number] = result.shards

    def describe(self) -> list[EncodeWorker]:
        return self.ray.get([a.describe.remote() for a in self.actors])

    def stop(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor, no_restart=True)
        self.actors = []

    def shard_entries(self) -> list[ShardEntry]:
        """Every batch's shards, in batch order; each must be visible here as written."""
        entries = [e for b in sorted(self.shards) for e in self.shards[b]]
        for e in entries:  # a worker's shard the driver cannot see means no shared filesystem
            if file_size(self.txn.root / e.file) != e.bytes:
                raise DistributedPackError(
                    f"shard {e.file} written by a worker is not at {self.txn.root / e.file} with {e.bytes} bytes: "
                    "the archive folder must be on a filesystem every Ray node sees at the same path"
                )
        return entries
