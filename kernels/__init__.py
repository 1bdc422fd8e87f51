"""Warp kernels of mocap-archive and the numpy references they are tested against.

Installed as ``mocap_archive.kernels``. Each module holds one pipeline stage: private
``@wp.func`` helpers, an ``<op>_kernel``, a launch wrapper ``<op>()`` that follows its inputs'
device, and a numpy twin ``<op>_numpy()`` with the same meaning. Only ``cli/`` and
``benchmarks/`` choose a device.
"""

import warp as _wp

# Library code must not print: stdout carries the CLI's --json results.
_wp.config.quiet = True
if hasattr(_wp, "LOG_WARNING"):  # Warp >= 1.20 logs its greeting by level
    _wp.config.log_level = _wp.LOG_WARNING
