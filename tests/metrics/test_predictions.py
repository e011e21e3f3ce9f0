"""Prediction files: round trip, and a clear error naming the file for every malformed one."""

import json

import numpy as np
import pytest

from voxelkp_jax.metrics import (
    FramePrediction,
    PredictionFileError,
    prediction_filename,
    read_prediction,
    read_prediction_dir,
    visibility_from_scores,
    write_prediction,
)


def _prediction(frame_id="seg_1", num=2, with_scores=True):
    rng = np.random.default_rng(0)
    score = rng.random((num, 14))
    boxes = np.c_[rng.normal(size=(num, 3)), np.ones((num, 3)), rng.normal(size=num)]
    return FramePrediction(frame_id, boxes, rng.random(num), rng.normal(size=(num, 14, 3)),
                           visibility_from_scores(score), score if with_scores else None)


def test_round_trip(tmp_path):
    for prediction in (_prediction(), _prediction(num=0), _prediction(with_scores=False)):
        path = tmp_path / prediction_filename(prediction.frame_id)
        write_prediction(path, prediction)
        back = read_prediction(path)
        assert back.frame_id == prediction.frame_id and len(back) == len(prediction)
        for field in ("boxes", "scores", "keypoints", "visibility"):
            np.testing.assert_array_equal(getattr(back, field), getattr(prediction, field))
        assert (back.visibility_score is None) == (prediction.visibility_score is None)


def test_visibility_threshold_recomputes_codes():
    prediction = _prediction()
    rethresholded = prediction.with_visibility_threshold(0.9)
    np.testing.assert_array_equal(rethresholded.visibility,
                                  np.where(prediction.visibility_score >= 0.9, 2, 0))
    with pytest.raises(ValueError, match="no visibility_score"):
        _prediction(with_scores=False).with_visibility_threshold(0.5)


def test_file_names_are_safe():
    assert prediction_filename("seg/1 2") == "seg%2F1%202.json"


def _write_raw(tmp_path, change):
    raw = json.loads(json.dumps({"frame_id": "f", "boxes": [[0, 0, 0, 1, 1, 1, 0]], "scores": [0.9],
                                 "keypoints": [[[0, 0, 0]] * 14], "visibility": [[2] * 14]}))
    change(raw)
    path = tmp_path / "f.json"
    path.write_text(raw if isinstance(raw, str) else json.dumps(raw))
    return path


@pytest.mark.parametrize("change,problem", [
    (lambda r: r.pop("scores"), "missing keys \\['scores'\\]"),
    (lambda r: r.update(extra=1), "unknown keys \\['extra'\\]"),
    (lambda r: r.update(boxes=[[0, 0, 0, 1, 1, 1]]), "boxes has shape \\[1, 6\\]"),
    (lambda r: r.update(keypoints=[[[0, 0, 0]] * 13]), "keypoints has shape \\[1, 13, 3\\]"),
    (lambda r: r.update(scores=[0.9, 0.8]), "scores has shape"),
    (lambda r: r["keypoints"][0].__setitem__(3, [float("nan"), 0, 0]), "NaN"),
    (lambda r: r["visibility"][0].__setitem__(0, 3), "visibility codes"),
    (lambda r: r.update(visibility_score=[[1.5] * 14]), "\\[0, 1\\]"),
    (lambda r: r["boxes"][0].__setitem__(3, 0), "positive"),
    (lambda r: r.update(frame_id=7), "frame_id"),
    (lambda r: r.update(boxes={"a": 1}), "boxes must be a list"),
    (lambda r: r.update(keypoints=[["x"] * 14]), "nested list of numbers"),
])
def test_malformed_files_name_the_file_and_the_problem(tmp_path, change, problem):
    path = _write_raw(tmp_path, change)
    with pytest.raises(PredictionFileError, match=problem) as error:
        read_prediction(path)
    assert str(path) in str(error.value)


def test_unreadable_files(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(PredictionFileError, match="bad.json: not valid JSON"):
        read_prediction(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(PredictionFileError, match="JSON object"):
        read_prediction(tmp_path / "list.json")
    with pytest.raises(PredictionFileError, match="no such prediction file"):
        read_prediction(tmp_path / "missing.json")


def test_folder_reader_rejects_duplicates_and_unknown_frames(tmp_path):
    write_prediction(tmp_path / "a.json", _prediction("f1"))
    write_prediction(tmp_path / "b.json", _prediction("f2"))
    assert sorted(read_prediction_dir(tmp_path)) == ["f1", "f2"]
    with pytest.raises(PredictionFileError, match="b.json: frame id 'f2' is not in the ground"):
        read_prediction_dir(tmp_path, known_frame_ids=["f1"])
    write_prediction(tmp_path / "c.json", _prediction("f1"))
    with pytest.raises(PredictionFileError, match="c.json: frame id 'f1' is also in .*a.json"):
        read_prediction_dir(tmp_path)
    with pytest.raises(PredictionFileError, match="no such prediction folder"):
        read_prediction_dir(tmp_path / "nowhere")


def test_writer_refuses_what_the_reader_would_reject(tmp_path):
    bad = _prediction()
    bad.keypoints[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_prediction(tmp_path / "x.json", bad)
    wrong = FramePrediction("f", np.zeros((1, 7)), np.ones(1), np.zeros((1, 14, 3)),
                            np.full((1, 14), 2))
    with pytest.raises(PredictionFileError, match="not written.*positive"):
        write_prediction(tmp_path / "y.json", wrong)
    assert not list(tmp_path.iterdir())
