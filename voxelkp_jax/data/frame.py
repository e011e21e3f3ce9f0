"""The frame record every data source produces, and its files on disk.

A frame is stored as one `.npz` file (read with `allow_pickle=False`); a dataset is a folder of
frames plus `index.json`, which lists the frame ids in order, the file of each, and where the data
came from. Files are written to a temporary name and renamed, so a crash never leaves a half-written
frame or index; a dataset is written into a hidden temporary frames folder, renamed once whole, and
the index is then swapped onto it, so a reader sees the old dataset or the new one, never a mix, and
a killed write leaves only hidden temporary names, never a folder that looks like a dataset.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import uuid
import zipfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from voxelkp_jax.atomic import atomic_path, write_text_atomic
from voxelkp_jax.keypoints import NUM_KEYPOINTS

CLASS_NAMES = ("human", "vehicle", "sign", "other")
HUMAN, VEHICLE, SIGN, OTHER = range(len(CLASS_NAMES))

INDEX_FILE = "index.json"
INDEX_VERSION = 1
# Each write's frames go to `frames-{12 hex digits}/` (before that layout: `frames/`).
FRAMES_FOLDER = re.compile(r"frames(-[0-9a-f]{12})?")
# What a write killed before it finished leaves: its frames folder before the rename, and the
# index's temporary file (`atomic.unique_sibling`). Only these names are removed unasked.
WRITE_LEFTOVER = re.compile(r"\.frames-[0-9a-f]{12}\.tmp|\.index\.json\.[0-9a-f]{32}\.tmp")


class FrameFileError(ValueError):
    """A frame or dataset file is missing, truncated, corrupt or of the wrong layout."""


class DatasetExistsError(FrameFileError):
    """The folder a dataset is to be written to already holds something."""


@dataclasses.dataclass(frozen=True)
class FrameRecord:
    """One LiDAR frame with its labels, in the vehicle frame (metres, radians).

    Attributes:
      frame_id: unique name of the frame, e.g. `"{segment}_{timestamp_micros}"`.
      points: [N, 5] float32, (x, y, z, intensity, elongation); intensity is raw (tanh comes later).
      boxes: [M, 7] float32, (cx, cy, cz, l, w, h, heading).
      box_class: [M] int32, index into `CLASS_NAMES` (Waymo pedestrians and cyclists are `HUMAN`).
      keypoints: [M, 14, 3] float32, Waymo laser order; a missing keypoint sits at its box centre.
      visibility: [M, 14] int8, 0 missing, 1 occluded, 2 visible.
      has_keypoints: [M] bool, whether the box carries keypoint labels at all.
    """

    frame_id: str
    points: np.ndarray
    boxes: np.ndarray
    box_class: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray
    has_keypoints: np.ndarray

    ARRAY_FIELDS = ("points", "boxes", "box_class", "keypoints", "visibility", "has_keypoints")
    DTYPES = {
        "points": np.float32, "boxes": np.float32, "box_class": np.int32,
        "keypoints": np.float32, "visibility": np.int8, "has_keypoints": np.bool_,
    }

    @classmethod
    def create(cls, frame_id: str, points, boxes=None, box_class=None, keypoints=None,
               visibility=None, has_keypoints=None) -> FrameRecord:
        """Builds a validated record, casting to the stored dtypes; missing labels mean no boxes."""
        boxes = np.zeros((0, 7)) if boxes is None else boxes
        m = np.shape(boxes)[0]
        if box_class is None:
            box_class = np.full((m,), HUMAN)
        if keypoints is None:
            keypoints = np.repeat(np.asarray(boxes, np.float32)[:, None, :3], NUM_KEYPOINTS, axis=1)
        if visibility is None:
            visibility = np.zeros((m, NUM_KEYPOINTS))
        if has_keypoints is None:
            has_keypoints = np.asarray(visibility).max(axis=-1, initial=0) > 0
        arrays = dict(points=points, boxes=boxes, box_class=box_class, keypoints=keypoints,
                      visibility=visibility, has_keypoints=has_keypoints)
        typed = {k: np.asarray(v).astype(cls.DTYPES[k], copy=False) for k, v in arrays.items()}
        record = cls(frame_id=str(frame_id), **typed)
        record.validate()
        return record

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_boxes(self) -> int:
        return int(self.boxes.shape[0])

    def replace(self, **changes) -> FrameRecord:
        """A copy with some fields changed, validated."""
        record = dataclasses.replace(self, **changes)
        record.validate()
        return record

    def select_boxes(self, keep: np.ndarray) -> FrameRecord:
        """Keeps the boxes (and their keypoint rows) where `keep` [M] bool is true."""
        keep = np.asarray(keep, bool)
        per_box = (k for k in self.ARRAY_FIELDS if k != "points")
        return self.replace(**{k: getattr(self, k)[keep] for k in per_box})

    def validate(self) -> None:
        """Raises ValueError naming the field when a shape, dtype or value is wrong."""
        where = f"frame {self.frame_id!r}"
        m = self.boxes.shape[0] if self.boxes.ndim == 2 else -1
        expected = {
            "points": (None, 5), "boxes": (None, 7), "box_class": (m,),
            "keypoints": (m, NUM_KEYPOINTS, 3), "visibility": (m, NUM_KEYPOINTS),
            "has_keypoints": (m,),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.dtype != self.DTYPES[name]:
                raise ValueError(f"{where}: {name} must be a {np.dtype(self.DTYPES[name])} array, "
                                 f"got {type(value).__name__} {getattr(value, 'dtype', '')}")
            if value.ndim != len(shape) or any(
                    s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
                want = "[" + ", ".join("N" if s is None else str(s) for s in shape) + "]"
                raise ValueError(f"{where}: {name} has shape {list(value.shape)}, expected {want}")
        for name in ("points", "boxes", "keypoints"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{where}: {name} holds NaN or infinite values; drop or fix those "
                                 "rows")
        if np.any((self.visibility < 0) | (self.visibility > 2)):
            raise ValueError(f"{where}: visibility values must be 0 (missing), 1 (occluded) or 2 "
                             "(visible)")
        if np.any((self.box_class < 0) | (self.box_class >= len(CLASS_NAMES))):
            raise ValueError(f"{where}: box_class must index CLASS_NAMES {CLASS_NAMES}")
        if np.any(self.boxes[:, 3:6] <= 0):
            raise ValueError(f"{where}: box sizes (l, w, h) must be positive")

    def save(self, path: str | os.PathLike) -> None:
        """Writes the record to `path` (.npz) atomically."""
        arrays = {k: getattr(self, k) for k in self.ARRAY_FIELDS}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, frame_id=np.array(self.frame_id), **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> FrameRecord:
        """Reads a record written by `save`; raises FrameFileError naming the file on any
        problem."""
        path = Path(path)
        if not path.is_file():
            raise FrameFileError(f"{path}: no such frame file")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in ("frame_id", *cls.ARRAY_FIELDS) if k not in data.files]
                if missing:
                    raise FrameFileError(f"{path}: not a frame file, missing arrays {missing}")
                fields = {k: data[k] for k in cls.ARRAY_FIELDS}
                frame_id = str(data["frame_id"])
        except FrameFileError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
            raise FrameFileError(f"{path}: corrupt or truncated frame file ({e}); "
                                 "rewrite it") from e
        try:
            return cls.create(frame_id, **fields)
        except ValueError as e:
            raise FrameFileError(f"{path}: {e}") from e


class Dataset:
    """A folder of frame files with an `index.json`; indexable by position, in index order."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        index_path = self.root / INDEX_FILE
        if not index_path.is_file():
            raise FrameFileError(f"{index_path}: no dataset index; is {self.root} a dataset folder "
                                 "(written by experiments.make_synthetic or the Waymo converter)?")
        try:
            index = json.loads(index_path.read_text())
            self.frame_ids: list[str] = list(index["frame_ids"])
            self.files: list[str] = list(index["files"])
            self.info: dict[str, Any] = dict(index.get("info", {}))
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise FrameFileError(f"{index_path}: corrupt dataset index ({e})") from e
        if len(self.frame_ids) != len(self.files):
            raise FrameFileError(f"{index_path}: {len(self.frame_ids)} frame ids but "
                                 f"{len(self.files)} files; write the dataset again")

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, i: int) -> FrameRecord:
        """The frame at position `i`; raises FrameFileError if its file holds another frame."""
        path = self.root / self.files[i]
        frame = FrameRecord.load(path)
        if frame.frame_id != self.frame_ids[i]:
            raise FrameFileError(f"{path}: holds frame {frame.frame_id!r}, but "
                                 f"{self.root / INDEX_FILE} lists {self.frame_ids[i]!r} at "
                                 f"position {i}; the dataset was changed by hand or by another "
                                 "program, write it again")
        return frame

    def __iter__(self) -> Iterator[FrameRecord]:
        return (self[i] for i in range(len(self)))

    def path_of(self, frame_id: str) -> Path:
        return self.root / self.files[self.frame_ids.index(frame_id)]


