"""scores.json / scores.md of several predictors on the same frames, and the frame scorer."""

import json

import numpy as np

from support.metrics_frames import human
from voxelkp_jax.data.frame import FrameRecord
from voxelkp_jax.evaluation.scoring import detection_recall, score_frames, write_scores
from voxelkp_jax.metrics import FramePrediction, KeypointMetrics


def _frame(frame_id, *humans):
    boxes, keypoints, visibility = (np.stack(a) for a in zip(*humans, strict=True))
    return FrameRecord.create(frame_id, np.zeros((1, 5)), boxes=boxes, keypoints=keypoints,
                              visibility=visibility)


def _prediction(frame_id, *humans):
    boxes, keypoints, visibility = (np.stack(a) for a in zip(*humans, strict=True))
    return FramePrediction(frame_id, boxes, np.ones(len(boxes)), keypoints, visibility)


def _results():
    """A "model" that finds 3 of 4 humans, 0.1 m off, and a perfect "baseline"."""
    people = [human(0, 0), human(5, 0), human(10, 0), human(0, 8)]
    frames = [_frame("f0", *people[:2]), _frame("f1", *people[2:])]
    found = {"f0": _prediction("f0", human(0, 0, offset=(0.1, 0, 0)),
                               human(5, 0, offset=(0, 0.1, 0))),
             "f1": _prediction("f1", human(10, 0, offset=(0, 0, 0.1)))}
    perfect = {f.frame_id: _prediction(f.frame_id, *p) for f, p in
               zip(frames, [people[:2], people[2:]], strict=True)}
    return {name: score_frames(frames, lambda f, p=predictions: p.get(f.frame_id),
                               KeypointMetrics())
            for name, predictions in (("model", found), ("baseline", perfect))}


def test_score_frames_counts_frames_and_matches():
    results = _results()
    model = results["model"]
    assert model["frames"] == 2 and model["frames_without_predictions"] == 0
    assert model["metrics"]["COUNT/MATCHED"] == 3 and model["metrics"]["COUNT/FALSE_NEGATIVES"] == 1
    np.testing.assert_allclose(model["metrics"]["MPJPE/ALL"], 0.1)
    assert detection_recall(model["metrics"]) == 0.75
    assert results["baseline"]["metrics"]["MPJPE/ALL"] < 1e-6
    empty = score_frames([_frame("f", human(0, 0))], lambda f: None, KeypointMetrics())
    assert empty["frames_without_predictions"] == 1 and np.isnan(empty["metrics"]["MPJPE/ALL"])
    assert np.isnan(detection_recall(KeypointMetrics().result()))


def test_write_scores_records_both_predictors(tmp_path):
    results = _results()
    results["baseline"]["metrics"]["MPJPE/ALL"] = 0.2   # a baseline to divide by
    markdown = write_scores(tmp_path / "eval", results, step=7)
    assert (tmp_path / "eval" / "scores.md").read_text() == markdown
    written = json.loads((tmp_path / "eval" / "scores.json").read_text())
    assert list(written) == ["model", "baseline"]
    model = written["model"]
    assert model["step"] == 7 and model["frames"] == 2 and model["recall"] == 0.75
    assert model["metrics"]["COUNT/MATCHED"] == 3
    assert model["table"][-1]["part"] == "ALL"
    np.testing.assert_allclose(model["table"][-1]["MPJPE"], 0.1)
    assert written["baseline"]["recall"] == 1.0
    assert markdown.startswith("Step 7.")
    assert "MPJPE/ALL model / baseline: 0.5000." in markdown
    summary = [line for line in markdown.splitlines() if line.startswith("| model")][0]
    assert [c.strip() for c in summary.split("|")[1:-1]][:5] == [
        "model", "0.1000", results["model"]["metrics"]["PEM/ALL"].__format__(".4f"),
        results["model"]["metrics"]["OKS/ALL AP"].__format__(".4f"), "0.7500"]
    assert "detection recall 0.7500" in markdown
