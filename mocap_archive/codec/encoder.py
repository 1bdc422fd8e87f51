"""The encoder: clip -> verified, entropy-coded bytes.

Stages (one way): analyse the clip (modes, poles, true world points) -> allocate hierarchical
steps from eps -> search one gain on all steps, verifying the decoded error each time -> choose
a temporal predictor per stream (or IK per chain) -> entropy-code the residuals -> container.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mocap_archive.clip import Clip
from mocap_archive.codec.entropy import CODER_IDS, get_coder
from mocap_archive.codec.format import (
    PREDICTOR_IDS,
    REPRESENTATION_IDS,
    ByteWriter,
    Container,
    decode_step,
    encode_step,
    pack_container,
)
from mocap_archive.codec.layout import Layout, RotMode, StreamKind, TransMode
from mocap_archive.codec.reconstruct import reconstruct
from mocap_archive.codec.settings import CodecSettings
from mocap_archive.codec.steps import allocate_steps, bound_coefficients
from mocap_archive.codec.twoangle import (
    choose_pole,
    pole_frame_axes,
    spherical_to_unit,
    twist_angle,
    unit_to_spherical,
)
from mocap_archive.codec.chains import chain_table, decoded_poles, motion_chains
from mocap_archive.errors import MocapArchiveError
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.kernels.ik import ik_residuals_numpy
from mocap_archive.kernels.predict import choose_predictors_numpy, residuals_numpy
from mocap_archive.metrics import acl_raw_bytes, position_errors, shell_vertices
from mocap_archive.rotations import quat_conj, quat_mul, quat_rotate, rotvec_to_quat

__all__ = ["Encoder", "EncodedClip", "encode"]

_GAIN_MAX = 16.0
_GAIN_STEPS = 7
_MARGIN = 1.0 - 1e-9  # keeps float64 round-off of another device's decoder inside eps


@dataclass
class EncodedClip:
    """Coded bytes plus what the encoder measured on them."""

    data: bytes
    frames: int
    joints: int  # End Sites included
    max_error: float  # of the bounded metric (positions or shell vertices)
    max_position_error: float
    mean_position_error: float  # the paper's E
    gain: float
    header_bytes: int
    payload_bytes: int
    predictors: dict[str, int] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return len(self.data)

    @property
    def acl_raw_bytes(self) -> int:
        return acl_raw_bytes(self.joints, self.frames)


@dataclass
class _Analysis:
    """Everything the encoder derives from a clip once, before any quantization."""

    clip: Clip
    layout: Layout
    poles: np.ndarray  # (J, 3)
    fixed: np.ndarray
    continuous: np.ndarray  # (F, S) float values of LOCAL / TRANS / THETA / PHI streams
    world_rot: np.ndarray  # true (F, J, 4)
    truth: np.ndarray  # true bounded points (F, P, 3)
    true_pos: np.ndarray  # (F, J, 3)
    link_length: np.ndarray  # (J,)


class Encoder:
    """Reusable encoder holding settings and an entropy coder."""

    def __init__(self, settings: CodecSettings | None = None) -> None:
        self.settings = settings or CodecSettings()
        opts = {"level": self.settings.zstd_level} if self.settings.coder == "zstd" else {}
        self.coder = get_coder(self.settings.coder, **opts)

    def encode_batch(
        self, clips: "list[Clip]", device: str | None = None
    ) -> "list[EncodedClip | MocapArchiveError]":
        """Encode many clips; a clip that fails yields its error in place of a result, so one
        bad clip never stops a batch. ``device`` None runs the numpy reference path; a Warp
        device ("cpu", "cuda", "cuda:1") runs the batched kernels."""
        if device is not None:
            from mocap_archive.codec.batch import encode_batch_device  # imports Warp

            return encode_batch_device(self, list(clips), device)
        out: list[EncodedClip | MocapArchiveError] = []
        for clip in clips:
            try:
                out.append(self.encode(clip))
            except MocapArchiveError as exc:
                out.append(exc)
        return out

    def encode(self, clip: Clip) -> EncodedClip:
        if clip.num_frames < 1:
            raise MocapArchiveError(f"{clip.source or 'clip'}: no frames to encode")
        if self.settings.representation == "auto":
            tries = [
                Encoder(self.settings.with_(representation=rep)).encode(clip)
                for rep in ("local", "two-angle")
            ]
            return min(tries, key=lambda e: e.size)
        a = self._analyse(clip)
        eps = self.settings.error_bound
        base = allocate_steps(self._coefficients(a), eps)
        gain, steps, q, err = self._search_gain(a, base, eps)
        values = q * steps[a.layout.stream_groups()][None, :]
        lrot, ltrans = reconstruct(a.layout, values, a.fixed, a.poles)
        gpos, _ = fk_numpy(clip.skeleton.parents, lrot, ltrans)
        pos_err = position_errors(a.true_pos, gpos)
        pred_ids, residuals, chain_header = self._predict(a, steps, q)
        return self._pack(a, steps, pred_ids, q, residuals, gain, err, pos_err, chain_header)

    # ---- analysis ---------------------------------------------------------------------

    def _analyse(self, clip: Clip) -> _Analysis:
        sk = clip.skeleton
        layout = self._choose_layout(clip)
        lrot, ltrans = clip.local_rotations(), clip.local_translations()
        gpos, grot = fk_numpy(sk.parents, lrot, ltrans)
        poles = np.zeros((sk.num_joints, 3))
        cont = np.zeros((clip.num_frames, layout.num_streams))
        col = layout.columns
        rotvec = None
        for j in range(sk.num_joints):
            mode = layout.rot_mode[j]
            if mode == RotMode.LOCAL:
                if rotvec is None:
                    rotvec = _continuous_rotvec(lrot)
                for c in range(3):
                    cont[:, col[(j, StreamKind.ROTVEC, c)]] = rotvec[:, j, c]
            elif mode == RotMode.DIRECTION:
                u = quat_rotate(grot[:, j], np.broadcast_to(layout.rest_axis[j], (clip.num_frames, 3)))
                poles[j] = choose_pole(u)
                theta, phi = unit_to_spherical(u, *pole_frame_axes(poles[j]))
                cont[:, col[(j, StreamKind.THETA, 0)]] = theta
                cont[:, col[(j, StreamKind.PHI, 0)]] = phi
            if layout.trans_mode[j] == TransMode.CODED:
                for a in sk.position_axes(j):
                    cont[:, col[(j, StreamKind.TRANS, a)]] = ltrans[:, j, a]
        link = np.linalg.norm(ltrans, axis=2).max(axis=0) if clip.num_frames else np.zeros(sk.num_joints)
        if self.settings.metric == "shell":
            truth = shell_vertices(gpos, grot, self.settings.shell_distance)
        else:
            truth = gpos
        return _Analysis(
            clip, layout, poles, clip.motion[0, layout.fixed_columns()], cont, grot, truth, gpos, link
        )

    def _choose_layout(self, clip: Clip) -> Layout:
        sk = clip.skeleton
        rot = np.zeros(sk.num_joints, np.uint8)
        trans = np.zeros(sk.num_joints, np.uint8)
        layout0 = Layout(sk, rot, trans)  # only for axis children
        two_angle = self.settings.representation == "two-angle"
        for j in range(sk.num_joints):
            start = int(sk.channel_start[j])
            chans = sk.channels[j]
            rcols = [start + k for k, c in enumerate(chans) if c.endswith("rotation")]
            pcols = [start + k for k, c in enumerate(chans) if c.endswith("position")]
            if rcols:
                if np.ptp(clip.motion[:, rcols], axis=0).max() == 0:
                    rot[j] = RotMode.FIXED
                elif two_angle and layout0.axis_child[j] >= 0:
                    rot[j] = RotMode.DIRECTION
                else:
                    rot[j] = RotMode.LOCAL
            if pcols:
                trans[j] = TransMode.FIXED if np.ptp(clip.motion[:, pcols], axis=0).max() == 0 else TransMode.CODED
        return Layout(sk, rot, trans)

    def _coefficients(self, a: _Analysis) -> np.ndarray:
        shell = self.settings.shell_distance if self.settings.metric == "shell" else None
        return bound_coefficients(a.layout, a.link_length, shell)

    # ---- quantization and verification --------------------------------------------------

    def _quantize(self, a: _Analysis, steps: np.ndarray) -> np.ndarray:
        """Integer streams (F, S) for the given per-group steps.

        Closed loop down the tree: a LOCAL joint codes its rotation relative to the *decoded*
        parent world rotation (so its world error is its own quantization error only), a
        DIRECTION joint its twist against the decoded parent.
        """
        layout = a.layout
        s = steps[layout.stream_groups()][None, :]
        q = np.rint(a.continuous / s)
        values = q * s
        col = layout.columns

        def fill(joints: np.ndarray, parent_rot: np.ndarray, vals: np.ndarray) -> None:
            if layout.rot_mode[joints[0]] == RotMode.LOCAL:
                cols = np.array([[col[(int(j), StreamKind.ROTVEC, c)] for c in range(3)] for j in joints])
                rv = _closed_loop_rotvec(parent_rot, a.world_rot[:, joints], a.continuous[:, cols])
                q[:, cols] = np.rint(rv / s[0, cols])
                vals[:, cols] = q[:, cols] * s[0, cols]
                return
            x, y, z = pole_frame_axes(a.poles[joints])
            theta = vals[:, [col[(int(j), StreamKind.THETA, 0)] for j in joints]]
            phi = vals[:, [col[(int(j), StreamKind.PHI, 0)] for j in joints]]
            u = spherical_to_unit(theta, phi, x, y, z)
            tw = twist_angle(parent_rot, layout.rest_axis[joints], u, a.world_rot[:, joints])
            cols = [col[(int(j), StreamKind.TWIST, 0)] for j in joints]
            q[:, cols] = np.rint(tw / s[0, cols])
            vals[:, cols] = q[:, cols] * s[0, cols]

        self._last_lrot = reconstruct(layout, values, a.fixed, a.poles, fill)
        return q.astype(np.int64)

    def _error(self, a: _Analysis, steps: np.ndarray) -> tuple[np.ndarray, float]:
        q = self._quantize(a, steps)
        lrot, ltrans = self._last_lrot
        gpos, grot = fk_numpy(a.clip.skeleton.parents, lrot, ltrans)
        if self.settings.metric == "shell":
            pts = shell_vertices(gpos, grot, self.settings.shell_distance)
        else:
            pts = gpos
        return q, position_errors(a.truth, pts).max

    def _search_gain(self, a: _Analysis, base: np.ndarray, eps: float):
        limit = eps * _MARGIN

        def trial(g: float):
            steps = decode_step(encode_step(base * g))
            q, err = self._error(a, steps)
            return steps, q, err

        gain = 1.0
        steps, q, err = trial(gain)
        while err > limit:  # the bound is rigorous; this only guards against round-off
            gain *= 0.5
            if gain < 1e-6:
                raise MocapArchiveError(f"{a.clip.source}: cannot meet error bound {eps}")
            steps, q, err = trial(gain)
        if not self.settings.gain_search or a.layout.num_streams == 0:
            return gain, steps, q, err
        lo, hi = np.log2(gain), np.log2(gain * _GAIN_MAX)
        best = (gain, steps, q, err)
        for _ in range(_GAIN_STEPS):
            mid = 0.5 * (lo + hi)
            s_mid, q_mid, e_mid = trial(2.0**mid)
            if e_mid <= limit:
                lo, best = mid, (2.0**mid, s_mid, q_mid, e_mid)
            else:
                hi = mid
        return best

    # ---- prediction and packing --------------------------------------------------------

    def _predict(self, a: _Analysis, steps: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, bytes]:
        """Predictor ids (S,), residuals (F-1, S + 3 K) and the header bytes of the K chains
        predicted by IK (empty when none: a clip without IK is coded as before).

        "auto" picks the cheapest temporal predictor per stream; "ik" / "ik-velocity" put every
        chain's THETA/PHI streams on that predictor (IK is not tried under "auto": on the dev
        clips it never paid for its end-effector streams, see benchmarks/results/rd.md). The
        end-effector streams (linear predictor) follow the regular streams in the payload.
        """
        name = self.settings.predictor
        pred_ids, residuals = choose_predictors_numpy(q)
        if name == "auto":
            return pred_ids, residuals, b""
        if not name.startswith("ik"):
            pid = PREDICTOR_IDS[name]
            return np.full(q.shape[1], pid, np.uint8), residuals_numpy(q, pid), b""
        chains = motion_chains(a.layout) if len(q) >= 2 else []
        if not chains:
            return pred_ids, residuals, b""
        table = chain_table(a.layout, chains, decoded_poles(a.poles), steps)
        s_ee = self.settings.ik_ee_step * self.settings.error_bound
        base = [c.base for c in chains]
        tip = [c.end_effector for c in chains]
        ee = np.rint((a.true_pos[:, tip] - a.true_pos[:, base]) / s_ee).astype(np.int64)
        ee_res = residuals_numpy(ee.reshape(len(q), -1), PREDICTOR_IDS["linear"]).reshape(len(q) - 1, -1, 3)
        mode = PREDICTOR_IDS[name]
        cols = [table.columns(c) for c in range(len(chains))]
        ik_res = ik_residuals_numpy(q, table, ee, s_ee, np.full(len(chains), mode))
        ik_ids, ik_residuals = pred_ids.copy(), residuals.copy()
        for cc in cols:
            ik_residuals[:, cc] = ik_res[:, cc]
            ik_ids[cc] = mode
        ik_residuals = np.concatenate([ik_residuals, ee_res.reshape(len(q) - 1, -1)], axis=1)
        w = ByteWriter()
        w.array([s_ee], "<f8")
        w.ints(ee[0].ravel())
        return ik_ids, ik_residuals, w.getvalue()

    def _pack(self, a, steps, pred_ids, q, residuals, gain, err, pos_err, chain_header=b"") -> EncodedClip:
        layout = a.layout
        sk = a.clip.skeleton
        w = ByteWriter()
        w.text(a.clip.frame_time_text)
        w.array(layout.rot_mode | (layout.trans_mode << 4), "u1")
        w.array(a.fixed, "<f8")
        w.array(encode_step(steps), "<u2")
        w.array(pred_ids, "u1")
        w.ints(q[0] if len(q) else np.zeros(layout.num_streams, np.int64))
        direction = np.flatnonzero(layout.rot_mode == RotMode.DIRECTION)
        w.array(a.poles[direction], "<f4")
        header = w.getvalue() + chain_header  # IK chains: s_ee, first end-effector integers
        payload = self.coder.encode([residuals[:, i] for i in range(residuals.shape[1])])
        data = pack_container(
            Container(CODER_IDS[self.coder.name], REPRESENTATION_IDS[self.settings.representation], a.clip.num_frames, header, payload)
        )
        names = {v: k for k, v in PREDICTOR_IDS.items()}
        counts = {names[int(i)]: int(n) for i, n in zip(*np.unique(pred_ids, return_counts=True))}
        return EncodedClip(
            data=data,
            frames=a.clip.num_frames,
            joints=sk.num_joints,
            max_error=float(err),
            max_position_error=pos_err.max,
            mean_position_error=pos_err.mean,
            gain=float(gain),
            header_bytes=len(header),
            payload_bytes=len(payload),
            predictors=counts,
        )


def _continuous_rotvec(lrot: np.ndarray) -> np.ndarray:
    """Rotation vectors of hemisphere-continuous quaternions, angle in [0, 2 pi): no flips
    at 180 degrees, so a joint turning past half a turn stays smooth."""
    v = lrot[..., :3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, lrot[..., 3])
    scale = np.where(s < 1e-12, 2.0, angle / np.where(s < 1e-12, 1.0, s))
    return v * scale[..., None]


def _closed_loop_rotvec(parent_rot: np.ndarray, world_rot: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Rotation vectors of ``parent_rot^-1 * world_rot`` in the hemisphere of the true local
    rotation ``reference`` (its rotation vectors), so the stream stays as continuous as it."""
    target = quat_mul(quat_conj(parent_rot), world_rot)
    flip = np.sum(target * rotvec_to_quat(reference), axis=-1) < 0
    target[flip] *= -1.0
    return _continuous_rotvec(target)


def encode(clip: Clip, settings: CodecSettings | None = None) -> EncodedClip:
    """One-shot shorthand for ``Encoder(settings).encode(clip)``."""
    return Encoder(settings).encode(clip)