def check_dataset_target(root: str | os.PathLike, overwrite: bool = False) -> None:
    """Raises DatasetExistsError unless `root` is missing or empty (a killed write's leftovers
    aside), or `overwrite`: a dataset writer never replaces what it was not asked to."""
    root = Path(root)
    if overwrite or not root.is_dir():
        return
    held = sorted(name for name in os.listdir(root) if not WRITE_LEFTOVER.fullmatch(name))
    if not held:
        return
    shown = ", ".join(held[:4]) + (f" and {len(held) - 4} more" if len(held) > 4 else "")
    try:
        dataset = Dataset(root)
        source = dataset.info.get("source", "unknown")
        shown = f"a dataset of {len(dataset)} frames from {source!r} ({shown})"
    except FrameFileError:
        pass
    raise DatasetExistsError(f"{root} already holds {shown}; write to a new or empty folder, or "
                             "pass --overwrite to replace its dataset")


def write_dataset(root: str | os.PathLike, frames: Iterable[FrameRecord],
                  info: Mapping[str, Any] | None = None, overwrite: bool = False) -> Dataset:
    """Writes frames as `root/frames-{hex}/{i:06d}.npz`, then the index; returns the opened dataset.

    `root` must be missing or empty (see `check_dataset_target`), unless `overwrite`: then the new
    dataset replaces the one there, and files that are not the old dataset's are kept. The new
    frames go to a hidden folder of their own, renamed once all are written, and only the (atomic)
    replacement of `index.json` switches readers to them; the old frames are removed afterwards.
    So a reader sees the old dataset or the new one, never a mix, an interrupted write leaves the
    old dataset whole (or, in an empty folder, no dataset), and a shorter rewrite leaves no stale
    frames; a failed write into a folder it made removes that folder. A `Dataset` opened before a
    rewrite finds its frames gone (FrameFileError): open it again. One writer per folder at a time.
    """
    root = Path(root)
    check_dataset_target(root, overwrite)
    made_root = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    for leftover in os.listdir(root):
        if WRITE_LEFTOVER.fullmatch(leftover):
            path = root / leftover
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
    previous = _listed_frame_folders(root)
    key = uuid.uuid4().hex[:12]
    folder, writing = f"frames-{key}", root / f".frames-{key}.tmp"
    writing.mkdir()
    try:
        frame_ids, seen = [], set()
        for i, frame in enumerate(frames):
            if frame.frame_id in seen:
                raise ValueError(f"duplicate frame id {frame.frame_id!r}; frame ids must be unique")
            seen.add(frame.frame_id)
            frame.save(writing / f"{i:06d}.npz")
            frame_ids.append(frame.frame_id)
        writing.rename(root / folder)
        index = {"version": INDEX_VERSION, "frame_ids": frame_ids,
                 "files": [f"{folder}/{i:06d}.npz" for i in range(len(frame_ids))],
                 "info": dict(info or {})}
        write_text_atomic(root / INDEX_FILE, json.dumps(index, indent=1))
    except BaseException:
        shutil.rmtree(writing, ignore_errors=True)
        shutil.rmtree(root / folder, ignore_errors=True)
        if made_root and not any(root.iterdir()):
            root.rmdir()
        raise
    for old in previous - {folder}:
        shutil.rmtree(root / old, ignore_errors=True)
    return Dataset(root)


def _listed_frame_folders(root: Path) -> set[str]:
    """The frames folders (`FRAMES_FOLDER` names) under `root` that its index lists."""
    try:
        names = {Path(f).parts[0] for f in Dataset(root).files if len(Path(f).parts) == 2}
    except FrameFileError:
        return set()
    return {n for n in names if FRAMES_FOLDER.fullmatch(n) and (root / n).is_dir()}
