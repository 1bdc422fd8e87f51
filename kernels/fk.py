"""Forward kinematics: local transforms to world positions and rotations.

``fk_numpy`` is the float64 reference; the batched Warp kernel (``fk``) evaluates many clips
with different skeletons and lengths in one launch over flat arrays (see ``kernels.batch``),
with the reference's own quaternion expressions (:mod:`mocap_archive.kernels.quat`), so a
float64 CPU run reproduces it bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from mocap_archive.kernels.batch import ClipBatch, DeviceClipBatch, warp_types
from mocap_archive.kernels import quat
from mocap_archive.rotations import quat_mul, quat_rotate

__all__ = ["fk_numpy", "fk_kernel", "fk", "fk_batch"]


def fk_numpy(
    parents: np.ndarray, lrot: np.ndarray, lpos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions ``(F, J, 3)`` and rotations ``(F, J, 4)`` from local ones.

    ``parents`` is topologically ordered (root -1); a root's local transform is its world one.
    """
    gpos = np.empty(lpos.shape, dtype=np.float64)
    grot = np.empty(lrot.shape, dtype=np.float64)
    for j, p in enumerate(parents):
        if p < 0:
            gpos[:, j] = lpos[:, j]
            grot[:, j] = lrot[:, j]
        else:
            gpos[:, j] = gpos[:, p] + quat_rotate(grot[:, p], lpos[:, j])
            grot[:, j] = quat_mul(grot[:, p], lrot[:, j])
    return gpos, grot


@wp.func
def fk_frame(
    parents: wp.array(dtype=wp.int32),
    joint_base: int,
    joint_count: int,
    sample_base: int,
    lrot: wp.array(dtype=Any),
    lpos: wp.array(dtype=Any),
    # outputs
    gpos: wp.array(dtype=Any),
    grot: wp.array(dtype=Any),
):
    """FK of one frame: its joints are sample rows ``sample_base + j`` for ``j < joint_count``."""
    for j in range(joint_count):
        i = sample_base + j
        p = parents[joint_base + j]
        if p < 0:
            grot[i] = lrot[i]
            gpos[i] = lpos[i]
        else:
            parent_rot = grot[sample_base + p]
            grot[i] = quat.quat_mul(parent_rot, lrot[i])
            gpos[i] = gpos[sample_base + p] + quat.quat_rotate(parent_rot, lpos[i])


@wp.kernel
def fk_kernel(
    frame_clip: wp.array(dtype=wp.int32),
    frame_start: wp.array(dtype=wp.int32),
    joint_start: wp.array(dtype=wp.int32),
    sample_start: wp.array(dtype=wp.int32),
    parents: wp.array(dtype=wp.int32),
    lrot: wp.array(dtype=Any),
    lpos: wp.array(dtype=Any),
    # outputs
    gpos: wp.array(dtype=Any),
    grot: wp.array(dtype=Any),
):
    """One thread per global frame of a :class:`~mocap_archive.kernels.batch.ClipBatch`."""
    t = wp.tid()
    c = frame_clip[t]
    joint_base = joint_start[c]
    joint_count = joint_start[c + 1] - joint_base
    sample_base = sample_start[c] + (t - frame_start[c]) * joint_count
    fk_frame(parents, joint_base, joint_count, sample_base, lrot, lpos, gpos, grot)


for _dtype in (np.float32, np.float64):
    _quat, _vec3 = warp_types(_dtype)
    wp.overload(
        fk_kernel,
        {
            "lrot": wp.array(dtype=_quat),
            "lpos": wp.array(dtype=_vec3),
            "gpos": wp.array(dtype=_vec3),
            "grot": wp.array(dtype=_quat),
        },
    )


def fk(
    batch: DeviceClipBatch, gpos: wp.array | None = None, grot: wp.array | None = None
) -> tuple[wp.array, wp.array]:
    """World positions and rotations of every sample of ``batch``, on the batch's device.

    Returns ``gpos`` (``vec3``) and ``grot`` (``quat``), ``(total_samples,)`` in the batch's float
    type; pass them to reuse buffers (their shape, dtype and device are checked).
    """
    n = batch.num_samples
    expected = {"gpos": (gpos, batch.lpos.dtype), "grot": (grot, batch.lrot.dtype)}
    for name, (arr, dtype) in expected.items():
        if arr is not None and (arr.shape != (n,) or arr.dtype != dtype or arr.device != batch.device):
            raise ValueError(
                f"{name}: expected shape {(n,)}, dtype {dtype.__name__}, device {batch.device}; "
                f"got shape {arr.shape}, dtype {arr.dtype.__name__}, device {arr.device}"
            )
    if gpos is None:
        gpos = wp.empty(n, dtype=batch.lpos.dtype, device=batch.device)
    if grot is None:
        grot = wp.empty(n, dtype=batch.lrot.dtype, device=batch.device)
    wp.launch(
        fk_kernel,
        dim=batch.num_frames,
        inputs=[
            batch.frame_clip,
            batch.frame_start,
            batch.joint_start,
            batch.sample_start,
            batch.parents,
            batch.lrot,
            batch.lpos,
        ],
        outputs=[gpos, grot],
        device=batch.device,
    )
    return gpos, grot


def fk_batch(
    batch: ClipBatch, device: wp.DeviceLike = "cpu", dtype: type | np.dtype = np.float32
) -> tuple[np.ndarray, np.ndarray]:
    """Convenience: run :func:`fk` on ``device`` in ``dtype``; flat numpy ``gpos (S, 3)``, ``grot (S, 4)``.

    Use ``batch.split`` to get per-clip ``(F, J, k)`` arrays.
    """
    gpos, grot = fk(batch.to_device(device, dtype))
    return gpos.numpy(), grot.numpy()
