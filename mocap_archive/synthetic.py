"""Seeded synthetic humanoid clips for the built-in demo and tests (no data files needed).

Coordinates are BVH-typical: Y up, the character faces +Z with its left side towards +X,
lengths in centimetres. Motion is a periodic gait: every joint angle is a bias plus two
harmonics of the stride phase (right side half a cycle behind the left, mirrored), the root
moves forward with a slight yaw drift and bobs twice per stride, and seeded per-frame jitter
stands in for capture noise. The same seed always gives the same clip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mocap_archive.clip import Clip
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.rotations import euler_to_quat, quat_identity
from mocap_archive.skeleton import POSITION_CHANNELS, Skeleton

__all__ = ["Style", "STYLES", "humanoid_skeleton", "synthetic_humanoid", "synthetic_library"]


@dataclass(frozen=True)
class Style:
    """A gait preset.

    Attributes:
        cycle_hz: strides (left + right step) per second.
        speed: forward speed, cm/s.
        amplitude: scale of the swinging harmonics.
        lean: forward trunk lean, degrees.
        elbow: mean elbow flexion, degrees.
        bob: vertical root oscillation amplitude, a fraction of the rest hip height.
    """

    cycle_hz: float
    speed: float
    amplitude: float
    lean: float
    elbow: float
    bob: float


STYLES: dict[str, Style] = {
    "walk": Style(cycle_hz=0.9, speed=130.0, amplitude=1.0, lean=3.0, elbow=15.0, bob=0.02),
    "run": Style(cycle_hz=1.4, speed=330.0, amplitude=1.6, lean=10.0, elbow=80.0, bob=0.05),
    "idle": Style(cycle_hz=0.25, speed=0.0, amplitude=0.12, lean=1.0, elbow=10.0, bob=0.003),
}

# Left-side and centre joints: name -> per axis (X, Y, Z) a harmonic spec
# (bias, first-harmonic amplitude, its phase, second-harmonic amplitude, its phase), degrees
# and radians. Biases marked "style" are replaced from the Style. Right joints mirror these.
_LEAN, _ELBOW = "lean", "elbow"
_CURVES: dict[str, tuple[tuple, tuple, tuple]] = {
    "Hips": ((0, 2, 0.5, 1, 0), (0, 4, 0, 0, 0), (0, 3, 1.57, 0, 0)),
    "Spine": ((_LEAN, 0, 0, 1, 0), (0, -3, 0, 0, 0), (0, -1.5, 1.57, 0, 0)),
    "Spine1": ((0, 0, 0, 0.5, 0), (0, -2, 0, 0, 0), (0, -1, 1.57, 0, 0)),
    "Spine2": ((0, 0, 0, 0.5, 0), (0, -2, 0, 0, 0), (0, -1, 1.57, 0, 0)),
    "Neck": ((-2, 0, 0, 1, 0.5), (0, 1.5, 0, 0, 0), (0, 1, 1.57, 0, 0)),
    "Head": ((0, 0, 0, 1, 0.5), (0, 1.5, 0, 0, 0), (0, 1, 1.57, 0, 0)),
    "LeftShoulder": ((0, 0, 0, 0, 0), (0, 3, 0, 0, 0), (0, 0, 0, 1.5, 0)),
    "LeftArm": ((0, 18, 0, 2, 0), (0, 4, 0, 0, 0), (-72, 2, 1.57, 0, 0)),
    "LeftForeArm": ((0, 0, 0, 0, 0), (_ELBOW, -8, 0.3, 0, 0), (0, 0, 0, 0, 0)),
    "LeftHand": ((0, 4, 0.5, 0, 0), (0, 0, 0, 0, 0), (-8, 3, 0.5, 0, 0)),
    "LeftHandThumb1": ((0, 2, 0.8, 0, 0), (-15, 0, 0, 0, 0), (10, 2, 0.8, 0, 0)),
    "LeftHandThumb2": ((0, 0, 0, 0, 0), (-10, 3, 0.8, 0, 0), (0, 0, 0, 0, 0)),
    "LeftHandIndex1": ((0, 0, 0, 0, 0), (0, 0, 0, 0, 0), (-20, 5, 0.8, 0, 0)),
    "LeftHandIndex2": ((0, 0, 0, 0, 0), (0, 0, 0, 0, 0), (-25, 6, 0.8, 0, 0)),
    "LeftUpLeg": ((-5, -25, 0, 4, 0.3), (0, 3, 0, 0, 0), (0, 2, 1.57, 0, 0)),
    "LeftLeg": ((25, 20, 1.2, 8, 2.0), (0, 0, 0, 0, 0), (0, 0, 0, 0, 0)),
    "LeftFoot": ((-15, 10, -0.6, 4, 0.5), (0, 0, 0, 0, 0), (0, 2, 1.57, 0, 0)),
    "LeftToeBase": ((0, 8, -1.5, 3, 0), (0, 0, 0, 0, 0), (0, 0, 0, 0, 0)),
}

# Rest hierarchy of the left side and centre: (name, parent, offset in cm). "!" marks End Sites.
_BODY = [
    ("Hips", None, (0, 0, 0)),
    ("Spine", "Hips", (0, 10, 0)),
    ("Spine1", "Spine", (0, 12, 0)),
    ("Spine2", "Spine1", (0, 12, 0)),
    ("Neck", "Spine2", (0, 14, 0)),
    ("Head", "Neck", (0, 9, 1)),
    ("!", "Head", (0, 16, 0)),
]
_ARM = [
    ("LeftShoulder", "Spine2", (3, 11, 0)),
    ("LeftArm", "LeftShoulder", (14, 0, 0)),
    ("LeftForeArm", "LeftArm", (28, 0, 0)),
    ("LeftHand", "LeftForeArm", (25, 0, 0)),
]
_HAND_END = [("!", "LeftHand", (9, 0, 0))]
_FINGERS = [
    ("LeftHandThumb1", "LeftHand", (2, 0, 3)),
    ("LeftHandThumb2", "LeftHandThumb1", (3, 0, 1.5)),
    ("!", "LeftHandThumb2", (2.5, 0, 0)),
    ("LeftHandIndex1", "LeftHand", (8, 0, 1.5)),
    ("LeftHandIndex2", "LeftHandIndex1", (3.5, 0, 0)),
    ("!", "LeftHandIndex2", (2.5, 0, 0)),
]
_LEG = [
    ("LeftUpLeg", "Hips", (9, -6, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -42, 0)),
    ("LeftFoot", "LeftLeg", (0, -40, 0)),
    ("LeftToeBase", "LeftFoot", (0, -7, 13)),
    ("!", "LeftToeBase", (0, 0, 6)),
]


def _mirror(rows: list[tuple]) -> list[tuple]:
    def swap(name: str | None) -> str | None:
        return name.replace("Left", "Right", 1) if name else name

    return [(swap(n), swap(p), (-o[0], o[1], o[2])) for n, p, o in rows]


def humanoid_skeleton(
    *,
    fingers: bool = False,
    rotation_order: str = "ZXY",
    six_channel: Sequence[str] = (),
    scale: float = 1.0,
) -> Skeleton:
    """The synthetic humanoid: 22 channelled joints and 5 End Sites (30 and 7 with fingers).

    Args:
        fingers: thumb and index chains (two joints each) instead of a plain hand End Site.
        rotation_order: rotation channel order of every joint, a permutation of "XYZ".
        six_channel: non-root joints that also get position channels (as some exporters write).
        scale: multiplies all offsets (body size).
    """
    if sorted(rotation_order) != ["X", "Y", "Z"]:
        raise ValueError(f"rotation_order must be a permutation of XYZ, got {rotation_order!r}")
    arm = _ARM + (_FINGERS if fingers else _HAND_END)
    rows = _BODY + arm + _mirror(arm) + _LEG + _mirror(_LEG)
    rotation = tuple(f"{axis}rotation" for axis in rotation_order)
    names: list[str] = []
    for name, parent, _ in rows:
        names.append(f"{parent}/End Site" if name == "!" else name)
    unknown = set(six_channel) - set(names[1:])
    if unknown:
        raise ValueError(f"six_channel names unknown non-root joints: {sorted(unknown)}")
    end_site = [name == "!" for name, _, _ in rows]
    channels = [
        () if end else (POSITION_CHANNELS + rotation if j == 0 or names[j] in six_channel else rotation)
        for j, end in enumerate(end_site)
    ]
    return Skeleton(
        names=tuple(names),
        parents=[-1 if parent is None else names.index(parent) for _, parent, _ in rows],
        offsets=scale * np.array([offset for _, _, offset in rows], dtype=np.float64),
        channels=tuple(channels),
        end_site=end_site,
    )


def _joint_angles(
    skeleton: Skeleton, style: Style, phase: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Degrees ``(F, J, 3)`` about X, Y, Z; per-clip seeded jitter of amplitudes and phases."""
    angles = np.zeros((len(phase), skeleton.num_joints, 3))
    biases = {_LEAN: style.lean, _ELBOW: style.elbow}
    for j, name in enumerate(skeleton.names):
        right = name.startswith("Right")
        spec = _CURVES.get(name.replace("Right", "Left", 1) if right else name)
        if spec is None or skeleton.end_site[j]:
            continue
        shift = np.pi if right else 0.0
        for axis, (bias, a1, p1, a2, p2) in enumerate(spec):
            amp1, amp2 = style.amplitude * np.array([a1, a2]) * (1.0 + 0.1 * rng.standard_normal(2))
            p1, p2 = np.array([p1, p2]) + 0.15 * rng.standard_normal(2)
            curve = biases.get(bias, bias) + amp1 * np.sin(phase + shift + p1) + amp2 * np.sin(2 * (phase + shift) + p2)
            # mirroring across the YZ plane keeps X rotations and negates Y and Z ones
            angles[:, j, axis] = -curve if right and axis > 0 else curve
    return angles


