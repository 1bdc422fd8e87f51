"""Motion chains of a two-angle layout: the paper's trunk, arms and legs, found from the hierarchy.

A chain follows axis children (:attr:`Layout.axis_child`) through DIRECTION joints. It starts at a
DIRECTION joint that does not continue its parent's chain, continues while the next joint (the
axis child) is DIRECTION-coded and joined by a constant-length link (its translation is not
CODED), and ends at the end effector: the axis child of its last joint (an End Site or a leaf,
or a joint coded otherwise). Its geometry, in world space::

    p_ee - p_base = sum_k L_k u_k,   u_k = sin(t_k) cos(p_k) x_k + sin(t_k) sin(p_k) y_k + cos(t_k) z_k

with ``L_k`` the rest length of joint k's axis link and ``(x_k, y_k, z_k)`` its pole frame. Encoder
and decoder both derive the chains from the skeleton and the layout, so none travel in a clip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap_archive.codec.layout import Layout, RotMode, StreamKind, TransMode
from mocap_archive.kernels.geometry import pole_frame_axes
from mocap_archive.kernels.ik import ChainTable

__all__ = ["Chain", "ChainTable", "motion_chains", "chain_table"]


@dataclass(frozen=True)
class Chain:
    """One motion chain: DIRECTION joints from base to tip, and the end effector beyond the tip."""

    joints: tuple[int, ...]
    end_effector: int

    @property
    def base(self) -> int:
        return self.joints[0]


def _continues(layout: Layout, j: int) -> bool:
    """Whether DIRECTION joint ``j`` is the next link of its parent's chain."""
    p = layout.skeleton.parents[j]
    return (
        p >= 0
        and layout.rot_mode[p] == RotMode.DIRECTION
        and layout.axis_child[p] == j
        and layout.trans_mode[j] != TransMode.CODED
    )


def motion_chains(layout: Layout) -> list[Chain]:
    """The chains of ``layout``, ordered by base joint (topological).

    A DIRECTION joint whose axis link has a CODED translation (variable length) is in no chain.
    """
    out: list[Chain] = []
    for j in range(layout.skeleton.num_joints):
        if layout.rot_mode[j] != RotMode.DIRECTION or _continues(layout, j):
            continue
        joints = []
        k = j
        while True:
            child = int(layout.axis_child[k])
            if layout.trans_mode[child] == TransMode.CODED:
                break  # the link to the end effector must keep its length
            joints.append(k)
            if layout.rot_mode[child] != RotMode.DIRECTION:
                break
            k = child
        if joints:
            out.append(Chain(tuple(joints), int(layout.axis_child[joints[-1]])))
    return out


def chain_table(layout: Layout, chains: list[Chain], poles: np.ndarray, steps: np.ndarray) -> ChainTable:
    """Padded chain geometry for the IK kernels.

    Args:
        poles: float64 (J, 3) unit poles as the decoder has them (the encoder's plan keeps those).
        steps: float64 (G,) decoded step of every group.
    """
    sk = layout.skeleton
    c_count = len(chains)
    n_max = max((len(c.joints) for c in chains), default=0)
    theta_col = np.full((c_count, n_max), -1, np.int64)
    phi_col = np.full((c_count, n_max), -1, np.int64)
    length = np.zeros((c_count, n_max))
    axes = np.zeros((c_count, n_max, 3, 3))
    step = np.ones((c_count, n_max))
    col = layout.columns
    lengths = np.linalg.norm(sk.offsets, axis=1)
    for c, chain in enumerate(chains):
        for k, j in enumerate(chain.joints):
            theta_col[c, k] = col[(j, int(StreamKind.THETA), 0)]
            phi_col[c, k] = col[(j, int(StreamKind.PHI), 0)]
            length[c, k] = lengths[layout.axis_child[j]]
            axes[c, k] = np.stack(pole_frame_axes(poles[j]))
            step[c, k] = steps[layout.streams[theta_col[c, k]].group]
    counts = np.array([len(c.joints) for c in chains], np.int64)
    return ChainTable(theta_col, phi_col, length, axes, step, counts)
