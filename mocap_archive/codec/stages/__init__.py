"""The encoder's stages, each a public function over a flat batch of clips (see
docs/ARCHITECTURE.md): :func:`analyse` (channel values -> true transforms, per-joint facts),
:func:`plan` (modes, layouts, poles, gain-1 steps, stream values), :func:`search_gains` (the
verified gain search), :func:`predict` (residual streams) and :func:`code` (container bytes; with
:func:`choose_representations` deciding which of ``auto``'s two it codes for real).
Each runs on a Warp device, or on numpy when the analysis was made with ``device=None``.
"""

import warp as wp

from mocap_archive.codec.stages.analyse import Analysis, analyse
from mocap_archive.codec.stages.code import EncodedClip, EncodeError, choose_representations, code
from mocap_archive.codec.stages.plan import Plan, plan
from mocap_archive.codec.stages.predict import Predicted, predict
from mocap_archive.codec.stages.search import Quantized, search_gains

__all__ = [
    "load_kernels", "Analysis", "analyse", "Plan", "plan", "Quantized", "search_gains", "Predicted", "predict",
    "EncodedClip", "EncodeError", "code", "choose_representations",
]


def load_kernels(device: wp.DeviceLike) -> None:
    """Compile (or load from the cache) every kernel module the stages launch, on ``device``."""
    from mocap_archive.kernels import analyse as ka, fk, predict as kp, quantize as kq

    for module in (ka, fk, kp, kq):
        wp.load_module(module, device=device)
