"""Atomic writes: files (results, frames, indexes) and folders (result and prediction folders)
appear whole or not at all."""

import contextlib
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yields a temporary path beside `path`; renames it onto `path` only if the block succeeds.

    Use for every file a crash must not leave half-written: write to the yielded path, and the
    rename (atomic on POSIX within one file system) publishes it. The file's data reaches the disk
    before the rename and the rename before this returns (both fsynced), so a power cut leaves the
    old file or the whole new one, never an empty one. On an exception the temporary file is
    removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = unique_sibling(path, "tmp")
    # Created as a plain open() would (0666 less the umask): tempfile.mkstemp's 0600 would survive
    # the rename and hide the file from other users.
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        yield tmp
        _fsync(tmp, os.O_RDONLY)
        os.replace(tmp, path)
        _fsync(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _fsync(path: str | os.PathLike, flags: int) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def unique_sibling(path: Path, suffix: str) -> str:
    """A hidden name beside `path` that nothing else uses: `.{name}.{random hex}.{suffix}`."""
    return str(path.parent / f".{path.name}.{uuid.uuid4().hex}.{suffix}")


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Writes `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a new empty hidden folder beside `path` to write a result into; when the block
    succeeds, it takes the place of `path` (an earlier folder there is renamed aside first and
    removed after), and on an exception it is removed. So `path` is either the earlier result or
    the complete new one, never half-written, and nothing is deleted before the new one is
    complete (a crash between the two renames leaves the earlier one as `.<name>.<hex>.old`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(unique_sibling(path, "tmp"))
    tmp.mkdir()
    try:
        yield tmp
        old = Path(unique_sibling(path, "old"))
        if path.exists():
            os.rename(path, old)
        os.rename(tmp, path)
        if old.exists():
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
