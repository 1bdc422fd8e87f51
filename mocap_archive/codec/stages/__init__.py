"""The encoder's stages, each a public function over a flat batch of clips (see
docs/ARCHITECTURE.md): :func:`analyse` (channel values -> true transforms, per-joint facts),
:func:`plan` (modes, layouts, poles, gain-1 steps, stream values), :func:`search_gains` (the
verified gain search), :func:`predict` (residual streams) and :func:`code` (container bytes).
Each runs on a Warp device, or on numpy when the analysis was made with ``device=None``.
"""

from mocap_archive.codec.stages.analyse import Analysis, analyse
from mocap_archive.codec.stages.code import EncodedClip, EncodeError, code
from mocap_archive.codec.stages.plan import Plan, plan
from mocap_archive.codec.stages.predict import Predicted, predict
from mocap_archive.codec.stages.search import Quantized, search_gains

__all__ = [
    "Analysis", "analyse", "Plan", "plan", "Quantized", "search_gains", "Predicted", "predict",
    "EncodedClip", "EncodeError", "code",
]
