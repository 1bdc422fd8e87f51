"""What a pack or append reports: per file (packed, duplicate, failed), progress, stage seconds.

Plain dataclasses with no heavy imports, shared by the local pack and the Ray driver, so both
hand back the very same :class:`PackReport`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

__all__ = ["PackedClip", "DuplicateFile", "FailedFile", "PackProgress", "StageTimes", "EncodeWorker", "PackReport"]


@dataclass(frozen=True)
class PackedClip:
    clip_id: str
    source_path: str
    frames: int
    joints: int
    bvh_bytes: int
    coded_bytes: int
    acl_raw_bytes: int
    max_error: float
    error_bound: float


@dataclass(frozen=True)
class DuplicateFile:
    """A file whose bytes equal the stored clip ``duplicate_of``; not stored again. ``alias``:
    its own id was free and now names that clip too (False: the id was that clip's already)."""

    source_path: str
    clip_id: str
    duplicate_of: str
    alias: bool = False


@dataclass(frozen=True)
class FailedFile:
    """A file that was skipped; ``line`` is the 1-based BVH line where known."""

    source_path: str
    clip_id: str
    error: str  # exception class name
    reason: str
    line: int | None = None

    def __post_init__(self) -> None:
        # codec errors start with the clip's source path, which source_path already holds
        if self.reason.startswith(f"{self.source_path}: "):
            object.__setattr__(self, "reason", self.reason[len(self.source_path) + 2 :])


@dataclass(frozen=True)
class PackProgress:
    """Handed to ``on_progress`` after each file read (in source order) and each batch encoded
    and written: files finished (packed, duplicate or failed; a duplicate or a file that failed
    to read is finished once read), and files read so far."""

    files_done: int
    files_total: int
    bytes_done: int
    bytes_total: int
    clips_packed: int
    failed: int
    files_read: int = 0


#: the lanes of the pipeline, each a resource of its own: the read pool (reading, hashing and
#: parsing files), the driver (admission in source order), the encoder, the shard writer, the commit
LANES = ("read", "admit", "encode", "write", "commit")


@dataclass
class StageTimes:
    """Where a pack spent its time.

    ``stages``: seconds per stage, summed over the threads or processes that ran it: "read"
    (bytes and sha256) and "parse" (BVH text to a clip) on the read pool; the encoder's own
    stages as ``Encoder.encode_batch(timings=...)`` reports them ("analyse", "plan", "search",
    "predict", "code"; on a CPU device summed over its threads), "encode" (the wall time inside
    ``encode_batch``), "write" (shard files), "commit" (index tables and manifest) and, for a
    local pack, "first_read" (from the start to the first file read: the read pool's start).

    ``lanes``: busy wall-seconds of each lane of the pipeline (:data:`LANES`): "read" is the
    read and parse seconds divided by the pool's workers (their share of the wall clock when
    they all run at once), "encode" the wall time inside ``encode_batch`` (per encode worker
    on Ray). The lanes run at once, so the busiest one bounds the pack: :attr:`limiting`.
    """

    stages: dict[str, float] = field(default_factory=dict)
    lanes: dict[str, float] = field(default_factory=dict)
    read_workers: int = 1
    read_pool: str = ""  # "threads", "processes" or "ray"
    encode_workers: int = 1

    def add(self, stages: dict[str, float]) -> None:
        for name, seconds in stages.items():
            self.stages[name] = self.stages.get(name, 0.0) + seconds

    def busy(self, lane: str, seconds: float) -> None:
        self.lanes[lane] = self.lanes.get(lane, 0.0) + seconds

    @property
    def limiting(self) -> str:
        """The busiest lane ("" before anything ran)."""
        return max(self.lanes, key=lambda k: self.lanes[k]) if self.lanes else ""


@dataclass(frozen=True)
class EncodeWorker:
    """Where a batch was encoded: ``worker`` 0 in this process for a local pack, one per Ray
    actor otherwise; ``device`` the encoder's device (None: numpy), ``gpu_ids`` the GPUs Ray
    assigned the actor and ``cuda_visible_devices`` what its process saw."""

    worker: int
    device: str | None
    node: str = ""
    pid: int = 0
    gpu_ids: tuple[str, ...] = ()
    cuda_visible_devices: str | None = None


@dataclass
class PackReport:
    archive: str
    generation: int
    packed: list[PackedClip] = field(default_factory=list)
    duplicates: list[DuplicateFile] = field(default_factory=list)
    failed: list[FailedFile] = field(default_factory=list)
    seconds: float = 0.0
    timings: StageTimes = field(default_factory=StageTimes)
    workers: list[EncodeWorker] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when no file failed (duplicates are not failures)."""
        return not self.failed

    def totals(self) -> dict[str, int | float]:
        bvh = sum(c.bvh_bytes for c in self.packed)
        coded = sum(c.coded_bytes for c in self.packed)
        acl = sum(c.acl_raw_bytes for c in self.packed)
        return {
            "clips": len(self.packed),
            "frames": sum(c.frames for c in self.packed),
            "bvh_bytes": bvh,
            "coded_bytes": coded,
            "acl_raw_bytes": acl,
            "ratio_vs_bvh": bvh / coded if coded else 0.0,
            "ratio_vs_acl_raw": acl / coded if coded else 0.0,
            "max_error": max((c.max_error for c in self.packed), default=0.0),
        }

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        d["totals"] = self.totals()
        d["timings"]["limiting"] = self.timings.limiting
        return d
