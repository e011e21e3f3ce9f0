"""Point clouds from files, as `experiments.predict` reads them: `.npy` / `.npz` arrays, KITTI-style
`.bin`, project frame files, and folders of them (or a dataset folder with `index.json`).

Points are in the vehicle frame, metres, one row per point: x, y, z and optionally intensity and
elongation ([n, 3..5] floats); missing feature columns are filled with zeros. An `.npz` is a frame
file when it holds the frame arrays (`voxelkp_jax.data.frame`), else it must hold one array (or one
named `points`). A `.bin` is raw little-endian float32 rows of 4 (KITTI: x, y, z, reflectance) or
5 columns. Rows holding NaN or infinite values, or values beyond float32's range, are dropped and
counted. Every problem is a `CloudFileError` naming the file and what to do.
"""

from __future__ import annotations

import dataclasses
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from voxelkp_jax.data.frame import INDEX_FILE, Dataset, FrameRecord
from voxelkp_jax.sparse.voxelize import POINT_CHANNELS

SUFFIXES = (".npy", ".npz", ".bin")
MIN_COLUMNS = 3
COLUMN_NAMES = ("x", "y", "z", "intensity", "elongation")
HEADERS = {".npy": np.lib.format.MAGIC_PREFIX, ".npz": (b"PK\x03\x04", b"PK\x05\x06")}
WRITERS = {".npy": "numpy.save", ".npz": "numpy.savez"}


class CloudFileError(ValueError):
    """A point-cloud input is missing, unreadable, truncated or of the wrong shape or dtype."""


@dataclasses.dataclass(frozen=True)
class Cloud:
    """One input: the frame (its labels if it came from a frame file, none otherwise) with its
    finite points widened to [n, 5], the rows dropped for NaN or infinite values and the feature
    columns that were filled with zeros."""

    source: str
    frame: FrameRecord
    nonfinite_rows: int
    filled_columns: tuple[str, ...]


def input_paths(path: Path) -> list[Path]:
    """The files of an input: the file itself, or a folder's `SUFFIXES` files in name order."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise CloudFileError(f"{path}: no such file or folder")
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix in SUFFIXES)
    if not files:
        raise CloudFileError(f"{path}: no {', '.join(SUFFIXES)} files in this folder; give a "
                             "point-cloud file or a folder of them")
    return files


def read_clouds(path: str | Path, bin_columns: int = 4) -> Iterator[Cloud]:
    """Every cloud of `path` (a file, a folder of files, or a dataset folder; at least one),
    read when reached."""
    path = Path(path)
    if path.is_dir() and (path / INDEX_FILE).is_file():
        dataset = Dataset(path)
        if not len(dataset):
            raise CloudFileError(f"{path}: the dataset holds no frames")
        for i in range(len(dataset)):
            yield Cloud(str(dataset.path_of(dataset.frame_ids[i])), dataset[i], 0, ())
        return
    for file in input_paths(path):
        yield read_cloud(file, bin_columns)


def read_cloud(path: Path, bin_columns: int = 4) -> Cloud:
    """One file as a `Cloud`; its frame id is the frame file's, or the file name's stem."""
    if path.suffix not in SUFFIXES:
        raise CloudFileError(f"{path}: not a point-cloud file; give {', '.join(SUFFIXES)} or a "
                             "folder of them")
    if path.suffix == ".bin":
        points = _read_bin(path, bin_columns)
    else:
        points = _read_array(path)
        if isinstance(points, FrameRecord):
            return Cloud(str(path), points, 0, ())
    points, nonfinite, filled = _checked(path, points)
    return Cloud(str(path), FrameRecord.create(path.stem, points), nonfinite, filled)


def _read_bin(path: Path, columns: int) -> np.ndarray:
    size = path.stat().st_size
    row_bytes = 4 * columns
    if size % row_bytes:
        raise CloudFileError(f"{path}: {size} bytes is not a whole number of float32 rows of "
                             f"{columns} columns (truncated, or another layout); check "
                             "--bin-columns")
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)


def _read_array(path: Path) -> np.ndarray | FrameRecord:
    with path.open("rb") as file:
        head = file.read(len(np.lib.format.MAGIC_PREFIX))
    if not head.startswith(HEADERS[path.suffix]):
        # numpy would try the file as a pickle, and advise allowing that.
        raise CloudFileError(f"{path} is not a valid {path.suffix} point cloud (no {path.suffix} "
                             f"header: not written by {WRITERS[path.suffix]}); write it with "
                             f"{WRITERS[path.suffix]}")
    try:
        if path.suffix == ".npy":
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as data:
            names = data.files
            array = None
            if "frame_id" not in names and ("points" in names or len(names) == 1):
                array = data["points" if "points" in names else names[0]]
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise CloudFileError(f"{path} is not a valid {path.suffix} point cloud: unreadable or "
                             f"truncated ({' '.join(str(e).split())}); write it again") from e
    if "frame_id" in names:
        return FrameRecord.load(path)
    if array is None:
        raise CloudFileError(f"{path}: holds arrays {names}; an .npz cloud holds one array, or "
                             "one named 'points'")
    return array


def _checked(path: Path, points: np.ndarray) -> tuple[np.ndarray, int, tuple[str, ...]]:
    """(finite rows of points [n, 3..5] widened to [k, 5] float32, rows dropped for NaN or
    infinite values, feature columns filled with zeros); a wrong dtype or shape, an empty cloud
    or one without a finite row raises. A float64 value beyond float32's range counts as
    infinite: it is one in float32."""
    if not np.issubdtype(points.dtype, np.floating):
        raise CloudFileError(f"{path}: points have dtype {points.dtype}; store them as float32 "
                             "(x, y, z in metres)")
    if points.ndim != 2 or not MIN_COLUMNS <= points.shape[1] <= POINT_CHANNELS:
        raise CloudFileError(f"{path}: points have shape {list(points.shape)}; expected [n, 3..5] "
                             f"({', '.join(COLUMN_NAMES)})")
    if len(points) == 0:
        raise CloudFileError(f"{path}: the cloud is empty; give at least one point")
    with np.errstate(over="ignore"):
        points = points.astype(np.float32)
    finite = np.all(np.isfinite(points), axis=1)
    if not finite.any():
        raise CloudFileError(f"{path}: every one of its {len(points)} rows holds NaN or "
                             "infinite values (or values beyond float32's range)")
    widened = np.zeros((int(finite.sum()), POINT_CHANNELS), np.float32)
    widened[:, :points.shape[1]] = points[finite]
    return widened, int(np.sum(~finite)), COLUMN_NAMES[points.shape[1]:]
