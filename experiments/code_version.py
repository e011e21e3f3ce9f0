"""Which code produced a result: the checkout's git commit, or the installed package's version."""

from __future__ import annotations

import importlib.metadata
import subprocess
from pathlib import Path

import voxelkp_jax

CHECKOUT = Path(__file__).resolve().parents[1]  # holds experiments/ and voxelkp_jax/


def _git(root: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                          check=True, timeout=30).stdout.strip()


def package_version() -> str:
    try:
        return f"voxelkp-jax {importlib.metadata.version('voxelkp-jax')}"
    except importlib.metadata.PackageNotFoundError:
        return f"voxelkp-jax {voxelkp_jax.__version__}"


def code_version(root: Path = CHECKOUT) -> str:
    """`<commit>` of the git checkout at `root`, `<commit>-dirty` when tracked files differ from
    it (untracked files do not count, as in `git describe --dirty`); the package version when
    `root` is not the top of a checkout (an installed copy, or git missing)."""
    try:
        if Path(_git(root, "rev-parse", "--show-toplevel")).resolve() != root.resolve():
            return package_version()
        commit = _git(root, "rev-parse", "HEAD")
        modified = _git(root, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return package_version()
    return f"{commit}-dirty" if modified else commit
