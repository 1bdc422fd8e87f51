"""Recorded Warp launches, reused while their arrays stay the same objects.

``wp.launch`` packs every argument anew: 25-40 us for the decoder's kernels on the CPU, about
what a short clip's integration costs. A :class:`LaunchCache` records each kernel's launch once
and afterwards re-packs only the arguments that changed (new output arrays, counts) and the
dimension. The decoder's CPU workspace keeps one; its input arrays are the same objects from
call to call.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from typing import Any

import warp as wp

__all__ = ["Launcher", "LaunchCache"]

#: ``wp.launch``'s keyword form: (kernel, dim=, inputs=, outputs=, device=)
Launcher = Callable[..., Any]


def _token(a: Any) -> Any:
    """What a later call's argument is compared with: arrays by a weak reference (the cache must
    not keep a caller's outputs alive, and a freed array's address may come back), values as is."""
    return weakref.ref(a) if isinstance(a, wp.array) else a


def _same(new: Any, token: Any) -> bool:
    if isinstance(token, weakref.ref):
        return token() is new
    return not isinstance(new, wp.array) and type(new) is type(token) and new == token


class LaunchCache:
    """``launch(kernel, dim=..., inputs=..., outputs=..., device=...)``, as ``wp.launch``."""

    def __init__(self) -> None:
        self._recorded: dict[tuple[str, str], tuple[Any, list, int]] = {}

    def launch(self, kernel, *, dim: int, inputs: Sequence, outputs: Sequence, device: wp.Device) -> None:
        args = [*inputs, *outputs]
        key = (kernel.key, str(device))
        entry = self._recorded.get(key)
        if entry is None or len(entry[1]) != len(args):
            cmd = wp.launch(kernel, dim=dim, inputs=list(inputs), outputs=list(outputs), device=device, record_cmd=True)
        else:
            cmd, old, old_dim = entry
            for i, (new, token) in enumerate(zip(args, old)):
                if not _same(new, token):
                    cmd.set_param_at_index(i, new)
            if dim != old_dim:
                cmd.set_dim(dim)
        cmd.launch()
        self._recorded[key] = (cmd, [_token(a) for a in args], dim)
