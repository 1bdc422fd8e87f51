"""Error-bounded motion codec: clip -> bytes -> clip.

``encode(clip, settings)`` / ``Encoder`` produce :class:`EncodedClip` (bytes plus measured
errors); ``decode(data, skeleton)`` / ``Decoder`` give a :class:`DecodedClip`. The bytes hold
everything but the skeleton, which archives store once per distinct hierarchy.

Names load on first use (PEP 562): the encoder and decoder import Warp, which commands that
only read an archive's index (``ls``, ``query``, ``info``) never need.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from mocap_archive.codec.settings import CodecSettings

if TYPE_CHECKING:
    from mocap_archive.codec.decoder import DecodedBatch, DecodedClip, Decoder, decode
    from mocap_archive.codec.encoder import EncodedClip, Encoder, encode

__all__ = ["CodecSettings", "Encoder", "EncodedClip", "encode", "Decoder", "DecodedClip", "DecodedBatch", "decode"]

_LAZY = {
    "Encoder": "encoder",
    "EncodedClip": "encoder",
    "encode": "encoder",
    "Decoder": "decoder",
    "DecodedClip": "decoder",
    "DecodedBatch": "decoder",
    "decode": "decoder",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
