"""Error-bounded motion codec: clip -> bytes -> clip.

``encode(clip, settings)`` / ``Encoder`` produce :class:`EncodedClip` (bytes plus measured
errors); ``decode(data, skeleton)`` / ``Decoder`` give a :class:`DecodedClip`. The bytes hold
everything but the skeleton, which archives store once per distinct hierarchy.
"""

from mocap_archive.codec.decoder import DecodedBatch, DecodedClip, Decoder, decode
from mocap_archive.codec.encoder import EncodedClip, Encoder, encode
from mocap_archive.codec.settings import CodecSettings

__all__ = ["CodecSettings", "Encoder", "EncodedClip", "encode", "Decoder", "DecodedClip", "DecodedBatch", "decode"]