def synthetic_humanoid(
    seed: int = 0,
    frames: int = 240,
    fps: float = 60.0,
    noise: float = 0.05,
    style: str = "walk",
    *,
    skeleton: Skeleton | None = None,
    source: str | None = None,
) -> Clip:
    """A seeded synthetic gait clip.

    Args:
        seed: drives cadence (+-10 %), amplitudes, phases, yaw drift and jitter.
        frames, fps: clip length and frame rate.
        noise: standard deviation of per-frame jitter on every joint angle, degrees.
        style: a key of :data:`STYLES`.
        skeleton: a :func:`humanoid_skeleton` variant (default: the plain ZXY one); joints it
            has beyond the humanoid's keep their rest pose plus jitter.
        source: the clip's name, default ``"synthetic/<style>_<seed:03d>"``.
    """
    if style not in STYLES:
        raise ValueError(f"unknown style {style!r}; choose from {sorted(STYLES)}")
    preset = STYLES[style]
    skeleton = skeleton or humanoid_skeleton()
    rng = np.random.default_rng(seed)
    dt = 1.0 / fps
    t = np.arange(frames) * dt
    cadence = preset.cycle_hz * rng.uniform(0.9, 1.1)
    phase = 2.0 * np.pi * cadence * t + rng.uniform(0.0, 2.0 * np.pi)

    angles = _joint_angles(skeleton, preset, phase, rng)
    yaw = rng.uniform(-180.0, 180.0) + rng.uniform(-4.0, 4.0) * t  # degrees, drifting slowly
    root = skeleton.roots[0]
    angles[:, root, 1] += yaw
    channelled = np.array([bool(c) for c in skeleton.channels])
    angles[:, channelled] += noise * rng.standard_normal((frames, int(channelled.sum()), 3))
    rotations = quat_identity((frames, skeleton.num_joints))
    # R = Ry Rx Rz: heading first, then pitch, then roll, each about the parent's axes
    rotations[:, channelled] = euler_to_quat(angles[:, channelled][..., [1, 0, 2]], "YXZ")

    translations = np.broadcast_to(skeleton.offsets, (frames, skeleton.num_joints, 3)).copy()
    rest = fk_numpy(skeleton.parents, quat_identity((1, skeleton.num_joints)), skeleton.offsets[None])[0][0]
    height = rest[root, 1] - rest[:, 1].min()  # root above the lowest rest point
    speed = preset.speed * (cadence / preset.cycle_hz)
    heading = np.deg2rad(yaw)[:, None]
    forward = np.concatenate([np.sin(heading), 0 * heading, np.cos(heading)], axis=-1)
    lateral = np.concatenate([np.cos(heading), 0 * heading, -np.sin(heading)], axis=-1)
    sway = 0.02 * height * preset.amplitude * np.sin(phase)[:, None]
    translations[:, root] = np.cumsum(speed * dt * forward, axis=0) - speed * dt * forward[0] + sway * lateral
    translations[:, root, 1] = height * (1.0 - 0.03 * preset.amplitude + preset.bob * np.cos(2.0 * phase))
    return Clip.from_local(
        skeleton, rotations, translations, dt, source=source or f"synthetic/{style}_{seed:03d}"
    )


