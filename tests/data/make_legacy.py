"""Write a set of ``tests/data/formats/``: clips and a tiny archive coded by a *shipped* mocap-archive.

Run it against the old code, never today's (it refuses to run from this checkout), e.g. for the
ctx binary range coder (coder id 3) shipped at commit bc0a4c8 (set "bc0a4c8", written to
``tests/data/formats``)::

    git worktree add ../shipped bc0a4c8
    PYTHONPATH=../shipped python tests/data/make_legacy.py ../shipped tests/data/formats bc0a4c8
    git worktree remove ../shipped

for containers of versions 2 and 3 with zstd frames that keep their magic (coder id 1),
before container version 4, set "055dd7f" into ``tests/data/formats/v3``, and for the last
version 4 containers, before the accel predictors, set "7d2e796" into ``tests/data/formats/v4``.

It writes, from the seeded synthetic clips of the set's :data:`SETS` entry (``mocap_archive.synthetic``):

- ``clips/<name>.mca``: each clip's container bytes from ``Encoder(CodecSettings(...)).encode``;
- ``archive/``: ``pack`` of the set's archive clips (written as BVH first, exact floats) with
  its settings;
- ``legacy.json``: what every file holds (the clip recipes, settings, the writing commit and the
  coder ids it used), which ``tests/test_format_compat.py`` reads to regenerate the clips.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: name -> (synthetic_humanoid arguments, humanoid_skeleton arguments, CodecSettings fields)
CLIPS: dict[str, tuple[dict, dict, dict]] = {
    # a short clip: one ctx lane
    "ctx_walk": ({"seed": 11, "frames": 90, "fps": 30.0, "style": "walk"}, {}, {"coder": "ctx"}),
    # fingers, 120 Hz, twice as long as a lane: several lanes, the shell metric
    "ctx_run_fingers": ({"seed": 12, "frames": 480, "fps": 120.0, "style": "run"}, {"fingers": True},
                        {"coder": "ctx", "metric": "shell", "representation": "two-angle"}),
    # the default coder's bytes
    "zstd_walk": ({"seed": 13, "frames": 90, "fps": 30.0, "style": "walk"}, {}, {"coder": "zstd"}),
}
#: the archive: clip id -> synthetic_humanoid arguments (plain skeleton), packed with ARCHIVE_SETTINGS
ARCHIVE: dict[str, dict] = {
    "idle": {"seed": 21, "frames": 60, "fps": 30.0, "style": "idle"},
    "walk": {"seed": 22, "frames": 150, "fps": 60.0, "style": "walk"},
}
ARCHIVE_SETTINGS = {"coder": "ctx", "error_bound": 0.02}

#: the last containers of version 2 and 3 (commit 055dd7f): zstd frames with their magic (coder
#: id 1), and clips longer than two segments cut into seekable segments (short ones here)
V3_CLIPS: dict[str, tuple[dict, dict, dict]] = {
    "zstd_segmented": ({"seed": 31, "frames": 500, "fps": 60.0, "style": "walk"}, {},
                       {"coder": "zstd", "segment_frames": 200}),
    "ctx_segmented": ({"seed": 32, "frames": 450, "fps": 120.0, "style": "run"}, {"fingers": True},
                      {"coder": "ctx", "metric": "shell", "representation": "two-angle", "segment_frames": 200}),
    "zstd_idle": ({"seed": 33, "frames": 70, "fps": 30.0, "style": "idle"}, {}, {"coder": "zstd"}),
}
V3_ARCHIVE: dict[str, dict] = {
    "long": {"seed": 41, "frames": 420, "fps": 60.0, "style": "run"},
    "short": {"seed": 42, "frames": 80, "fps": 30.0, "style": "walk"},
}
#: the last containers of version 4 (commit 7d2e796): the predictors last, linear and damped only,
#: zstd (id 5) and ctx (id 4), cut into segments or not
V4_CLIPS: dict[str, tuple[dict, dict, dict]] = {
    "zstd_run": ({"seed": 51, "frames": 240, "fps": 120.0, "style": "run"}, {"fingers": True}, {"coder": "zstd"}),
    "zstd_segmented": ({"seed": 52, "frames": 500, "fps": 60.0, "style": "walk"}, {},
                       {"coder": "zstd", "segment_frames": 200}),
    "ctx_walk": ({"seed": 53, "frames": 150, "fps": 60.0, "style": "walk"}, {}, {"coder": "ctx", "rdoq": "both"}),
}
V4_ARCHIVE: dict[str, dict] = {
    "long": {"seed": 61, "frames": 450, "fps": 120.0, "style": "run"},
    "short": {"seed": 62, "frames": 90, "fps": 30.0, "style": "walk"},
}
#: set name (the writing commit) -> (clips, archive clips, archive settings)
SETS = {
    "bc0a4c8": (CLIPS, ARCHIVE, ARCHIVE_SETTINGS),
    "055dd7f": (V3_CLIPS, V3_ARCHIVE, {"coder": "zstd", "segment_frames": 200}),
    "7d2e796": (V4_CLIPS, V4_ARCHIVE, {"coder": "zstd", "segment_frames": 200}),
}


def main(shipped: Path, out: Path, name: str) -> None:
    import mocap_archive
    from mocap_archive.archive import pack
    from mocap_archive.bvh import write_bvh
    from mocap_archive.codec import CodecSettings, Encoder
    from mocap_archive.codec.entropy import CODER_IDS
    from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid

    here = Path(mocap_archive.__file__).resolve().parents[1]
    if here != shipped.resolve():
        sys.exit(f"mocap_archive imports from {here}, not {shipped}: set PYTHONPATH={shipped}")
    commit = subprocess.run(["git", "-C", str(shipped), "rev-parse", "HEAD"], capture_output=True, text=True,
                            check=True).stdout.strip()
    if not commit.startswith(name):
        sys.exit(f"{shipped} is at {commit}, not at set {name!r}'s commit")
    clips, archive, archive_settings = SETS[name]
    (out / "clips").mkdir(parents=True, exist_ok=True)
    files = {}
    for clip_name, (args, skel, settings) in clips.items():
        clip = synthetic_humanoid(**args, skeleton=humanoid_skeleton(**skel))
        encoded = Encoder(CodecSettings(**settings)).encode(clip)
        (out / "clips" / f"{clip_name}.mca").write_bytes(encoded.data)
        files[clip_name] = {"synthetic": args, "skeleton": skel, "settings": CodecSettings(**settings).to_dict(),
                       "coder_id": CODER_IDS[settings["coder"]], "bytes": len(encoded.data)}
    shutil.rmtree(out / "archive", ignore_errors=True)
    with tempfile.TemporaryDirectory() as tmp:
        for cid, args in archive.items():
            write_bvh(synthetic_humanoid(**args), Path(tmp) / f"{cid}.bvh")
        pack([tmp], out / "archive", settings=CodecSettings(**archive_settings), shard_bytes=1 << 20)
    (out / "archive" / ".lock").unlink(missing_ok=True)  # the writers' lock file, no part of the data
    meta = {
        "written_by": commit,
        "coder_ids": CODER_IDS,
        "clips": files,
        "archive": {"clips": archive, "settings": CodecSettings(**archive_settings).to_dict(),
                    "coder_id": CODER_IDS[archive_settings["coder"]]},
    }
    (out / "legacy.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[3] not in SETS:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3])
