"""Ground-truth sampling: a database of labelled humans cut from training frames, pasted into
others.

Build the database from the TRAINING split only (pasting validation humans into training frames
would leak them). An entry is one human with keypoints: the points inside its box, the box, its
keypoints and visibility, all in the vehicle frame of the frame it came from. A pasted human goes
back exactly where it was cut, so its points keep the look the sensor gave them at that range and
angle.

On disk the database is one `.npz` (no pickle): entries' points back to back plus offsets.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from voxelkp_jax.atomic import atomic_path
from voxelkp_jax.boxes import bev_overlap, points_in_boxes
from voxelkp_jax.data.frame import HUMAN, FrameFileError, FrameRecord
from voxelkp_jax.keypoints import NUM_KEYPOINTS

FORMAT = "voxelkp_gt_database"
VERSION = 1


@dataclasses.dataclass(frozen=True)
class GTDatabase:
    """E labelled humans.

    Attributes:
      points: [P, 5] float32, every entry's points back to back.
      offsets: [E + 1] int64, entry e owns `points[offsets[e]:offsets[e + 1]]`.
      boxes: [E, 7] float32.
      keypoints: [E, 14, 3] float32.
      visibility: [E, 14] int8.
      frame_ids: [E] str, the frame each entry was cut from.
    """

    points: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray
    frame_ids: np.ndarray

    def __post_init__(self):
        e = len(self.boxes)
        if self.points.ndim != 2 or self.points.shape[1] != 5:
            raise ValueError(f"GTDatabase points must be [P, 5], got {list(self.points.shape)}")
        expected = {"offsets": (e + 1,), "boxes": (e, 7), "keypoints": (e, NUM_KEYPOINTS, 3),
                    "visibility": (e, NUM_KEYPOINTS), "frame_ids": (e,)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"GTDatabase {name} has shape {list(getattr(self, name).shape)}, "
                                 f"expected {list(shape)} for {e} entries")
        offsets = self.offsets
        if offsets[0] != 0 or offsets[-1] != len(self.points) or np.any(np.diff(offsets) < 0):
            raise ValueError("GTDatabase offsets must rise from 0 to the number of points")

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def num_points(self) -> np.ndarray:
        """[E] int, points per entry."""
        return np.diff(self.offsets)

    def entry_points(self, e: int) -> np.ndarray:
        """[n_e, 5] float32, the points of entry `e`."""
        return self.points[self.offsets[e]:self.offsets[e + 1]]

    def save(self, path: str | os.PathLike) -> None:
        """Writes the database to `path` (.npz) atomically."""
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, format=np.array(FORMAT), version=np.array(VERSION),
                         **{k.name: getattr(self, k.name) for k in dataclasses.fields(self)})

    @classmethod
    def load(cls, path: str | os.PathLike) -> GTDatabase:
        """Reads a database written by `save`; a problem raises FrameFileError naming the file."""
        path = Path(path)
        if not path.is_file():
            raise FrameFileError(f"{path}: no such ground-truth database; build one with "
                                 "build_gt_database(training_frames).save(path)")
        names = [k.name for k in dataclasses.fields(cls)]
        try:
            with np.load(path, allow_pickle=False) as data:
                if "format" not in data.files or str(data["format"]) != FORMAT:
                    raise FrameFileError(f"{path}: not a ground-truth database file")
                if int(data["version"]) != VERSION:
                    raise FrameFileError(f"{path}: database version {int(data['version'])}, "
                                         f"this code reads version {VERSION}; rebuild it")
                arrays = {k: data[k] for k in names}
            return cls(**arrays)
        except FrameFileError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
            raise FrameFileError(f"{path}: corrupt or truncated ground-truth database ({e}); "
                                 "rebuild it") from e


def build_gt_database(frames: Iterable[FrameRecord]) -> GTDatabase:
    """Cuts every human with keypoints (and its points) out of `frames`, in frame and box order.

    Reads every frame of `frames`: given an `OnTheFlyFrames` source it generates them all (100k
    procedural frames: about 9 hours), so pass a slice, `itertools.islice(source, 2000)`.
    """
    points, counts, boxes, keypoints, visibility, frame_ids = [], [], [], [], [], []
    for frame in frames:
        labelled = np.flatnonzero((frame.box_class == HUMAN) & frame.has_keypoints)
        inside = points_in_boxes(frame.points[:, :3], frame.boxes[labelled])
        for column in range(len(labelled)):
            points.append(frame.points[inside[:, column]])
            counts.append(int(inside[:, column].sum()))
        boxes.append(frame.boxes[labelled])
        keypoints.append(frame.keypoints[labelled])
        visibility.append(frame.visibility[labelled])
        frame_ids += [frame.frame_id] * len(labelled)
    return GTDatabase(
        points=np.concatenate([np.zeros((0, 5), np.float32), *points]),
        offsets=np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64),
        boxes=np.concatenate([np.zeros((0, 7), np.float32), *boxes]),
        keypoints=np.concatenate([np.zeros((0, NUM_KEYPOINTS, 3), np.float32), *keypoints]),
        visibility=np.concatenate([np.zeros((0, NUM_KEYPOINTS), np.int8), *visibility]),
        frame_ids=np.array(frame_ids, dtype=str).reshape(-1))


@dataclasses.dataclass(frozen=True)
class GroundTruthSampler:
    """Pastes up to `max_objects` database humans with at least `min_points` points into a frame.

    Candidates are drawn without repeats; one whose BEV (rotated) box overlaps a box of the frame
    (any class) or an already-accepted candidate is rejected, so a frame gets at most `max_objects`.
    Scene points inside accepted boxes are removed before the humans' points are added. Use as a
    transform: `sampler(frame, rng) -> frame`.
    """

    database: GTDatabase
    max_objects: int = 10
    min_points: int = 5

    def __call__(self, frame: FrameRecord, rng: np.random.Generator) -> FrameRecord:
        eligible = np.flatnonzero(self.database.num_points >= self.min_points)
        count = min(self.max_objects, len(eligible))
        if count == 0:
            return frame
        chosen = rng.choice(eligible, count, replace=False)
        candidates = self.database.boxes[chosen]
        free = ~bev_overlap(candidates, frame.boxes).any(axis=1)
        mutual = bev_overlap(candidates, candidates)
        accepted: list[int] = []
        for i in np.flatnonzero(free):
            if not mutual[i, accepted].any():
                accepted.append(int(i))
        if not accepted:
            return frame
        entries = chosen[accepted]
        pasted = self.database.boxes[entries]
        covered = points_in_boxes(frame.points[:, :3], pasted).any(axis=1)
        n = len(entries)
        return frame.replace(
            points=np.concatenate([frame.points[~covered],
                                   *map(self.database.entry_points, entries)]),
            boxes=np.concatenate([frame.boxes, pasted]),
            box_class=np.concatenate([frame.box_class, np.full(n, HUMAN, np.int32)]),
            keypoints=np.concatenate([frame.keypoints, self.database.keypoints[entries]]),
            visibility=np.concatenate([frame.visibility, self.database.visibility[entries]]),
            has_keypoints=np.concatenate([frame.has_keypoints, np.ones(n, bool)]))
