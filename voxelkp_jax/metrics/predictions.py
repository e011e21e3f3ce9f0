"""The prediction file: one JSON object per frame, what `experiments.predict` writes and
`experiments.score` reads.

```
{"frame_id": "seg_123",
 "boxes": [[cx, cy, cz, l, w, h, heading], ...],      K boxes, metres and radians, vehicle frame
 "scores": [s, ...],                                   K detection scores
 "keypoints": [[[x, y, z] * N], ...],                  K x N keypoints (N = 14, Waymo laser order)
 "visibility": [[v * N], ...],                         K x N codes: 0 missing, 1 occluded, 2 visible
 "visibility_score": [[p * N], ...]}                   optional, K x N scores in [0, 1]
```
The metrics use the codes; the optional scores let a scorer re-threshold (`visibility_from_scores`).

Every writer of a folder of them (`experiments.eval`, `experiments.predict`, the trainer's
validation) goes through `PredictionFolder`, so each frame gets its own file.
"""

import dataclasses
import json
import os
import urllib.parse
from pathlib import Path

import numpy as np

from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.keypoints import NUM_KEYPOINTS

REQUIRED_KEYS = ("frame_id", "boxes", "scores", "keypoints", "visibility")
OPTIONAL_KEYS = ("visibility_score",)
VISIBILITY_THRESHOLD = 0.5
SUMMARY_FILE = "summary.json"  # what experiments.predict writes beside its prediction files


class PredictionFileError(ValueError):
    """A prediction file is missing, unreadable or malformed; the message names file and problem."""


@dataclasses.dataclass(frozen=True)
class FramePrediction:
    """The humans predicted in one frame.

    Attributes:
      frame_id: the frame record's id.
      boxes: [K, 7] float64, (cx, cy, cz, l, w, h, heading).
      scores: [K] float64.
      keypoints: [K, N, 3] float64.
      visibility: [K, N] int8 codes 0/1/2.
      visibility_score: [K, N] float64 in [0, 1], or None.
    """

    frame_id: str
    boxes: np.ndarray
    scores: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray
    visibility_score: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def with_visibility_threshold(self, threshold: float) -> "FramePrediction":
        """A copy with codes from the visibility scores (2 where score >= threshold, else 0)."""
        if self.visibility_score is None:
            raise ValueError(f"frame {self.frame_id!r}: no visibility_score to threshold")
        codes = visibility_from_scores(self.visibility_score, threshold)
        return dataclasses.replace(self, visibility=codes)


def visibility_from_scores(scores, threshold: float = VISIBILITY_THRESHOLD) -> np.ndarray:
    """Visibility codes from scores: 2 (visible) where score >= threshold, else 0 (missing)."""
    return np.where(np.asarray(scores) >= threshold, 2, 0).astype(np.int8)


def prediction_filename(frame_id: str) -> str:
    """The file name of the frame's predictions: the id with every character outside
    `A-Za-z0-9._~-` percent-encoded (its UTF-8 bytes as `%XX`, `%` itself too), so distinct ids
    give distinct names (`p/q` -> `p%2Fq.json`, `p_q` -> `p_q.json`); the id `summary` (in any
    case) has its first letter encoded too (`%73ummary.json`), as `SUMMARY_FILE` is no
    prediction file. The reader goes by the id inside, not the name."""
    stem = urllib.parse.quote(frame_id, safe="")
    if f"{stem}.json".casefold() == SUMMARY_FILE:
        stem = f"%{ord(stem[0]):02X}{stem[1:]}"
    return f"{stem}.json"


