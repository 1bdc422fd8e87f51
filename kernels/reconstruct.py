"""Decoder geometry as one Warp launch: integer streams of one clip to local transforms.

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

__all__ = ["reconstruct_kernel", "reconstruct"]


@wp.kernel
def reconstruct_kernel(
    q: wp.array2d(dtype=wp.int64),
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
    lrot: wp.array2d(dtype=wp.quatd),
    ltrans: wp.array2d(dtype=wp.vec3d),
    grot: wp.array2d(dtype=wp.quatd),
):
    """One thread per frame; ``grot`` is scratch for the decoded world rotations."""
    f = wp.tid()
    zero = wp.float64(0.0)
    identity = wp.quatd(zero, zero, zero, wp.float64(1.0))
    for j in range(parents.shape[0]):
        p = parents[j]
        parent_rot = identity
        if p >= 0:
            parent_rot = grot[f, p]
        mode = rot_mode[j]
        col = rot_col[j]
        local = identity
        if mode == FIXED:
            local = fixed_rot[j]
        elif mode == LOCAL:
            r = wp.vec3d(
                wp.float64(q[f, col]) * step[col],
                wp.float64(q[f, col + 1]) * step[col + 1],
                wp.float64(q[f, col + 2]) * step[col + 2],
            )
            local = _rotvec_to_quat(r)
        elif mode == DIRECTION:
            u = spherical_to_unit(
                wp.float64(q[f, col]) * step[col], wp.float64(q[f, col + 1]) * step[col + 1], pole_frame[j]
            )
            reference = direction_reference(parent_rot, rest_axis[j], u)
            world = direction_rotation(reference, u, wp.float64(q[f, col + 2]) * step[col + 2])
            local = wp.quat_inverse(parent_rot) * world
        lrot[f, j] = local
        grot[f, j] = parent_rot * local
        t = base_trans[j]
        for a in range(3):
            tc = trans_col[j, a]
            if tc >= 0:
                t[a] = wp.float64(q[f, tc]) * step[tc]
        ltrans[f, j] = t


def reconstruct(q: np.ndarray, step: np.ndarray, tables: JointTables, device: wp.DeviceLike = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Local rotations ``(F, J, 4)`` and translations ``(F, J, 3)`` from int64 ``q (F, S)``."""
    frames, joints = q.shape[0], len(tables.parents)
    if q.ndim != 2 or step.shape != (q.shape[1],):
        raise ValueError(f"q must be (F, S) and step (S,); got {q.shape} and {step.shape}")

    def arr(a, dtype):
        return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)

    lrot = wp.empty((frames, joints), dtype=wp.quatd, device=device)
    ltrans = wp.empty((frames, joints), dtype=wp.vec3d, device=device)
    grot = wp.empty((frames, joints), dtype=wp.quatd, device=device)
    if frames and joints:
        wp.launch(
            reconstruct_kernel,
            dim=frames,
            inputs=[
                arr(q.astype(np.int64, copy=False), wp.int64), arr(step.astype(np.float64, copy=False), wp.float64),
                arr(tables.parents.astype(np.int32), wp.int32), arr(tables.rot_mode.astype(np.int32), wp.int32),
                arr(tables.rot_col.astype(np.int32), wp.int32), arr(tables.trans_col.astype(np.int32), wp.int32),
                arr(tables.fixed_rot, wp.quatd), arr(tables.base_trans, wp.vec3d),
                arr(tables.pole_frame, wp.mat33d), arr(tables.rest_axis, wp.vec3d),
            ],
            outputs=[lrot, ltrans, grot],
            device=device,
        )
    return lrot.numpy().reshape(frames, joints, 4), ltrans.numpy().reshape(frames, joints, 3)
