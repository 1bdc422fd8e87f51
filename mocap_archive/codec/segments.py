"""Seekable segments: a long clip's frames cut into runs that decode on their own.

A segment restarts the temporal prediction: its first frame's integers are stored (a key
frame, in the header: as differences from the previous segment's key) and its residuals are
coded as a payload of their own, so ``decode(frames=A:B)`` entropy-decodes and integrates only
the segments that ``A:B`` touches. Segments are also independent units of work for a batch
decoder. The encoder and the decoder share this module: the cut is a pure function of the
clip's frame count and the segment length in its header.

The length is chosen from a target ``K`` (``CodecSettings.segment_frames``): a clip shorter
than ``2 K`` frames is one segment (no cost); a longer one is cut into segments of
``ceil(F / (F // K))`` frames (the last one shorter; at most ``F // K`` of them), so every
segment but the last has at least ``K`` frames and the key frames' cost stays bounded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_SEGMENT_FRAMES", "segment_length", "segment_starts", "SegmentTable"]

#: the target length ``K``: see benchmarks/results/segments.md for what it costs and buys
DEFAULT_SEGMENT_FRAMES = 1024


def segment_length(frames: int, target: int) -> int:
    """Frames a segment of a ``frames``-long clip for a target length ``target`` (0: one
    segment, the clip; so is any clip shorter than ``2 * target``)."""
    if target <= 0 or frames < 2 * target:
        return 0
    return -(-frames // (frames // target))


def segment_starts(frames: int, length: int) -> np.ndarray:
    """int64 ``(n + 1,)``: segment ``j`` is frames ``[s[j], s[j + 1])`` (``length`` 0: one)."""
    if length <= 0 or length >= frames:
        return np.array([0, frames], np.int64)
    return np.append(np.arange(0, frames, length, dtype=np.int64), np.int64(frames))


@dataclass(frozen=True, eq=False)
class SegmentTable:
    """The segments of a batch of clips, flat (clip-major, then in frame order).

    Attributes:
        length: int64 ``(C,)``: each clip's segment length as its header stores it (0: one).
        clip_start: int64 ``(C + 1,)``: clip c's segments are ``[clip_start[c], clip_start[c+1])``.
        clip: int64 ``(N,)``: the clip of every segment.
        frame0, frames: int64 ``(N,)``: its first frame in the clip, and its frame count.
    """

    length: np.ndarray
    clip_start: np.ndarray
    clip: np.ndarray
    frame0: np.ndarray
    frames: np.ndarray

    @classmethod
    def of(cls, frames: np.ndarray, target: int) -> "SegmentTable":
        """The segments of clips of ``frames`` frames each, for a target length ``target``."""
        lengths = np.array([segment_length(int(f), target) for f in frames], np.int64)
        cuts = [segment_starts(int(f), int(k)) for f, k in zip(frames, lengths)]
        counts = np.array([len(s) - 1 for s in cuts], np.int64)
        clip_start = np.zeros(len(cuts) + 1, np.int64)
        np.cumsum(counts, out=clip_start[1:])
        starts = np.concatenate([s[:-1] for s in cuts]) if cuts else np.zeros(0, np.int64)
        ends = np.concatenate([s[1:] for s in cuts]) if cuts else np.zeros(0, np.int64)
        return cls(lengths, clip_start, np.repeat(np.arange(len(cuts)), counts), starts, ends - starts)

    @property
    def num_segments(self) -> int:
        return len(self.clip)

    def stream_start(self, streams: np.ndarray) -> np.ndarray:
        """int64 ``(N + 1,)``: segment g's streams, in (segment, stream) order, for clips of
        ``streams[c]`` streams each."""
        s = np.zeros(self.num_segments + 1, np.int64)
        np.cumsum(np.asarray(streams, np.int64)[self.clip], out=s[1:])
        return s

    def streams(self, value_start: np.ndarray, streams: np.ndarray, skip: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(start, length, stride) of every (segment, stream) in a batch's frame-major values
        (``value_start[c]``: clip c's ``(F_c, S_c)`` block), leaving out each segment's first
        ``skip`` frames: 0 for the integers, 1 for the residuals a payload codes."""
        streams = np.asarray(streams, np.int64)
        per = streams[self.clip]
        seg = np.repeat(np.arange(self.num_segments), per)
        local = np.arange(len(seg)) - np.repeat(self.stream_start(streams)[:-1], per)
        clip = self.clip[seg]
        start = np.asarray(value_start, np.int64)[clip] + (self.frame0[seg] + skip) * streams[clip] + local
        return start, np.maximum(self.frames[seg] - skip, 0), np.maximum(streams[clip], 1)
