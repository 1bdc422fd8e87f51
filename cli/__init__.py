"""The ``mocap-archive`` command line (installed as :mod:`mocap_archive.cli`).

:mod:`mocap_archive.cli.main` only parses arguments and calls the public API; it is the one
place besides the benchmarks that chooses a device.
"""
