"""Recorded Warp launches, reused while their arrays stay the same objects, and split over cores.

``wp.launch`` packs every argument anew: 25-40 us for the decoder's kernels on the CPU, about
what a short clip's integration costs. A :class:`LaunchCache` records each kernel's launch once
and afterwards re-packs only the arguments that changed (new output arrays, counts) and the
dimension. The decoder's CPU workspace keeps one; its input arrays are the same objects from
call to call.

A Warp CPU launch runs its tasks on one thread, but releases the GIL. A kernel whose tasks are
independent and whose first input is the index of its first task (``task0``) can therefore be
run as ``parts`` launches over consecutive task ranges, one a core (:func:`cpu_parts` picks how
many): the tasks and so the results are the same as one launch's.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import warp as wp

__all__ = ["Launcher", "LaunchCache", "CPU_CORES", "cpu_parts", "launch"]

#: ``launch(kernel, *, dim, inputs, outputs, device, parts=1)``: :func:`launch` or a
#: :class:`LaunchCache`'s; ``parts > 1`` requires ``inputs[0]`` to be the kernel's ``task0``
Launcher = Callable[..., Any]

#: cores this process may run on
CPU_CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(1, CPU_CORES - 1), thread_name_prefix="mocap-archive-launch")
        return _pool


def cpu_parts(device: wp.Device, work: int, grain: int, tasks: int) -> int:
    """Launches to split ``tasks`` tasks into: one a ``grain`` of ``work`` (a few hundred
    microseconds, so that handing a part to another thread pays), at most one a core, and one
    on a GPU (whose launch is already parallel)."""
    if not device.is_cpu:
        return 1
    return max(1, min(CPU_CORES, work // max(grain, 1), tasks))


def _ranges(dim: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` consecutive task ranges of ``dim`` tasks (fewer when there are fewer tasks)."""
    parts = max(1, min(parts, dim))
    return [(dim * p // parts, dim * (p + 1) // parts) for p in range(parts)]


def _run_parts(calls: list[Callable[[], Any]]) -> None:
    """Run ``calls`` at once: the first on this thread, the others on the pool."""
    futures = [_executor().submit(c) for c in calls[1:]]
    try:
        calls[0]()
    finally:
        for f in futures:
            f.result()


def launch(kernel, *, dim: int, inputs: Sequence, outputs: Sequence, device: wp.Device, parts: int = 1) -> None:
    """``wp.launch``, split into ``parts`` concurrent launches when ``parts > 1``."""
    if parts <= 1:
        wp.launch(kernel, dim=dim, inputs=list(inputs), outputs=list(outputs), device=device)
        return
    _run_parts([
        (lambda a=a, b=b: wp.launch(kernel, dim=b - a, inputs=[a, *inputs[1:]], outputs=list(outputs), device=device))
        for a, b in _ranges(dim, parts)
    ])


def _token(a: Any) -> Any:
    """What a later call's argument is compared with: arrays by a weak reference (the cache must
    not keep a caller's outputs alive, and a freed array's address may come back), values as is."""
    return weakref.ref(a) if isinstance(a, wp.array) else a


def _same(new: Any, token: Any) -> bool:
    if isinstance(token, weakref.ref):
        return token() is new
    return not isinstance(new, wp.array) and type(new) is type(token) and new == token


class LaunchCache:
    """``launch(kernel, dim=..., inputs=..., outputs=..., device=..., parts=1)``, as :func:`launch`.

    One cache serves one thread at a time (a decoder's workspace is per thread)."""

    def __init__(self) -> None:
        self._recorded: dict[tuple[str, str, int, int], tuple[Any, list, int]] = {}

    def _command(self, key: tuple[str, str, int, int], kernel, dim: int, args: list, n_in: int, device: wp.Device):
        entry = self._recorded.get(key)
        if entry is None or len(entry[1]) != len(args):
            cmd = wp.launch(kernel, dim=dim, inputs=args[:n_in], outputs=args[n_in:], device=device, record_cmd=True)
        else:
            cmd, old, old_dim = entry
            for i, (new, token) in enumerate(zip(args, old)):
                if not _same(new, token):
                    cmd.set_param_at_index(i, new)
            if dim != old_dim:
                cmd.set_dim(dim)
        self._recorded[key] = (cmd, [_token(a) for a in args], dim)
        return cmd

    def launch(self, kernel, *, dim: int, inputs: Sequence, outputs: Sequence, device: wp.Device, parts: int = 1) -> None:
        ranges = _ranges(dim, parts)
        cmds = []
        for p, (a, b) in enumerate(ranges):
            args = [*inputs, *outputs]
            if len(ranges) > 1:
                args[0] = a
            cmds.append(self._command((kernel.key, str(device), p, len(ranges)), kernel, b - a, args, len(inputs), device))
        _run_parts([c.launch for c in cmds])
