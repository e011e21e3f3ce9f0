"""Atomic writes give files the mode a plain open() would, so other users can read what we write."""

import contextlib
import os
import stat

import pytest

from voxelkp_jax.atomic import atomic_path, write_text_atomic
from voxelkp_jax.data.frame import FrameRecord, write_dataset


@contextlib.contextmanager
def umask(mask: int):
    previous = os.umask(mask)
    try:
        yield
    finally:
        os.umask(previous)


def _modes(root) -> dict[str, int]:
    return {str(p.relative_to(root)): stat.S_IMODE(p.stat().st_mode) for p in root.rglob("*")}


@pytest.mark.parametrize("mask, file_mode, folder_mode", [(0o022, 0o644, 0o755),
                                                          (0o027, 0o640, 0o750)])
def test_written_dataset_respects_the_umask(tmp_path, mask, file_mode, folder_mode):
    frames = [FrameRecord.create(f"f{i}", [[i, 0, 0, 0, 0]]) for i in range(2)]
    with umask(mask):
        write_dataset(tmp_path / "ds", frames)
        write_text_atomic(tmp_path / "ds" / "notes.txt", "x")
    modes = _modes(tmp_path / "ds")
    assert len(modes) == 5  # index.json, notes.txt, the frames folder and its two files
    for name, mode in modes.items():
        is_folder = (tmp_path / "ds" / name).is_dir()
        assert mode == (folder_mode if is_folder else file_mode), (name, oct(mode))


def test_atomic_path_publishes_only_on_success(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            with open(tmp, "w") as f:
                f.write("half")
            raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []
    with atomic_path(target) as tmp:
        with open(tmp, "w") as f:
            f.write("whole")
    assert target.read_text() == "whole" and list(tmp_path.iterdir()) == [target]
