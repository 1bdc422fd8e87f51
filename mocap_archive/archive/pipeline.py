"""The local pack pipeline: read, admit, encode and write overlapped, so a pack is bound by its
slowest stage, not by their sum.

Four lanes run at once, joined by bounded hand-offs:

* a **read pool** over all cores reads, hashes and parses files (:func:`.stages.read_source`)
  ahead of the driver: at most ``2 x workers`` files and :data:`READ_AHEAD_BYTES` of BVH in
  flight;
* the **driver** (the calling thread) takes them in source order, decides each one
  (:meth:`.Transaction.admit`) and groups the admitted ones into batches;
* the **encode lane** runs ``Encoder.encode_batch`` on a batch (on the device): one thread,
  or two on a GPU (:func:`encode_depth`: one batch's kernels run while the other's coding
  keeps the host's cores busy);
* one **write thread** appends coded bytes to the shard files and completes their rows.

Double-buffered: while batch k encodes, batch k+1 is being parsed and batch k-1 written; the
driver hands batch k+1 over only once batch k is encoded (on a GPU, batch k+2 once batch k is),
so at most two batches of parsed motion exist (three on a GPU). Host memory of a pack is
therefore about

    2 x batch motion (3 on a GPU) (8 bytes x channels x frames: at most 48 bytes x (batch_samples + the
        largest clip's frames x joints), ~18.5 bytes a sample on CMU rigs)
    + the read-ahead (at most 2 x workers files and READ_AHEAD_BYTES of text, each with its
      motion, about 0.6x its text)
    + the encoder's working memory (its group budget, ``encode_batch(max_bytes=)``: 2 GiB on
      the CPU; on CUDA most of it is device memory)
    + the coded bytes of two batches and ~300 bytes of index row per clip of the whole run
    + with a process pool, ~225 MB RSS per reader process (its imports; much of it shared
      libraries),

with the defaults (4M samples, 16 threads) at most 2 x 200 MB + 256 MB of text with its motion,
~160 MB + the read-ahead on CMU clips, however large the library. Measured (2-core CPU machine,
``device="cpu"``): 60 CMU files with 1M-sample batches held at most 47.9 MB of parsed motion at
once (the formula: 55.2 MB); 120 files (300 MB of BVH) peaked at 1.73-1.76 GB RSS, against
1.66-1.73 GB for the sequential pack it replaced: the encoder's budget dominates.

**Threads or processes for reading.** Measured on the 2-core CPU machine (120 replicated CMU
files, 300 MB, the read stage alone, best of 2, loaded): threads 112 MB/s with one, 155 MB/s
with two (1.39x); processes 81-84 MB/s with one and 116-128 MB/s with two once started, but
starting two took 1.8-1.95 s (spawn, imports, Warp's CPU kernels), and shipping the parsed
float64 motion back costs a process about a quarter of its rate. Threads stop scaling early: a
parse thread holds the GIL for about 40-50 % of its time (header tokenising, line starts, array
set-up; only the Warp launch, file reads and sha256 release it, measured with a counting
probe thread), so a thread pool tops out near 2-2.5x one core, about 250-450 MB/s on the GPU
host's 16 cores (one core parses 199 MB/s there), below the 500 MB/s a pack must reach, while
16 processes give about 16 x 0.75 cores. So: threads up to 3 workers, or where the pack is too
small to repay the start (under :data:`PROCESS_POOL_MIN_BYTES` of BVH: at ~1 GB/s against
~250 MB/s, 2 s of start pay back after ~600 MB); a process pool otherwise (a library on a
16-core GPU host).
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from time import perf_counter
from typing import TYPE_CHECKING

from mocap_archive.archive.layout import ShardEntry
from mocap_archive.archive.shards import ShardWriter
from mocap_archive.archive.sources import SourceFile
from mocap_archive.archive.stages import (
    Batch,
    Batcher,
    BatchResult,
    CodedBatch,
    ReadFile,
    encode_stage,
    read_source,
    write_stage,
)
from mocap_archive.archive.transaction import Transaction
from mocap_archive.errors import MocapArchiveError

if TYPE_CHECKING:
    from mocap_archive.codec import Encoder

__all__ = [
    "READ_AHEAD_BYTES", "PROCESS_POOL_MIN_BYTES", "PROCESS_POOL_MIN_WORKERS", "use_processes", "encode_depth", "init_reader",
    "ReadPool", "run_pipeline"
]

#: BVH text being read and parsed ahead of the driver at most (one file always goes)
READ_AHEAD_BYTES = 256 << 20
#: a read pool of processes pays for its start (~2 s) only past this much BVH text
PROCESS_POOL_MIN_BYTES = 512 << 20
#: below this many readers, threads parse as fast as processes (the GIL caps them near 2x)
PROCESS_POOL_MIN_WORKERS = 4


def use_processes(workers: int, total_bytes: int) -> bool:
    """The read pool's kind when the caller leaves it open (see the module docstring)."""
    return workers >= PROCESS_POOL_MIN_WORKERS and total_bytes >= PROCESS_POOL_MIN_BYTES


