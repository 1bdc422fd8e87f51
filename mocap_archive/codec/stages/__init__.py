"""The encoder's stages, each a public function over a flat batch of clips (see
docs/ARCHITECTURE.md): :func:`analyse` (channel values -> true transforms, per-joint facts),
:func:`plan` (modes, layouts, poles, gain-1 steps, stream values), :func:`search_gains` (the
verified gain search), :func:`predict` (residual streams) and :func:`code` (container bytes; of ``auto``'s two
candidates the smaller, coding for real only those that may win).
Each runs on a Warp device, or on numpy when the analysis was made with ``device=None``.
"""

import warp as wp

from mocap_archive.codec.stages.analyse import Analysis, analyse
from mocap_archive.codec.stages.code import EncodedClip, EncodeError, code
from mocap_archive.codec.stages.plan import Plan, plan
from mocap_archive.codec.stages.predict import Predicted, predict
from mocap_archive.codec.stages.rdoq import estimates, refine
from mocap_archive.codec.stages.search import Quantized, search_gains

__all__ = [
    "load_kernels", "Analysis", "analyse", "Plan", "plan", "Quantized", "search_gains", "refine", "estimates",
    "Predicted", "predict",
    "EncodedClip", "EncodeError", "code",
]


def load_kernels(device: wp.DeviceLike, coder: str = "zstd", rdoq: bool = False) -> None:
    """Compile (or load from the cache) every kernel module the stages launch on ``device``
    with ``coder`` (ctx codes there too) and, with ``rdoq``, RDO quantisation's, before threads
    launch them: loading is not thread-safe."""
    from mocap_archive.kernels import analyse as ka, batch as kb, fk, predict as kp, quantize as kq

    modules = [ka, kb, fk, kp, kq]
    if coder == "ctx":
        from mocap_archive.kernels import ctxcoder

        modules.append(ctxcoder)
    if rdoq:
        from mocap_archive.kernels import rdoq as kr

        modules.append(kr)
    for module in modules:
        wp.load_module(module, device=device)
