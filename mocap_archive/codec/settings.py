"""Codec settings: one object, validated once, serialisable into archive manifests."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from mocap_archive.codec.entropy import check_encoder
from mocap_archive.codec.format import ACCEL_PREDICTORS, ACCEL_VERSION, FORMAT_VERSION
from mocap_archive.codec.segments import DEFAULT_SEGMENT_FRAMES
from mocap_archive.errors import SettingsError
from mocap_archive.ids import PREDICTOR_IDS, TEMPORAL_PREDICTORS

__all__ = ["CodecSettings", "REPRESENTATIONS", "PREDICTORS", "METRICS", "RDOQ", "WRITABLE_VERSIONS"]

#: "auto" codes both forms and keeps the smaller (twice the encode time).
REPRESENTATIONS = ("local", "two-angle", "auto")
#: "auto" picks per stream among last / linear / damped / accel / half-accel; the IK predictors are opt-in.
PREDICTORS = ("auto", "last", "linear", "damped", "accel", "half-accel", "ik", "ik-velocity")
METRICS = ("position", "shell")
#: RDO quantisation (``stages.rdoq``): off, one bit estimate, or both (the smaller coding kept)
RDOQ = ("off", "units", "context", "both")
#: the newest container version clips may need: today's, or 4 (what readers before the accel
#: predictors decode: the clips then use last, linear and damped only)
WRITABLE_VERSIONS = (ACCEL_VERSION - 1, FORMAT_VERSION)
_TYPE_WORDS = {"bool": "true or false", "int": "an integer", "float": "a finite number", "str": "a string"}


@dataclass(frozen=True)
class CodecSettings:
    """How clips are coded.

    Attributes:
        error_bound: eps, the largest world-space error allowed for any joint, End Site (or
            shell vertex) in any frame, in the clip's own length unit. Defaults to 0.01.
        metric: "position" bounds joint and End Site positions; "shell" bounds ACL's shell
            error (virtual vertices ``shell_distance`` out along each joint's local axes), which
            also bounds twist.
        shell_distance: distance of the shell vertices, in the clip's length unit.
        representation: "local" (rotation vector of each local rotation), "two-angle" (the
            paper's spherical direction of each joint's axis link plus its twist), or "auto"
            (both, keeping the smaller).
        predictor: temporal predictor of the integer streams, see ``PREDICTORS``.
        coder: entropy coder name ("zstd", "rans" or "ctx", see ``codec.entropy.coder_names``;
            the decode-only legacy "ctx1" is refused).
        zstd_level: zstd level for the "zstd" coder.
        gain_search: loosen all steps by one verified gain per clip (the bound still holds).
        ik_ee_step: end-effector grid step of the IK predictors, as a multiple of eps.
        segment_frames: target frames of a seekable segment (``codec.segments``: clips of at
            least twice as many frames are cut into segments that decode on their own); 0
            keeps every clip one segment. IK-predicted clips are always one segment.
        rdoq: rate-distortion-optimised quantisation after the gain search (``stages.rdoq``):
            "off", or each frame's integers moved by one where that saves estimated bits and
            the frame stays within the bound, priced by "units" (zstd's kind of estimate),
            "context" (ctx's) or "both" (two codings, the smaller kept). Needs a temporal
            predictor; off by default while it costs encode time (benchmarks/results/rdoq.md).
        format_version: the newest container version a clip may need (``WRITABLE_VERSIONS``;
            each clip is written in the oldest that holds it): 4 leaves out the ``accel`` and
            ``half-accel`` predictors, so that readers of version 4 decode every clip, 3-6 %
            larger (benchmarks/results/levers.md).
    """

    error_bound: float = 0.01
    metric: str = "position"
    shell_distance: float = 3.0
    representation: str = "auto"
    predictor: str = "auto"
    coder: str = "zstd"
    zstd_level: int = 19
    gain_search: bool = True
    ik_ee_step: float = 1.0
    segment_frames: int = DEFAULT_SEGMENT_FRAMES
    rdoq: str = "off"
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        self._check_types()
        if not (self.error_bound > 0 and self.error_bound < float("inf")):
            raise SettingsError(f"error_bound must be a positive number, got {self.error_bound!r}")
        for name, allowed in (
            ("metric", METRICS),
            ("representation", REPRESENTATIONS),
            ("predictor", PREDICTORS),
            ("rdoq", RDOQ),
        ):
            if getattr(self, name) not in allowed:
                raise SettingsError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        check_encoder(self.coder)
        if self.predictor.startswith("ik") and self.representation == "local":
            raise SettingsError("the IK predictors work on the two-angle representation")
        if self.predictor.startswith("ik") and self.rdoq != "off":
            raise SettingsError("rdoq prices changes with the temporal predictors; it does not combine with IK")
        if not self.shell_distance > 0:
            raise SettingsError("shell_distance must be positive")
        if not 1 <= self.zstd_level <= 22:
            raise SettingsError("zstd_level must be in 1..22")
        if not self.ik_ee_step > 0:
            raise SettingsError("ik_ee_step must be positive")
        if self.format_version not in WRITABLE_VERSIONS:
            raise SettingsError(f"format_version must be one of {WRITABLE_VERSIONS}, got {self.format_version}")
        if self.format_version < ACCEL_VERSION and PREDICTOR_IDS.get(self.predictor) in ACCEL_PREDICTORS:
            raise SettingsError(f"the {self.predictor} predictor needs format_version {ACCEL_VERSION} or later")
        if self.segment_frames < 0:
            raise SettingsError(f"segment_frames must be 0 (no segments) or positive, got {self.segment_frames}")

    def _check_types(self) -> None:
        """Settings also come from archive manifests: a wrong type is a SettingsError here,
        not a TypeError deep in a stage."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "bool":
                ok = isinstance(v, bool)
            elif f.type == "int":
                ok = isinstance(v, int) and not isinstance(v, bool)
            elif f.type == "float":
                ok = isinstance(v, (int, float)) and not isinstance(v, bool)
                if ok:  # stored as a float, as manifests and Parquet columns hold it
                    try:
                        v = float(v)
                    except OverflowError:
                        ok = False
                    ok = ok and math.isfinite(v)
                    object.__setattr__(self, f.name, v)
            else:
                ok = isinstance(v, str)
            if not ok:
                raise SettingsError(f"{f.name} must be {_TYPE_WORDS[f.type]}, got {getattr(self, f.name)!r}")

    @property
    def temporal_predictors(self) -> int:
        """How many of ``ids.TEMPORAL_PREDICTORS`` ``predictor="auto"`` picks among: all, or
        (``format_version`` 4) the first ones, before those that came with version 5."""
        if self.format_version >= ACCEL_VERSION:
            return len(TEMPORAL_PREDICTORS)
        return TEMPORAL_PREDICTORS.index(ACCEL_PREDICTORS[0])

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "CodecSettings":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})

    def with_(self, **changes: Any) -> "CodecSettings":
        return replace(self, **changes)
