"""The encoder: clips -> verified, entropy-coded bytes, as one pipeline of batched stages.

``Encoder.encode_batch(clips, device)`` splits the clips into groups that fit the device's
memory and runs each group through the stages of :mod:`mocap_archive.codec.stages` (analyse,
plan, search_gains, predict, code) on that Warp device, the data staying there from upload to
residuals; ``device=None`` runs the same stages on their numpy twins, the reference the tests
compare with. ``Encoder.encode(clip)`` is a batch of one on numpy.

A Warp CPU launch runs on one thread, but releases the GIL: on the CPU the groups are made
small enough that every core gets one, and run on a thread pool.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from mocap_archive.clip import Clip
from mocap_archive.codec.entropy import get_coder
from mocap_archive.codec.format import MAX_CLIP_VALUES
from mocap_archive.codec.settings import CodecSettings
from mocap_archive.codec.stages import (
    EncodedClip, EncodeError, analyse, code, estimates, load_kernels, plan, predict, refine, search_gains,
)
from mocap_archive.errors import MocapArchiveError
from mocap_archive.kernels.quantize import device_bytes

__all__ = ["Encoder", "EncodedClip", "EncodeError", "encode", "DEFAULT_MAX_FRAMES"]

#: frames per group (one pass of the stages) unless memory asks for fewer
DEFAULT_MAX_FRAMES = 2_000_000
_CPU_BYTES = 2 << 30  # memory budget of a group on the CPU and for numpy


class Encoder:
    """Reusable encoder holding settings and an entropy coder."""

    def __init__(self, settings: CodecSettings | None = None) -> None:
        self.settings = settings or CodecSettings()
        opts = {"level": self.settings.zstd_level} if self.settings.coder == "zstd" else {}
        self.coder = get_coder(self.settings.coder, **opts)

    def encode(self, clip: Clip) -> EncodedClip:
        """Encode one clip with the numpy reference path; raises :class:`EncodeError`."""
        result = self.encode_batch([clip])[0]
        if isinstance(result, MocapArchiveError):
            raise result
        return result

    def encode_batch(
        self,
        clips: Sequence[Clip],
        device: wp.DeviceLike | None = None,
        *,
        max_frames: int = DEFAULT_MAX_FRAMES,
        max_bytes: int | None = None,
        timings: dict[str, float] | None = None,
        threads: int | None = None,
    ) -> list[EncodedClip | MocapArchiveError]:
        """Encode many clips; a clip that fails yields its error in place of a result, so one
        bad clip never stops a batch.

        Args:
            device: a Warp device ("cpu", "cuda", "cuda:1") runs the stages' kernels there;
                None runs their numpy twins.
            max_frames: frames per group at most.
            max_bytes: memory of the groups in flight; default half the free memory of a
                CUDA device, else 2 GiB.
            timings: when given, seconds per stage are added to it (keys "analyse", "plan",
                "search", "rdoq", "predict", "code"; the device is synchronised after each stage, and
                CPU groups on several threads add up their threads' times).
            threads: groups in flight, each on a thread of its own. Warp CPU devices: default
                the cores this process may run on (a Ray CPU actor given one core passes 1).
                CUDA: default 1; more let one group's kernels run while another's host work
                does.
        """
        dev = None if device is None else wp.get_device(device)
        results: list[EncodedClip | MocapArchiveError | None] = [None] * len(clips)
        todo = []
        for i, clip in enumerate(clips):
            sk = clip.skeleton
            if clip.num_frames < 1:
                results[i] = EncodeError("no frames to encode")
            elif clip.num_frames * max(sk.num_channels, sk.num_joints) > MAX_CLIP_VALUES:
                results[i] = EncodeError(f"{clip.num_frames} frames of {sk.num_channels} channels: more values than "
                                         f"a clip may hold ({MAX_CLIP_VALUES:,}); split the take")
            else:
                todo.append(i)
        if threads is None:
            threads = 1 if dev is None or dev.is_cuda else len(os.sched_getaffinity(0))
        workers = 1 if dev is None else max(1, min(int(threads), len(todo)))
        frames = sum(clips[i].num_frames for i in todo)
        per_group = min(max(1, int(max_frames)), -(-frames // workers) if frames else 1)
        groups = _groups([clips[i] for i in todo], per_group, _budget(dev, max_bytes) // workers,
                         len(estimates(self.settings)))

        def run(group: list[int]) -> None:
            # values near the float64 limit overflow on their way to the clip's EncodeError (a
            # trial with a non-finite error fails): numpy's warnings about that are not news
            with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
                encoded = self._encode_group([clips[todo[k]] for k in group], dev, timings)
            for k, res in zip(group, encoded):
                results[todo[k]] = res

        if workers <= 1 or len(groups) <= 1:
            for group in groups:
                run(group)
        else:
            # compile or load once, before the threads launch
            load_kernels(dev, self.settings.coder, self.settings.rdoq != "off")
            with ThreadPoolExecutor(min(workers, len(groups))) as pool:
                list(pool.map(run, groups))
        return results  # type: ignore[return-value]

    def _encode_group(
        self, clips: list[Clip], device: wp.Device | None, timings: dict[str, float] | None = None
    ) -> list[EncodedClip | EncodeError]:
        s = self.settings
        clock = _StageClock(device, timings)
        a = clock("analyse", analyse, clips, device)
        candidates = []
        for rep in ("local", "two-angle") if s.representation == "auto" else (s.representation,):
            p = clock("plan", plan, a, s, rep)
            quantized = clock("search", search_gains, p, s)
            predicted = clock("predict", predict, quantized, s)
            candidates.append(predicted)
            for estimate in estimates(s):  # RDO quantisation: more candidates, the smallest kept
                candidates.append(clock("predict", predict, clock("rdoq", refine, predicted, s, estimate), s))
        return clock("code", code, candidates, self.coder, s.error_bound)


class _StageClock:
    """Runs a stage; with a ``timings`` dict, adds its seconds there (device synchronised)."""

    def __init__(self, device: wp.Device | None, timings: dict[str, float] | None) -> None:
        self.device, self.timings = device, timings

    def __call__(self, name: str, stage, *args):
        if self.timings is None:
            return stage(*args)
        t = time.perf_counter()
        out = stage(*args)
        if self.device is not None:
            wp.synchronize_device(self.device)
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t
        return out


def _budget(device: wp.Device | None, max_bytes: int | None) -> int:
    if max_bytes is not None:
        return int(max_bytes)
    if device is not None and device.is_cuda:
        free = getattr(device, "free_memory", None)
        return int(free) // 2 if free else 1 << 30
    return _CPU_BYTES


def _groups(clips: list[Clip], max_frames: int, max_bytes: int, refinements: int = 0) -> list[list[int]]:
    """Indices of consecutive clips packed until the frame or memory budget is reached (a clip
    above the budget alone gets a group of its own)."""
    groups: list[list[int]] = []
    frames = nbytes = 0
    for i, clip in enumerate(clips):
        sk = clip.skeleton
        f = clip.num_frames
        b = device_bytes(f, sk.num_joints, sk.num_channels, sk.num_channels + 2 * sk.num_joints, refinements)
        if not groups or frames + f > max_frames or nbytes + b > max_bytes:
            groups.append([])
            frames = nbytes = 0
        groups[-1].append(i)
        frames += f
        nbytes += b
    return groups


def encode(clip: Clip, settings: CodecSettings | None = None) -> EncodedClip:
    """One-shot shorthand for ``Encoder(settings).encode(clip)``."""
    return Encoder(settings).encode(clip)