def synthetic_library(
    count: int,
    seed: int = 0,
    *,
    seconds: tuple[float, float] = (2.0, 8.0),
    noise: float = 0.05,
) -> list[Clip]:
    """``count`` varied clips: lengths in ``seconds``, 30/60/120 fps, all styles, four skeletons.

    The skeleton variants (plain ZXY; ZXY with fingers; ZYX with 6-channel spine and shoulders;
    XYZ with fingers, 0.9 scale) are each built once and shared by their clips, as files from one
    capture setup share a skeleton. Clips are named ``"synthetic/<style>_<index:03d>"``.
    """
    skeletons = [
        humanoid_skeleton(),
        humanoid_skeleton(fingers=True),
        humanoid_skeleton(rotation_order="ZYX", six_channel=("Spine", "LeftShoulder", "RightShoulder")),
        humanoid_skeleton(fingers=True, rotation_order="XYZ", scale=0.9),
    ]
    rng = np.random.default_rng(seed)
    styles = sorted(STYLES)
    clips = []
    for i in range(count):
        fps = float(rng.choice([30.0, 60.0, 120.0]))
        style = styles[rng.integers(len(styles))]
        clips.append(
            synthetic_humanoid(
                seed=int(rng.integers(2**31)),
                frames=max(1, round(rng.uniform(*seconds) * fps)),
                fps=fps,
                noise=noise,
                style=style,
                skeleton=skeletons[rng.integers(len(skeletons))],
                source=f"synthetic/{style}_{i:03d}",
            )
        )
    return clips


