"""Stage 3b (opt-in), RDO quantisation: a verified clip's integers -> cheaper ones, still verified.

After the gain search the median frame uses about half of the bound. Each frame may take, per
stream, an integer within one of its own that codes in fewer estimated bits wherever the frame
decoded from its integers stays within the bound (:mod:`mocap_archive.kernels.rdoq`: one thread
a frame, frames of one parity at a time; numpy twin beside it). The predictors the predict
stage chose price the changes; prediction then runs again on the result. Only the integers
change, not the format: any decoder reads the result.

Which estimate prices a change best depends on the clip and the coder (on the 18 ACL clips
with ctx, ``context`` won on 16 clips and ``units`` on two, one of them by 17 %), so
``CodecSettings(rdoq="both")`` makes both codings and the code stage keeps the smallest, as it
keeps the smaller representation. See benchmarks/results/rdoq.md.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from mocap_archive.codec.settings import CodecSettings
from mocap_archive.codec.stages.predict import Predicted
from mocap_archive.codec.stages.search import Quantized, position_stats
from mocap_archive.kernels.rdoq import (
    CONTEXT,
    UNITS,
    class_counts,
    class_counts_numpy,
    context_costs,
    measure,
    measure_numpy,
    rdoq,
    rdoq_numpy,
    rdoq_tables,
)

__all__ = ["ESTIMATES", "RDOQ_MARGIN", "estimates", "refine"]

#: bit estimates by name (``kernels.rdoq``)
ESTIMATES = {"units": UNITS, "context": CONTEXT}
#: the share of eps a refined frame may use. The search's ``MARGIN`` (1e-9 of eps) covers one
#: frame at the limit; here every frame may sit there, and the decoder's numpy reference
#: measured synthetic frames 1.02e-9 of eps above the encoder's maths (a 0.01 cm bound on
#: 100 cm positions): 1e-6 leaves that round-off a thousandfold room at no cost in bytes.
RDOQ_MARGIN = 1.0 - 1e-6


def estimates(settings: CodecSettings) -> list[str]:
    """The estimates ``settings.rdoq`` asks for, each a candidate coding of every clip."""
    return {"off": [], "both": ["units", "context"]}.get(settings.rdoq, [settings.rdoq])


def refine(predicted: Predicted, settings: CodecSettings, estimate: str) -> Quantized:
    """RDO quantisation of ``predicted``'s integers under ``estimate`` (see :data:`ESTIMATES`),
    every frame still within ``settings``' bound; clips whose search failed or that were IK
    predicted are left as they are."""
    quantized = predicted.quantized
    plan = quantized.plan
    b = plan.batch
    seg = predicted.segments
    active = ~quantized.failed & (np.diff(b.frame_start) >= 2)
    active[list(predicted.ik)] = False
    kind = ESTIMATES[estimate]
    costs = None
    if kind == CONTEXT:
        streams = np.diff(b.stream_start).astype(np.int64)
        layout = seg.streams(b.value_start, streams, 0)
        stream_clip = np.repeat(seg.clip, streams[seg.clip])
        counts = (class_counts_numpy if plan.device is None else class_counts)(quantized.q, *layout, stream_clip,
                                                                              b.num_clips)
        costs = context_costs(counts)
    tables = rdoq_tables(b, seg.clip, seg.frame0, seg.frames, predicted.stream_start, predicted.predictors, active,
                         costs)
    step = quantized.steps()[plan.stream_group]
    limit = settings.error_bound * RDOQ_MARGIN
    shell = settings.shell_distance if settings.metric == "shell" else 0.0
    if plan.device is None:
        q = rdoq_numpy(b, step, quantized.q, tables, limit, shell, kind)
        clip_err, pos_max, pos_sum = measure_numpy(b, step, q, shell)
    else:
        q = rdoq(plan.device_batch, step, quantized.q, tables, limit, shell, kind)
        clip_err, pos_max, pos_sum = measure(plan.device_batch, step, q, shell)
    pos_max, pos_mean = position_stats(plan, pos_max, pos_sum)
    return replace(quantized, q=q, clip_err=np.where(active, clip_err, quantized.clip_err),
                   pos_max=np.where(active, pos_max, quantized.pos_max),
                   pos_mean=np.where(active, pos_mean, quantized.pos_mean))