class PredictionFolder:
    """Writes the prediction files of one folder, one per frame (`prediction_filename`).

    A second frame whose file would be an earlier one's is refused in one line naming both
    frames: the same id twice, or ids that differ only in case, which would share one file on a
    case-insensitive file system (macOS, Windows) and so on a copy of the folder there.
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self._written: dict[str, tuple[str, str | None]] = {}  # case-folded name -> id, source

    def write(self, prediction: "FramePrediction", source: str | None = None) -> Path:
        """Writes `prediction` (`write_prediction`) and returns its path; `source`, the input it
        came from, is named if a later frame clashes with it."""
        name = prediction_filename(prediction.frame_id)
        path = self.folder / name
        if name.casefold() in self._written:
            first_id, first_source = self._written[name.casefold()]
            raise PredictionFileError(
                f"frame {prediction.frame_id!r}{_of(source)} and frame {first_id!r}"
                f"{_of(first_source)} would share the prediction file {path}; give every frame "
                "its own id (ids differing only in case count as one)")
        self._written[name.casefold()] = (prediction.frame_id, source)
        write_prediction(path, prediction)
        return path


def _of(source: str | None) -> str:
    return "" if source is None else f" of {source}"


def _validated(where: str, raw: dict, num_keypoints: int) -> FramePrediction:
    def fail(problem: str):
        raise PredictionFileError(f"{where}: {problem}")

    if not isinstance(raw, dict):
        fail(f"top level must be a JSON object, got {type(raw).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in raw]
    if missing:
        fail(f"missing keys {missing} (a prediction file needs {list(REQUIRED_KEYS)})")
    unknown = sorted(set(raw) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        fail(f"unknown keys {unknown}")
    if not isinstance(raw["frame_id"], str) or not raw["frame_id"]:
        fail("frame_id must be a non-empty string")
    if not isinstance(raw["boxes"], list):
        fail("boxes must be a list of [cx, cy, cz, l, w, h, heading] rows")
    num = len(raw["boxes"])
    shapes = {"boxes": (num, 7), "scores": (num,), "keypoints": (num, num_keypoints, 3),
              "visibility": (num, num_keypoints), "visibility_score": (num, num_keypoints)}
    arrays = {}
    for key, shape in shapes.items():
        if key not in raw:
            continue
        try:
            value = np.asarray(raw[key], np.float64)
        except (ValueError, TypeError):
            fail(f"{key} must be a nested list of numbers of shape {list(shape)}")
        if num == 0 and value.size == 0:
            value = value.reshape(shape)
        if value.shape != shape:
            fail(f"{key} has shape {list(value.shape)}, expected {list(shape)} (K = {num} boxes, "
                 f"N = {num_keypoints} keypoints)")
        if not np.isfinite(value).all():
            fail(f"{key} holds NaN or infinite values")
        arrays[key] = value
    if np.any(arrays["boxes"][:, 3:6] <= 0):
        fail("box sizes (l, w, h) must be positive")
    if not np.isin(arrays["visibility"], (0, 1, 2)).all():
        fail("visibility codes must be 0 (missing), 1 (occluded) or 2 (visible)")
    score = arrays.get("visibility_score")
    if score is not None and np.any((score < 0) | (score > 1)):
        fail("visibility_score values must lie in [0, 1]")
    return FramePrediction(raw["frame_id"], arrays["boxes"], arrays["scores"], arrays["keypoints"],
                           arrays["visibility"].astype(np.int8), score)


def prediction_from_dict(raw, num_keypoints: int = NUM_KEYPOINTS,
                         where: str = "prediction") -> FramePrediction:
    """Validates a decoded prediction object; raises PredictionFileError naming `where` and what."""
    return _validated(where, raw, num_keypoints)


def read_prediction(path: str | os.PathLike, num_keypoints: int = NUM_KEYPOINTS) -> FramePrediction:
    """Reads and validates one prediction file."""
    path = Path(path)
    if not path.is_file():
        raise PredictionFileError(f"{path}: no such prediction file")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PredictionFileError(f"{path}: not valid JSON ({e}); rewrite it") from e
    return _validated(str(path), raw, num_keypoints)


def read_prediction_dir(directory: str | os.PathLike, num_keypoints: int = NUM_KEYPOINTS,
                        known_frame_ids=None) -> dict[str, FramePrediction]:
    """Reads every `*.json` file of a folder but `SUMMARY_FILE`, keyed by frame id.

    A folder without any is an error (every writer writes a file for each frame, with or without
    humans), duplicate frame ids are, and so is a frame id outside `known_frame_ids` when that
    is given.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise PredictionFileError(f"{directory}: no such prediction folder")
    files = sorted(p for p in directory.glob("*.json") if p.name != SUMMARY_FILE)
    if not files:
        raise PredictionFileError(f"{directory}: holds no prediction files (*.json); give the "
                                  "folder that experiments.eval, experiments.predict or the "
                                  "trainer wrote")
    known = None if known_frame_ids is None else set(known_frame_ids)
    predictions, source = {}, {}
    for path in files:
        prediction = read_prediction(path, num_keypoints)
        if known is not None and prediction.frame_id not in known:
            raise PredictionFileError(f"{path}: frame id {prediction.frame_id!r} is not in the "
                                      "ground truth")
        if prediction.frame_id in predictions:
            raise PredictionFileError(f"{path}: frame id {prediction.frame_id!r} is also in "
                                      f"{source[prediction.frame_id]}; keep one file per frame")
        predictions[prediction.frame_id] = prediction
        source[prediction.frame_id] = path
    return predictions


def _finite_list(name: str, value) -> list:
    array = np.asarray(value, np.float64)
    if not np.isfinite(array).all():
        raise ValueError(f"{name} holds NaN or infinite values; a prediction file cannot hold them")
    return array.tolist()


def write_prediction(path: str | os.PathLike, prediction: FramePrediction) -> None:
    """Writes `prediction` to `path` as JSON, atomically; refuses what the reader would reject."""
    raw = {
        "frame_id": prediction.frame_id,
        "boxes": _finite_list("boxes", prediction.boxes),
        "scores": _finite_list("scores", prediction.scores),
        "keypoints": _finite_list("keypoints", prediction.keypoints),
        "visibility": np.asarray(prediction.visibility).astype(int).tolist(),
    }
    if prediction.visibility_score is not None:
        raw["visibility_score"] = _finite_list("visibility_score", prediction.visibility_score)
    shape = np.shape(prediction.keypoints)
    num_keypoints = int(shape[1]) if len(shape) == 3 else 0
    prediction_from_dict(raw, num_keypoints, where=f"{path} (not written)")
    write_text_atomic(path, json.dumps(raw, allow_nan=False))
