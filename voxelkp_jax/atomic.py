"""Atomic file writes: results, frames and indexes appear whole or not at all."""

import contextlib
import os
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