def tiny_rig_hierarchy(links: int, *, motion: bool = True) -> str:
    """BVH HIERARCHY text of a tiny rig for tests: root ``Hips`` (6 channels) and a chain of
    ``links`` (1 to 3) 3-channel joints ``Spine``, ``Head``, ``Neck`` ending in an End Site,
    tab-indented, with the ``MOTION`` line after it unless ``motion`` is False."""
    names, offsets = ["Spine", "Head", "Neck"], [10, 5, 3, 2]
    if not 1 <= links <= len(names):
        raise ValueError(f"links must be 1..{len(names)}, got {links}")
    lines = ["HIERARCHY", "ROOT Hips", "{", "\tOFFSET 0 0 0",
             "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for depth, name in enumerate(names[:links], start=1):
        tab = "\t" * depth
        lines += [f"{tab[:-1]}\tJOINT {name}", f"{tab}{{", f"{tab}\tOFFSET 0 {offsets[depth - 1]} 0",
                  f"{tab}\tCHANNELS 3 Zrotation Xrotation Yrotation"]
    tab = "\t" * (links + 1)
    lines += [f"{tab}End Site", f"{tab}{{", f"{tab}\tOFFSET 0 {offsets[links]} 0", f"{tab}}}"]
    lines += ["\t" * depth + "}" for depth in range(links, -1, -1)]
    return "\n".join(lines) + "\n" + ("MOTION\n" if motion else "")
