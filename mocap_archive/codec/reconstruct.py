"""Decoded stream values to local rotations and translations (the decoder's geometry).

The encoder runs the same walk inside its verification loop, passing a ``fill`` hook that
quantizes each coded joint against the decoded parent just before it is used (a LOCAL joint's
rotation relative to the decoded parent world rotation, a DIRECTION joint's twist), so world
rotation errors do not accumulate down the tree, and what the encoder measures is exactly what
a decoder will produce.

The walk goes level by level (all joints of one depth at once, their parents being done), so
its numpy cost grows with the skeleton's depth, not its joint count.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from mocap_archive.codec.layout import Layout, RotMode, StreamKind, TransMode
from mocap_archive.codec.twoangle import direction_rotation, pole_frame_axes, spherical_to_unit
from mocap_archive.kernels.quantize import JointTables
from mocap_archive.rotations import euler_to_quat, quat_conj, quat_identity, quat_mul, rotvec_to_quat

__all__ = ["reconstruct", "joint_tables", "Fill"]

#: encoder hook: (joints (K,) of one mode and level, their decoded parent world rotations
#: (F, K, 4), values (F, S)) -> None; fills those joints' streams in ``values`` in place
Fill = Callable[[np.ndarray, np.ndarray, np.ndarray], None]


def reconstruct(
    layout: Layout,
    values: np.ndarray,
    fixed: np.ndarray,
    poles: np.ndarray,
    fill: Fill | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations ``(F, J, 4)`` and translations ``(F, J, 3)`` from decoded values.

    Args:
        layout: the clip's modes and streams.
        values: float64 ``(F, S)``, stream values on their grids (integers times steps).
        fixed: exact channel values of FIXED joints, in ``layout.fixed_columns()`` order.
        poles: float64 ``(J, 3)`` unit pole vectors of DIRECTION joints (other rows unused).
        fill: encoder-only hook, see :data:`Fill`.
    """
    sk = layout.skeleton
    frames = values.shape[0]
    lrot = quat_identity((frames, sk.num_joints))
    fixed_of = dict(zip(layout.fixed_columns().tolist(), np.asarray(fixed, dtype=np.float64)))
    col = layout.columns
    mode = layout.rot_mode
    lrot[:] = _fixed_rotations(layout, fixed_of)[None, :]  # identity except FIXED joints
    needs_world = fill is not None or np.any(mode == RotMode.DIRECTION)
    if not needs_world:  # the decoder's common case: every rotation is local already
        local = np.flatnonzero(mode == RotMode.LOCAL)
        lrot[:, local] = rotvec_to_quat(values[:, _rotvec_columns(col, local)])
        return lrot, _translations(layout, values, fixed_of)
    # world rotations, one extra slot holding the identity for roots' parents
    grot = quat_identity((frames, sk.num_joints + 1))
    parents = np.where(sk.parents < 0, sk.num_joints, sk.parents)
    for level in range(int(sk.depth.max()) + 1):
        at = sk.depth == level
        local = np.flatnonzero(at & (mode == RotMode.LOCAL))
        if len(local):
            if fill is not None:
                fill(local, grot[:, parents[local]], values)
            lrot[:, local] = rotvec_to_quat(values[:, _rotvec_columns(col, local)])
        direction = np.flatnonzero(at & (mode == RotMode.DIRECTION))
        if len(direction):
            parent_rot = grot[:, parents[direction]]
            if fill is not None:
                fill(direction, parent_rot, values)
            x, y, z = pole_frame_axes(poles[direction])
            theta = values[:, [col[(j, StreamKind.THETA, 0)] for j in direction]]
            phi = values[:, [col[(j, StreamKind.PHI, 0)] for j in direction]]
            twist = values[:, [col[(j, StreamKind.TWIST, 0)] for j in direction]]
            world = direction_rotation(parent_rot, layout.rest_axis[direction], spherical_to_unit(theta, phi, x, y, z), twist)
            lrot[:, direction] = quat_mul(quat_conj(parent_rot), world)
        joints = np.flatnonzero(at)
        grot[:, joints] = quat_mul(grot[:, parents[joints]], lrot[:, joints])
    return lrot, _translations(layout, values, fixed_of)


