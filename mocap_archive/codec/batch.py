"""Batched encoding on a Warp device: the encoder's gain search and predictor choice for many
clips at once, one kernel launch per stage.

Per clip the host does what is cheap and irregular (``Encoder._analyse``: modes, poles, true
world transforms; the step allocation; ``Encoder._pack``: header and entropy coding). The device
does the trials: every trial of the gain search (``Encoder._search_gain``) is one launch of
:func:`mocap_archive.kernels.quantize.quantize` over all frames of a launch group, with per-clip
``lo``/``hi``/gain kept in numpy; then one launch of
:func:`mocap_archive.kernels.predict.choose_predictors` over all streams. Results are the
numpy path's up to rounding ties and the twist-branch note of ``kernels.quantize``; the bytes
decode with the ordinary numpy :class:`~mocap_archive.codec.Decoder`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from mocap_archive.clip import Clip
from mocap_archive.codec.encoder import _GAIN_MAX, _GAIN_STEPS, _MARGIN, EncodedClip, Encoder, _Analysis
from mocap_archive.codec.format import PREDICTOR_IDS, decode_step, encode_step
from mocap_archive.codec.layout import RotMode, StreamKind
from mocap_archive.codec.reconstruct import joint_tables
from mocap_archive.codec.steps import allocate_steps
from mocap_archive.codec.twoangle import twist_angle
from mocap_archive.errors import MocapArchiveError
from mocap_archive.kernels import quantize as kq
from mocap_archive.kernels.predict import StreamLayout, choose_predictors
from mocap_archive.metrics import PositionErrors
from mocap_archive.rotations import quat_identity, quat_rotate

__all__ = ["encode_batch_device", "quantize_clip", "DEFAULT_MAX_FRAMES"]

#: frames per launch group unless memory asks for fewer
DEFAULT_MAX_FRAMES = 2_000_000
_CPU_BYTES = 2 << 30  # device memory budget of a launch group on the CPU

assert (kq.NONE, kq.FIXED, kq.LOCAL, kq.DIRECTION) == (
    RotMode.NONE, RotMode.FIXED, RotMode.LOCAL, RotMode.DIRECTION
), "kernels.quantize rotation modes must equal codec.layout.RotMode"


def quantize_clip(a: _Analysis) -> kq.QuantizeClip:
    """The :class:`~mocap_archive.kernels.quantize.QuantizeClip` of an encoder analysis.

    TWIST columns of ``cont`` get the unwrapped true twist (against the true parent rotation
    and direction), the reference the kernel picks each decoded twist's turn from.
    """
    layout, sk = a.layout, a.clip.skeleton
    frames = a.clip.num_frames
    col = layout.columns
    tables = joint_tables(layout, a.fixed, a.poles)
    cont = a.continuous.copy()
    direction = np.flatnonzero(layout.rot_mode == RotMode.DIRECTION)
    if len(direction):  # all DIRECTION joints at once: (F, K) twists, unwrapped over time
        parents = sk.parents[direction]
        world = np.concatenate([a.world_rot, quat_identity((frames, 1))], axis=1)  # -1 -> identity
        rest = layout.rest_axis[direction]
        true_rot = a.world_rot[:, direction]
        u = quat_rotate(true_rot, np.broadcast_to(rest, true_rot.shape[:-1] + (3,)))
        twist = twist_angle(world[:, parents], rest, u, true_rot)
        cont[:, [col[(int(j), StreamKind.TWIST, 0)] for j in direction]] = twist
    shared = {f.name: getattr(tables, f.name) for f in fields(tables)}
    return kq.QuantizeClip(**shared, cont=cont, true_pos=a.true_pos, true_rot=a.world_rot)


@dataclass
class _Job:
    """One clip through the device pipeline."""

    index: int
    analysis: _Analysis
    kclip: kq.QuantizeClip
    base: np.ndarray  # per-group steps at gain 1
    groups: np.ndarray  # step group of every stream


def _budget(device: wp.Device, max_bytes: int | None) -> int:
    if max_bytes is not None:
        return int(max_bytes)
    if device.is_cuda:
        free = getattr(device, "free_memory", None)
        if free:
            return int(free) // 2
        return 1 << 30
    return _CPU_BYTES


def _launch_groups(jobs: list[_Job], max_frames: int, max_bytes: int) -> list[list[_Job]]:
    """Consecutive jobs packed until the frame or byte budget is reached (a clip above the
    budget alone gets a group of its own)."""
    groups: list[list[_Job]] = []
    cur: list[_Job] = []
    frames = nbytes = 0
    for job in jobs:
        f, b = job.kclip.num_frames, job.kclip.device_bytes()
        if cur and (frames + f > max_frames or nbytes + b > max_bytes):
            groups.append(cur)
            cur, frames, nbytes = [], 0, 0
        cur.append(job)
        frames += f
        nbytes += b
    if cur:
        groups.append(cur)
    return groups


def encode_batch_device(
    encoder: Encoder,
    clips: Sequence[Clip],
    device: str,
    *,
    max_frames: int = DEFAULT_MAX_FRAMES,
    max_bytes: int | None = None,
) -> list[EncodedClip | MocapArchiveError]:
    """Encode ``clips`` with ``encoder``'s settings, running the trials on Warp ``device``.

    Returns one entry per clip, in order: its :class:`EncodedClip`, or the
    :class:`MocapArchiveError` that stopped it (other clips go on).

    Args:
        max_frames: frames per launch group.
        max_bytes: device bytes per launch group; default half the free memory of a CUDA
            device (2 GiB on the CPU).
    """
    settings = encoder.settings
    if settings.representation == "auto":
        tries = [
            encode_batch_device(Encoder(settings.with_(representation=rep)), clips, device,
                                max_frames=max_frames, max_bytes=max_bytes)
            for rep in ("local", "two-angle")
        ]
        out: list[EncodedClip | MocapArchiveError] = []
        for local, two in zip(*tries):
            if isinstance(local, MocapArchiveError):
                out.append(local)
            elif isinstance(two, MocapArchiveError):
                out.append(two)
            else:
                out.append(min((local, two), key=lambda e: e.size))
        return out

    dev = wp.get_device(device)
    max_frames = max(1, int(max_frames))
    results: list[EncodedClip | MocapArchiveError | None] = [None] * len(clips)
    for chunk in _frame_chunks(clips, max_frames):
        jobs: list[_Job] = []
        for i, job in zip(chunk, _host_map(lambda i: _prepare(encoder, i, clips[i]), chunk)):
            if isinstance(job, MocapArchiveError):
                results[i] = job
            else:
                jobs.append(job)
        for group in _launch_groups(jobs, max_frames, _budget(dev, max_bytes)):
            for job, res in zip(group, _encode_group(encoder, group, dev)):
                results[job.index] = res
    return results  # type: ignore[return-value]


def _frame_chunks(clips: Sequence[Clip], max_frames: int) -> list[list[int]]:
    """Indices of consecutive clips, up to ``max_frames`` frames a chunk: clips are analysed
    one chunk at a time, so host memory holds at most one launch group's analyses (about 18 KB
    a frame for a 57-joint clip), however many clips the batch has."""
    chunks: list[list[int]] = []
    frames = 0
    for i, clip in enumerate(clips):
        if not chunks or frames + clip.num_frames > max_frames:
            chunks.append([])
            frames = 0
        chunks[-1].append(i)
        frames += clip.num_frames
    return chunks


def _host_map(fn, items: list) -> list:
    """Per-clip host stages on a thread pool: zstd and the larger numpy operations release the
    GIL, so a many-core GPU host is not left waiting on one core."""
    workers = min(32, os.cpu_count() or 1, len(items))
    if workers <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))


def _prepare(encoder: Encoder, index: int, clip: Clip) -> "_Job | MocapArchiveError":
    try:
        if clip.num_frames < 1:
            raise MocapArchiveError(f"{clip.source or 'clip'}: no frames to encode")
        a = encoder._analyse(clip)
        base = allocate_steps(encoder._coefficients(a), encoder.settings.error_bound)
        return _Job(index, a, quantize_clip(a), base, a.layout.stream_groups())
    except MocapArchiveError as exc:
        return exc


def _encode_group(encoder: Encoder, jobs: list[_Job], device: wp.Device) -> list[EncodedClip | MocapArchiveError]:
    settings = encoder.settings
    eps = settings.error_bound
    limit = eps * _MARGIN
    shell = settings.shell_distance if settings.metric == "shell" else 0.0
    host = kq.QuantizeBatch.from_clips([j.kclip for j in jobs])
    batch = host.to_device(device)
    out = kq.QuantizeOutputs.empty(batch)
    n = len(jobs)

    def trial(gains: np.ndarray, active: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Steps per clip (as ``_search_gain`` rounds them) and the clips' errors (0 if inactive)."""
        steps = [decode_step(encode_step(job.base * g)) for job, g in zip(jobs, gains)]
        stream_steps = np.concatenate([s[job.groups] for s, job in zip(steps, jobs)] or [np.zeros(0)])
        kq.quantize(
            batch,
            wp.array(stream_steps, dtype=wp.float64, device=device),
            wp.array(active.astype(np.int32), dtype=wp.int32, device=device),
            shell,
            out,
        )
        return steps, out.clip_err.numpy()

    # gain 1 must pass, else halve (a round-off guard, as in _search_gain)
    gain = np.ones(n)
    failed = np.zeros(n, bool)
    steps, err = trial(gain, np.ones(n, bool))
    best_steps = list(steps)
    pending = err > limit
    while pending.any():
        gain[pending] *= 0.5
        failed |= pending & (gain < 1e-6)
        pending &= ~failed
        if not pending.any():
            break
        steps, err_p = trial(gain, pending)
        for c in np.flatnonzero(pending):
            best_steps[c] = steps[c]
        err = np.where(pending, err_p, err)
        pending &= err > limit

    # bisection in log2 between gain and 16 gain
    search = ~failed & np.array([settings.gain_search and j.kclip.num_streams > 0 for j in jobs])
    best_gain = gain.copy()
    lo = np.log2(gain)
    hi = np.log2(gain * _GAIN_MAX)
    if search.any():
        for _ in range(_GAIN_STEPS):
            mid = 0.5 * (lo + hi)
            g = np.array([2.0**m for m in mid])
            steps, err_m = trial(g, search)
            ok = search & (err_m <= limit)
            for c in np.flatnonzero(ok):
                best_steps[c] = steps[c]
            best_gain = np.where(ok, g, best_gain)
            lo = np.where(ok, mid, lo)
            hi = np.where(search & ~ok, mid, hi)

    # the chosen q of every clip: rerun the best steps (deterministic, so the same q and error)
    stream_steps = np.concatenate([s[job.groups] for s, job in zip(best_steps, jobs)] or [np.zeros(0)])
    kq.quantize(
        batch,
        wp.array(stream_steps, dtype=wp.float64, device=device),
        wp.array((~failed).astype(np.int32), dtype=wp.int32, device=device),
        shell,
        out,
    )
    clip_err = out.clip_err.numpy()

    # predictors: one thread per stream over the frame-major q blocks
    frames = np.diff(host.frame_start).astype(np.int64)
    streams = np.diff(host.stream_start).astype(np.int64)
    starts = np.concatenate([host.value_start[c] + np.arange(streams[c]) for c in range(n)] or [np.zeros(0, np.int64)])
    layout = StreamLayout(starts, np.repeat(frames, streams), np.repeat(np.maximum(streams, 1), streams), device=device)
    name = settings.predictor
    forced = None if (name == "auto" or name.startswith("ik")) else PREDICTOR_IDS[name]
    residuals, ids, _ = choose_predictors(out.q, layout, forced)
    q_all = host.split_values(out.q.numpy())
    r_all = host.split_values(residuals.numpy())
    ids = ids.numpy().astype(np.uint8)
    pos_max, pos_sum = out.frame_pos_max.numpy(), out.frame_pos_sum.numpy()

    def finish(c: int) -> EncodedClip | MocapArchiveError:
        a = jobs[c].analysis
        if failed[c]:
            return MocapArchiveError(f"{a.clip.source}: cannot meet error bound {eps}")
        f0, f1 = host.frame_start[c], host.frame_start[c + 1]
        joints = jobs[c].kclip.num_joints
        pos_err = PositionErrors(
            per_joint_mean=np.zeros(0),  # not measured per joint on the device
            mean=float(pos_sum[f0:f1].sum() / max((f1 - f0) * joints, 1)),
            max=float(pos_max[f0:f1].max(initial=0.0)),
            per_joint_max=np.zeros(0),
        )
        s0, s1 = host.stream_start[c], host.stream_start[c + 1]
        clip_ids, clip_res, chain_header = ids[s0:s1], r_all[c][1:], b""
        if name.startswith("ik"):  # IK chains: the encoder's own (numpy) predictor, per clip
            clip_ids, clip_res, chain_header = encoder._predict(a, best_steps[c], q_all[c])
        try:
            return encoder._pack(
                a, best_steps[c], clip_ids, q_all[c], clip_res, best_gain[c], clip_err[c], pos_err, chain_header
            )
        except MocapArchiveError as exc:
            return exc

    return _host_map(finish, list(range(n)))