def init_reader() -> None:
    """A reader process parses on the CPU: hide the GPUs (no CUDA context per process), and
    load the parse kernel once. With the GPUs hidden, Warp's native init prints "CUDA error
    100: no CUDA-capable device" on a machine that has one (once per reader): its stderr is
    muted while Warp starts."""
    os.environ["CUDA_VISIBLE_DEVICES"] = ""
    import warp as wp

    from mocap_archive.kernels import parse

    wp.config.quiet = True
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    wp.load_module(parse, device="cpu")


class ReadPool:
    """:func:`read_source` of every file on a pool, yielded in source order, with at most
    ``2 x workers`` files and ``ahead_bytes`` of text in flight. A process pool is handed its
    first files at once, so its workers start while the caller gets ready."""

    def __init__(
        self,
        files: Sequence[SourceFile],
        sizes: Sequence[int],
        workers: int,
        *,
        processes: bool,
        ahead_bytes: int = READ_AHEAD_BYTES,
    ) -> None:
        self.files, self.sizes, self.workers, self.ahead_bytes = files, sizes, workers, ahead_bytes
        self.pending: deque[Future[ReadFile]] = deque()
        self.ahead = self.next = 0
        self.executor: Executor
        if processes:
            self.executor = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=init_reader)
            self._fill()
        else:
            import warp as wp

            from mocap_archive.kernels import parse

            wp.load_module(parse, device="cpu")  # once, before threads launch it (loading is not thread-safe)
            self.executor = ThreadPoolExecutor(workers, thread_name_prefix="mocap-read")

    def _fill(self) -> None:
        files, sizes = self.files, self.sizes
        while self.next < len(files) and (
            not self.pending or (len(self.pending) < 2 * self.workers and self.ahead + sizes[self.next] <= self.ahead_bytes)
        ):
            self.pending.append(self.executor.submit(read_source, self.next, files[self.next]))
            self.ahead += sizes[self.next]
            self.next += 1

    def __iter__(self) -> Iterator[ReadFile]:
        while True:
            self._fill()
            if not self.pending:
                return
            i = self.next - len(self.pending)
            try:
                read = self.pending.popleft().result()
            except BrokenProcessPool:
                raise MocapArchiveError(f"a read worker process died while reading {self.files[i].path}") from None
            self.ahead -= self.sizes[i]
            yield read

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)


def _write_when_coded(coding: Future[CodedBatch], shards: ShardWriter) -> BatchResult:
    return write_stage(coding.result(), shards)


def encode_depth(device: str | None) -> int:
    """Batches a pack encodes at once: two on a GPU, whose stages take a fraction of the host's
    coding (zstd-19 on a thread pool), so one batch's kernels run while the other is coded;
    one on a CPU device or numpy, which already keep every core busy."""
    return 2 if device is not None and str(device).startswith("cuda") else 1


