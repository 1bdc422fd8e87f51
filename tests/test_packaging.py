"""The package imports the same from an install and from a source checkout.

``pip install .`` (not editable) puts ``kernels/`` and ``cli/`` inside ``mocap_archive``; a
checkout keeps them beside it. A process started in the checkout's root imports the checkout's
``mocap_archive`` first (Ray workers do), which must still find ``mocap_archive.kernels``.
"""

from __future__ import annotations

import shutil
import site
import subprocess
import sys
from importlib.util import find_spec
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
IMPORTS = "import mocap_archive.kernels.parse as k, mocap_archive.cli.main as c; print(k.__file__); print(c.__file__)"


def _isolated_python(code: str, cwd: Path, path: list[Path]) -> list[str]:
    """``python -S -c code`` with only ``path`` and the site-packages folders on sys.path: no
    .pth files run, so no editable install of any checkout is visible."""
    sys_path = [str(p) for p in path] + site.getsitepackages()
    proc = subprocess.run([sys.executable, "-S", "-c", f"import sys; sys.path[1:1] = {sys_path!r}\n{code}"],
                          capture_output=True, text=True, timeout=300, cwd=cwd)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


@pytest.mark.slow
def test_installed_and_checkout_imports(tmp_path: Path) -> None:
    tree = tmp_path / "checkout"  # a copy, so the build writes nothing into this worktree
    shutil.copytree(REPO, tree, ignore=shutil.ignore_patterns(".git", ".cache", "build", "*.egg-info", "__pycache__"))
    target = tmp_path / "site"
    # setuptools < 70.1 builds wheels only with the 'wheel' package; without it, pip's isolated
    # build fetches a current setuptools from the package index
    local_build = find_spec("wheel") is not None or find_spec("setuptools.command.bdist_wheel") is not None
    flags = ["--no-build-isolation"] if local_build else []
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", *flags, "--target", str(target),
                    str(tree)], check=True, timeout=600, capture_output=True)
    assert (target / "mocap_archive" / "kernels" / "parse.py").is_file()

    # from the checkout's root: its own mocap_archive, and its kernels/ and cli/ folders
    kernels, cli = _isolated_python(IMPORTS, tree, [target])
    assert Path(kernels) == tree / "kernels" / "parse.py" and Path(cli) == tree / "cli" / "main.py"
    # anywhere else: the install, whole
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    kernels, cli = _isolated_python(IMPORTS, elsewhere, [target])
    assert Path(kernels).is_relative_to(target) and Path(cli).is_relative_to(target)
