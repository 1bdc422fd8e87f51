"""Decoder geometry as one Warp launch: integer streams of a batch of clips to local transforms.

One thread per frame walks the joints in topological order, the way the numpy reference
``mocap_archive.codec.reconstruct.reconstruct`` does (LOCAL rotation vectors to quaternions,
DIRECTION joints from their direction and twist against the decoded parent, FIXED and NONE
joints from their tables, translations with the coded position channels in place). It is the
decoder's fast path on the CPU: the numpy walk costs milliseconds of interpreter overhead per
clip. Float64 throughout, so it agrees with the reference to round-off.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from mocap_archive.kernels.quantize import (
    DIRECTION,
    FIXED,
    LOCAL,
    JointTables,
    direction_reference,
    direction_rotation,
    spherical_to_unit,
)
from mocap_archive.kernels.quantize import rotvec_to_quat as _rotvec_to_quat

__all__ = ["reconstruct_kernel", "reconstruct_batch", "reconstruct"]


@wp.kernel
def reconstruct_kernel(
    frame_clip: wp.array(dtype=wp.int32),
    frame_start: wp.array(dtype=wp.int32),
    joint_start: wp.array(dtype=wp.int32),
    stream_start: wp.array(dtype=wp.int32),
    value_start: wp.array(dtype=wp.int32),
    sample_start: wp.array(dtype=wp.int32),
    q: wp.array(dtype=wp.int64),
    step: wp.array(dtype=wp.float64),
    parents: wp.array(dtype=wp.int32),
    rot_mode: wp.array(dtype=wp.int32),
    rot_col: wp.array(dtype=wp.int32),
    trans_col: wp.array2d(dtype=wp.int32),
    fixed_rot: wp.array(dtype=wp.quatd),
    base_trans: wp.array(dtype=wp.vec3d),
    pole_frame: wp.array(dtype=wp.mat33d),
    rest_axis: wp.array(dtype=wp.vec3d),
    # outputs
    lrot: wp.array(dtype=wp.quatd),
    ltrans: wp.array(dtype=wp.vec3d),
    grot: wp.array(dtype=wp.quatd),
):
    """One thread per global frame of a batch of clips; ``grot`` is scratch (decoded world
    rotations). Layout as ``kernels.quantize``: clip c's values are rows
    ``value_start[c] + f * S_c + s`` of ``q``, its samples ``sample_start[c] + f * J_c + j``."""
    t = wp.tid()
    c = frame_clip[t]
    f = t - frame_start[c]
    jb = joint_start[c]
    joints = joint_start[c + 1] - jb
    sb = stream_start[c]
    vb = value_start[c] + f * (stream_start[c + 1] - sb)
    ob = sample_start[c] + f * joints
    zero = wp.float64(0.0)
    identity = wp.quatd(zero, zero, zero, wp.float64(1.0))
    for j in range(joints):
        jj = jb + j
        p = parents[jj]
        parent_rot = identity
        if p >= 0:
            parent_rot = grot[ob + p]
        mode = rot_mode[jj]
        col = rot_col[jj]
        local = identity
        if mode == FIXED:
            local = fixed_rot[jj]
        elif mode == LOCAL:
            r = wp.vec3d(
                wp.float64(q[vb + col]) * step[sb + col],
                wp.float64(q[vb + col + 1]) * step[sb + col + 1],
                wp.float64(q[vb + col + 2]) * step[sb + col + 2],
            )
            local = _rotvec_to_quat(r)
        elif mode == DIRECTION:
            u = spherical_to_unit(
                wp.float64(q[vb + col]) * step[sb + col],
                wp.float64(q[vb + col + 1]) * step[sb + col + 1],
                pole_frame[jj],
            )
            reference = direction_reference(parent_rot, rest_axis[jj], u)
            world = direction_rotation(reference, u, wp.float64(q[vb + col + 2]) * step[sb + col + 2])
            local = wp.quat_inverse(parent_rot) * world
        lrot[ob + j] = local
        grot[ob + j] = parent_rot * local
        tr = base_trans[jj]
        for a in range(3):
            tc = trans_col[jj, a]
            if tc >= 0:
                tr[a] = wp.float64(q[vb + tc]) * step[sb + tc]
        ltrans[ob + j] = tr


def _starts(counts: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)


def reconstruct_batch(
    qs: list[np.ndarray], steps: list[np.ndarray], tables: list[JointTables], device: wp.DeviceLike = "cpu"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per clip, local rotations ``(F, J, 4)`` and translations ``(F, J, 3)`` from int64
    ``q (F, S)`` and per-stream steps ``(S,)``: every clip of the batch in one launch."""
    for q, st in zip(qs, steps):
        if q.ndim != 2 or st.shape != (q.shape[1],):
            raise ValueError(f"q must be (F, S) and step (S,); got {q.shape} and {st.shape}")
    frames = [q.shape[0] for q in qs]
    joints = [len(t.parents) for t in tables]
    streams = [q.shape[1] for q in qs]
    sample_start = _starts([f * j for f, j in zip(frames, joints)])
    total = int(sample_start[-1])

    def arr(parts, dtype, np_dtype, tail=()):
        """One flat Warp array of ``parts``: a lone part is not copied again, and on the CPU
        the array aliases the numpy buffer."""
        flat = [np.ascontiguousarray(x, np_dtype).reshape((-1,) + tail) for x in parts]
        joined = flat[0] if len(flat) == 1 else np.concatenate(flat) if flat else np.zeros((0,) + tail, np_dtype)
        return wp.array(joined, dtype=dtype, device=device, copy=False)

    lrot = wp.empty(total, dtype=wp.quatd, device=device)
    ltrans = wp.empty(total, dtype=wp.vec3d, device=device)
    grot = wp.empty(total, dtype=wp.quatd, device=device)
    if sum(frames) and total:
        wp.launch(
            reconstruct_kernel,
            dim=sum(frames),
            inputs=[
                wp.array(np.repeat(np.arange(len(qs), dtype=np.int32), frames), dtype=wp.int32, device=device, copy=False),
                *(wp.array(x, dtype=wp.int32, device=device, copy=False) for x in (
                    _starts(frames), _starts(joints), _starts(streams),
                    _starts([f * s for f, s in zip(frames, streams)]), sample_start,
                )),
                arr(qs, wp.int64, np.int64), arr(steps, wp.float64, np.float64),
                arr([t.parents for t in tables], wp.int32, np.int32),
                arr([t.rot_mode for t in tables], wp.int32, np.int32),
                arr([t.rot_col for t in tables], wp.int32, np.int32),
                arr([t.trans_col for t in tables], wp.int32, np.int32, (3,)),
                arr([t.fixed_rot for t in tables], wp.quatd, np.float64, (4,)),
                arr([t.base_trans for t in tables], wp.vec3d, np.float64, (3,)),
                arr([t.pole_frame for t in tables], wp.mat33d, np.float64, (3, 3)),
                arr([t.rest_axis for t in tables], wp.vec3d, np.float64, (3,)),
            ],
            outputs=[lrot, ltrans, grot],
            device=device,
        )
    rot, trans = lrot.numpy(), ltrans.numpy()
    return [
        (rot[a:b].reshape(f, j, 4), trans[a:b].reshape(f, j, 3))
        for a, b, f, j in zip(sample_start[:-1], sample_start[1:], frames, joints)
    ]


def reconstruct(q: np.ndarray, step: np.ndarray, tables: JointTables, device: wp.DeviceLike = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """:func:`reconstruct_batch` of one clip."""
    return reconstruct_batch([q], [step], [tables], device)[0]
