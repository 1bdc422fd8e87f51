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
    "ACCEL",
    "HALF_ACCEL",
    "TEMPORAL_PREDICTORS",
    "PREDICTOR_TAPS",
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


#: temporal predictors of the integer streams (see kernels.predict) and the IK ones (kernels.ik);
#: ACCEL and HALF_ACCEL from container version 5 on
LAST, LINEAR, DAMPED, IK, IK_VELOCITY, ACCEL, HALF_ACCEL = 0, 1, 2, 3, 4, 5, 6
TEMPORAL_PREDICTORS = (LAST, LINEAR, DAMPED, ACCEL, HALF_ACCEL)
PREDICTOR_IDS = {"last": LAST, "linear": LINEAR, "damped": DAMPED, "ik": IK, "ik-velocity": IK_VELOCITY,
                 "accel": ACCEL, "half-accel": HALF_ACCEL}
#: every temporal predictor as integer taps on the two previous deltas ``d1 = q[n-1] - q[n-2]``
#: and ``d2 = q[n-2] - q[n-3]``: the predicted delta is ``(b1 d1 + b2 d2 + r) >> 4`` (floor),
#: indexed by predictor id (the IK rows are unused). ``damped`` is ``floor(d1 / 2)``; ``accel``
#: and ``half-accel`` add 7/8 and 1/2 of the last change of delta ``d1 - d2`` to ``d1``, rounded
#: (on the dev clips' final integers a per-stream choice that includes them coded the zstd
#: payload about 6 % smaller; order-2 taps other than these gained under 0.5 %).
PREDICTOR_TAPS = ((0, 0, 0), (16, 0, 0), (8, 0, 0), (0, 0, 0), (0, 0, 0), (30, -14, 8), (24, -8, 8))
REPRESENTATION_IDS = {"local": 0, "two-angle": 1}

#: the zstd stream coder's escape byte: ``min(zigzag(v), 255)``, 255 announcing an escaped value
ZSTD_ESCAPE = 255
