"""Format ids shared by the kernels and the codec: the one place they are defined (here, below
both, so that reading a container needs no Warp).

Every value here is written into coded clips: never renumber, only append.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "RotMode",
    "TransMode",
    "StreamKind",
    "LAST",
    "LINEAR",
    "DAMPED",
    "IK",
    "IK_VELOCITY",
    "TEMPORAL_PREDICTORS",
    "PREDICTOR_IDS",
    "REPRESENTATION_IDS",
    "ZSTD_ESCAPE",
]


class RotMode(IntEnum):
    """How a joint's rotation is coded."""

    NONE = 0  # no rotation channels: identity
    FIXED = 1  # constant over the clip: channel values stored exactly
    LOCAL = 2  # rotation vector relative to the decoded parent, 3 streams sharing one step
    DIRECTION = 3  # two-angle: spherical direction of the axis link (2 streams) + twist (1)


class TransMode(IntEnum):
    """How a joint's position channels are coded."""

    NONE = 0  # no position channels: the OFFSET
    FIXED = 1  # constant: channel values stored exactly
    CODED = 2  # one stream per position channel, sharing one step


class StreamKind(IntEnum):
    """What an integer stream holds."""

    ROTVEC = 0
    THETA = 1  # polar angle of the axis direction in the joint's pole frame
    PHI = 2  # azimuth: periodic
    TWIST = 3  # periodic
    TRANS = 4


#: temporal predictors of the integer streams (see kernels.predict) and the IK ones (kernels.ik)
LAST, LINEAR, DAMPED, IK, IK_VELOCITY = 0, 1, 2, 3, 4
TEMPORAL_PREDICTORS = (LAST, LINEAR, DAMPED)
PREDICTOR_IDS = {"last": LAST, "linear": LINEAR, "damped": DAMPED, "ik": IK, "ik-velocity": IK_VELOCITY}
REPRESENTATION_IDS = {"local": 0, "two-angle": 1}

#: the zstd stream coder's escape byte: ``min(zigzag(v), 255)``, 255 announcing an escaped value
ZSTD_ESCAPE = 255
