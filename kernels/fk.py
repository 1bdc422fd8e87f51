"""Forward kinematics: local transforms to world positions and rotations.

``fk_numpy`` is the float64 reference; the batched Warp kernel (``fk``) evaluates many clips
with different skeletons and lengths in one launch over flat arrays (see ``kernels.batch``).
"""

from __future__ import annotations

import numpy as np

from mocap_archive.rotations import quat_mul, quat_rotate

__all__ = ["fk_numpy"]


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
