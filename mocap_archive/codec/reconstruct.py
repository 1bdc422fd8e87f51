"""Decoded stream values to local rotations and translations: the numpy reference of the
decoder's geometry (``kernels.reconstruct`` is its Warp twin, and ``kernels.quantize`` runs the
same walk inside the encoder's verification).

The walk goes level by level (all joints of one depth at once, their parents being done), so
its numpy cost grows with the skeleton's depth, not its joint count.
"""

from __future__ import annotations

import numpy as np

from mocap_archive.codec.layout import Layout, RotMode, StreamKind
from mocap_archive.kernels.geometry import direction_rotation_numpy, pole_frame_axes, spherical_to_unit_numpy
from mocap_archive.kernels.quantize import JointTables
from mocap_archive.rotations import euler_to_quat, quat_conj, quat_identity, quat_mul, rotvec_to_quat

__all__ = ["reconstruct", "joint_tables"]


def reconstruct(
    layout: Layout,
    values: np.ndarray,
    fixed: np.ndarray,
    poles: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations ``(F, J, 4)`` and translations ``(F, J, 3)`` from decoded values.

    Args:
        layout: the clip's modes and streams.
        values: float64 ``(F, S)``, stream values on their grids (integers times steps).
        fixed: exact channel values of FIXED joints, in ``layout.fixed_columns()`` order.
        poles: float64 ``(J, 3)`` unit pole vectors of DIRECTION joints (other rows unused).
    """
    sk = layout.skeleton
    frames = values.shape[0]
    lrot = quat_identity((frames, sk.num_joints))
    fixed = np.asarray(fixed, dtype=np.float64)
    col = layout.columns
    mode = layout.rot_mode
    lrot[:] = _fixed_rotations(layout, fixed)[None, :]  # identity except FIXED joints
    if not np.any(mode == RotMode.DIRECTION):  # the decoder's common case: every rotation is local already
        local = np.flatnonzero(mode == RotMode.LOCAL)
        lrot[:, local] = rotvec_to_quat(values[:, _rotvec_columns(layout, local)])
        return lrot, _translations(layout, values, fixed)
    # world rotations, one extra slot holding the identity for roots' parents
    grot = quat_identity((frames, sk.num_joints + 1))
    parents = np.where(sk.parents < 0, sk.num_joints, sk.parents)
    for level in range(int(sk.depth.max()) + 1):
        at = sk.depth == level
        local = np.flatnonzero(at & (mode == RotMode.LOCAL))
        if len(local):
            lrot[:, local] = rotvec_to_quat(values[:, _rotvec_columns(layout, local)])
        direction = np.flatnonzero(at & (mode == RotMode.DIRECTION))
        if len(direction):
            parent_rot = grot[:, parents[direction]]
            x, y, z = pole_frame_axes(poles[direction])
            theta = values[:, [col[(j, StreamKind.THETA, 0)] for j in direction]]
            phi = values[:, [col[(j, StreamKind.PHI, 0)] for j in direction]]
            twist = values[:, [col[(j, StreamKind.TWIST, 0)] for j in direction]]
            u = spherical_to_unit_numpy(theta, phi, x, y, z)
            world = direction_rotation_numpy(parent_rot, layout.rest_axis[direction], u, twist)
            lrot[:, direction] = quat_mul(quat_conj(parent_rot), world)
        joints = np.flatnonzero(at)
        grot[:, joints] = quat_mul(grot[:, parents[joints]], lrot[:, joints])
    return lrot, _translations(layout, values, fixed)


def _fixed_rotations(layout: Layout, fixed: np.ndarray) -> np.ndarray:
    """(J, 4) local rotations of FIXED joints from their exact channel values (identity for
    the others), one Euler conversion per rotation order rather than per joint."""
    out = quat_identity((layout.skeleton.num_joints,))
    for order, joints, positions in layout.fixed_rotation_slots:
        out[joints] = euler_to_quat(fixed[positions], order)
    return out


def _rotvec_columns(layout: Layout, joints: np.ndarray) -> np.ndarray:
    """(K, 3) stream columns of the rotation vectors of LOCAL ``joints`` (x, y, z in a row)."""
    return layout.rot_columns[joints].astype(np.int64)[:, None] + np.arange(3)


def _base_translations(layout: Layout, fixed: np.ndarray) -> np.ndarray:
    """(J, 3) offsets with the FIXED position channels in place."""
    out = np.array(layout.skeleton.offsets, dtype=np.float64)
    joints, axes, positions = layout.fixed_translation_slots
    out[joints, axes] = fixed[positions]
    return out


def _translations(layout: Layout, values: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Offsets, with FIXED and CODED position channels in place."""
    ltrans = np.broadcast_to(_base_translations(layout, fixed), (values.shape[0], layout.skeleton.num_joints, 3)).copy()
    joints, axes = np.nonzero(layout.trans_columns >= 0)
    ltrans[:, joints, axes] = values[:, layout.trans_columns[joints, axes]]
    return ltrans


def joint_tables(layout: Layout, fixed: np.ndarray, poles: np.ndarray) -> JointTables:
    """The per-joint tables the Warp kernels walk (``kernels.reconstruct``, ``kernels.quantize``)."""
    fixed = np.asarray(fixed, dtype=np.float64)
    direction = np.flatnonzero(layout.rot_mode == RotMode.DIRECTION)
    pole_frame = np.broadcast_to(np.eye(3), (layout.skeleton.num_joints, 3, 3)).copy()
    if len(direction):
        pole_frame[direction] = np.stack(pole_frame_axes(poles[direction]), axis=1)
    return JointTables(
        parents=np.asarray(layout.skeleton.parents, np.int32),
        rot_mode=layout.rot_mode.astype(np.int32),
        rot_col=layout.rot_columns,
        trans_col=layout.trans_columns,
        fixed_rot=_fixed_rotations(layout, fixed),
        base_trans=_base_translations(layout, fixed),
        pole_frame=pole_frame,
        rest_axis=layout.rest_axis,
    )