def _fixed_rotations(layout: Layout, fixed_of: dict[int, float]) -> np.ndarray:
    """(J, 4) local rotations of FIXED joints from their exact channel values (identity for
    the others), one Euler conversion per rotation order rather than per joint."""
    sk = layout.skeleton
    out = quat_identity((sk.num_joints,))
    by_order: dict[str, list[int]] = {}
    for j in np.flatnonzero(layout.rot_mode == RotMode.FIXED).tolist():
        by_order.setdefault(sk.rotation_order(j), []).append(j)
    for order, joints in by_order.items():
        angles = [
            [fixed_of[int(sk.channel_start[j]) + k] for k, c in enumerate(sk.channels[j]) if c.endswith("rotation")]
            for j in joints
        ]
        out[joints] = euler_to_quat(np.array(angles), order)
    return out


def _rotvec_columns(col: dict, joints: np.ndarray) -> np.ndarray:
    """(K, 3) stream columns of the rotation vectors of LOCAL ``joints``."""
    return np.array([[col[(int(j), StreamKind.ROTVEC, c)] for c in range(3)] for j in joints], dtype=np.int64).reshape(-1, 3)


def _translations(layout: Layout, values: np.ndarray, fixed_of: dict[int, float]) -> np.ndarray:
    """Offsets, with FIXED and CODED position channels in place."""
    sk = layout.skeleton
    ltrans = np.broadcast_to(sk.offsets, (values.shape[0], sk.num_joints, 3)).copy()
    for j in np.flatnonzero(layout.trans_mode != TransMode.NONE):
        start = int(sk.channel_start[j])
        pos_cols = [start + k for k, c in enumerate(sk.channels[j]) if c.endswith("position")]
        for a, cidx in zip(sk.position_axes(j), pos_cols):
            if layout.trans_mode[j] == TransMode.FIXED:
                ltrans[:, j, a] = fixed_of[cidx]
            else:
                ltrans[:, j, a] = values[:, layout.columns[(int(j), StreamKind.TRANS, a)]]
    return ltrans


def joint_tables(layout: Layout, fixed: np.ndarray, poles: np.ndarray) -> JointTables:
    """The per-joint tables the Warp kernels walk (``kernels.reconstruct``, ``kernels.quantize``)."""
    sk = layout.skeleton
    joints = sk.num_joints
    col = layout.columns
    fixed_of = dict(zip(layout.fixed_columns().tolist(), np.asarray(fixed, dtype=np.float64)))
    rot_col = np.full(joints, -1, np.int32)
    trans_col = np.full((joints, 3), -1, np.int32)
    fixed_rot = quat_identity((joints,))
    base_trans = np.array(sk.offsets, dtype=np.float64)
    pole_frame = np.broadcast_to(np.eye(3), (joints, 3, 3)).copy()
    fixed_rot[:] = _fixed_rotations(layout, fixed_of)
    for j, mode in enumerate(layout.rot_mode.tolist()):
        start = int(sk.channel_start[j])
        if mode == RotMode.LOCAL:
            rot_col[j] = col[(j, StreamKind.ROTVEC, 0)]
        elif mode == RotMode.DIRECTION:
            rot_col[j] = col[(j, StreamKind.THETA, 0)]
            pole_frame[j] = np.stack(pole_frame_axes(poles[j]))
        if layout.trans_mode[j] != TransMode.NONE:
            pos_cols = [start + k for k, c in enumerate(sk.channels[j]) if c.endswith("position")]
            for axis, cidx in zip(sk.position_axes(j), pos_cols):
                if layout.trans_mode[j] == TransMode.FIXED:
                    base_trans[j, axis] = fixed_of[cidx]
                else:
                    trans_col[j, axis] = col[(j, StreamKind.TRANS, axis)]
    return JointTables(
        parents=np.asarray(sk.parents, np.int32),
        rot_mode=layout.rot_mode.astype(np.int32),
        rot_col=rot_col,
        trans_col=trans_col,
        fixed_rot=fixed_rot,
        base_trans=base_trans,
        pole_frame=pole_frame,
        rest_axis=layout.rest_axis,
    )
