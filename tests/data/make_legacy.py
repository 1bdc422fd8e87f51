"""Write ``tests/data/formats/``: clips and a tiny archive coded by a *shipped* mocap-archive.

Run it against the old code, never today's (it refuses to run from this checkout), e.g. for the
ctx binary range coder (coder id 3) shipped at commit bc0a4c8::

    git worktree add ../shipped bc0a4c8
    PYTHONPATH=../shipped python tests/data/make_legacy.py ../shipped tests/data/formats
    git worktree remove ../shipped

It writes, from the seeded synthetic clips of :data:`CLIPS` (``mocap_archive.synthetic``):

- ``clips/<name>.mca``: each clip's container bytes from ``Encoder(CodecSettings(...)).encode``;
- ``archive/``: ``pack`` of the :data:`ARCHIVE` clips (written as BVH first, exact floats) with
  the ctx coder;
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


def main(shipped: Path, out: Path) -> None:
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
    (out / "clips").mkdir(parents=True, exist_ok=True)
    files = {}
    for name, (args, skel, settings) in CLIPS.items():
        clip = synthetic_humanoid(**args, skeleton=humanoid_skeleton(**skel))
        encoded = Encoder(CodecSettings(**settings)).encode(clip)
        (out / "clips" / f"{name}.mca").write_bytes(encoded.data)
        files[name] = {"synthetic": args, "skeleton": skel, "settings": CodecSettings(**settings).to_dict(),
                       "coder_id": CODER_IDS[settings["coder"]], "bytes": len(encoded.data)}
    shutil.rmtree(out / "archive", ignore_errors=True)
    with tempfile.TemporaryDirectory() as tmp:
        for cid, args in ARCHIVE.items():
            write_bvh(synthetic_humanoid(**args), Path(tmp) / f"{cid}.bvh")
        pack([tmp], out / "archive", settings=CodecSettings(**ARCHIVE_SETTINGS), shard_bytes=1 << 20)
    (out / "archive" / ".lock").unlink(missing_ok=True)  # the writers' lock file, no part of the data
    meta = {
        "written_by": commit,
        "coder_ids": CODER_IDS,
        "clips": files,
        "archive": {"clips": ARCHIVE, "settings": CodecSettings(**ARCHIVE_SETTINGS).to_dict(),
                    "coder_id": CODER_IDS[ARCHIVE_SETTINGS["coder"]]},
    }
    (out / "legacy.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
