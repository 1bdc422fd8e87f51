"""Imported by ``tuning.py``'s forkserver before it forks readers: Warp started on the CPU and
the parse kernel loaded once, so each forked reader starts with both."""

from mocap_archive.archive.pipeline import init_reader

init_reader()