class _Lanes:
    """The driver's side of the overlapped stages: admission on the calling thread, the encode
    lane (:func:`encode_depth` threads), one write thread, joined by the hand-off that keeps
    ``encode_depth + 1`` batches of motion at most."""

    def __init__(self, txn: Transaction, encoder: Encoder, device: str | None, shards: ShardWriter) -> None:
        self.txn, self.encoder, self.device, self.shards = txn, encoder, device, shards
        self.depth = encode_depth(device)
        self.encode_pool = ThreadPoolExecutor(self.depth, thread_name_prefix="mocap-encode")
        self.write_pool = ThreadPoolExecutor(1, thread_name_prefix="mocap-write")
        self.writes: deque[Future[BatchResult]] = deque()
        self.coding: deque[Future[CodedBatch]] = deque()  # the batches being encoded
        self.spans: list[tuple[float, float]] = []  # each encode's start and end (the lane's busy time)

    def run(self, reads: Iterator[ReadFile], batcher: Batcher, started: float) -> None:
        """Admit every file read, encode and write its batches; returns once all are written
        (on an error, once the stages have stopped, so the shard writer may be removed)."""
        txn = self.txn
        try:
            for read in reads:
                if read.index == 0:
                    txn.timings.add({"first_read": perf_counter() - started})
                if txn.admit(read) and (batch := batcher.add(read)) is not None:
                    self._submit(batch)
                    del batch
                self._collect(block=False)
            if (batch := batcher.flush()) is not None:
                self._submit(batch)
                del batch
            self._collect(block=True)
        finally:
            self.encode_pool.shutdown(wait=True, cancel_futures=True)
            self.write_pool.shutdown(wait=True, cancel_futures=True)
            self.txn.timings.busy("encode", _covered(self.spans))

    def _collect(self, block: bool) -> None:
        while self.writes and (block or self.writes[0].done()):
            result = self.writes.popleft().result()
            self.txn.timings.busy("write", result.write_seconds)
            self.txn.add(result)

    def _encode(self, batch: Batch) -> CodedBatch:
        t0 = perf_counter()
        try:
            return encode_stage(self.encoder, batch, self.device)
        finally:
            self.spans.append((t0, perf_counter()))

    def _submit(self, batch: Batch) -> None:
        while len(self.coding) >= self.depth:  # hand batch k+depth over once batch k is encoded
            oldest = self.coding[0]
            while not oldest.done():
                wait([oldest, self.writes[0]], return_when=FIRST_COMPLETED)
                self._collect(block=False)
            self.coding.popleft().result()  # an encode that failed raises here
        coding = self.encode_pool.submit(self._encode, batch)
        self.coding.append(coding)
        self.writes.append(self.write_pool.submit(_write_when_coded, coding, self.shards))


def _covered(spans: list[tuple[float, float]]) -> float:
    """Seconds inside at least one of ``spans`` (encodes that overlap count once)."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def run_pipeline(
    txn: Transaction,
    files: Sequence[SourceFile],
    encoder: Encoder,
    *,
    device: str | None,
    shard_bytes: int,
    batcher: Batcher,
    read_workers: int | None = None,
    read_processes: bool | None = None,
) -> list[ShardEntry]:
    """Read, admit, encode and write every file into ``txn`` (overlapped, see the module
    docstring); returns the shard files written, ready for :meth:`Transaction.commit`.
    ``read_workers``: the read pool's size (default every core); ``read_processes``: a
    process pool (None: :func:`use_processes`)."""
    workers = max(1, read_workers or os.cpu_count() or 1)
    processes = use_processes(workers, sum(txn.sizes)) if read_processes is None else read_processes
    timings = txn.timings
    timings.read_workers, timings.read_pool = workers, "processes" if processes else "threads"
    started = perf_counter()
    reads = ReadPool(files, txn.sizes, workers, processes=processes)  # reader processes start now ...
    try:
        if device is not None:
            from mocap_archive.codec.stages import load_kernels

            # ... while this loads, before the encode lane and readers launch any
            load_kernels(device, encoder.settings.coder, encoder.settings.rdoq != "off")
        with ShardWriter(txn.root, txn.generation, shard_bytes=shard_bytes) as shards:
            _Lanes(txn, encoder, device, shards).run(reads, batcher, started)
            t0 = perf_counter()
            shards.close()  # the last shard's fsync: part of writing
            closing = perf_counter() - t0
    finally:
        reads.close()
    timings.add({"write": closing})
    timings.busy("write", closing)
    stages = timings.stages
    timings.busy("read", (stages.get("read", 0.0) + stages.get("parse", 0.0)) / workers)
    return shards.entries
