"""`python -m experiments.score` end to end on a tiny dataset written with `write_dataset`."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import score
from experiments.configs import default
from support.metrics_frames import human, poses
from voxelkp_jax.data.frame import VEHICLE, FrameFileError, FrameRecord, write_dataset
from voxelkp_jax.metrics import (
    FramePrediction,
    KeypointMetrics,
    Poses,
    PredictionFileError,
    prediction_filename,
    write_prediction,
)
from voxelkp_jax.train import run_dir

ROOT = Path(__file__).resolve().parents[2]


def _frame(frame_id, humans, vehicle=False):
    gt = poses(*humans)
    boxes, keypoints, visibility = gt.boxes, gt.keypoints, gt.visibility
    box_class = np.zeros(len(gt))
    if vehicle:
        boxes = np.r_[boxes, [[0.0, 0, 0.9, 4, 2, 1.5, 0]]]
        keypoints = np.r_[keypoints, np.zeros((1, 14, 3))]
        visibility = np.r_[visibility, np.zeros((1, 14))]
        box_class = np.r_[box_class, VEHICLE]
    return FrameRecord.create(frame_id, np.zeros((3, 5)), boxes, box_class, keypoints, visibility)


def _write_prediction(folder, frame_id, humans):
    pr = poses(*humans)
    write_prediction(folder / prediction_filename(frame_id),
                     FramePrediction(frame_id, pr.boxes, np.ones(len(pr)), pr.keypoints,
                                     pr.visibility, np.where(pr.visibility == 2, 0.9, 0.1)))
    return pr


@pytest.fixture
def tiny(tmp_path):
    """Frame a: a match and a missed human (plus a vehicle, not ground truth); b: a match and a
    false positive; c: no prediction file."""
    gt = {"a": [human(0, 0), human(4, 0)], "b": [human(0, 3)], "c": [human(1, 1)]}
    write_dataset(tmp_path / "gt", [_frame(fid, h, vehicle=fid == "a") for fid, h in gt.items()])
    (tmp_path / "pred").mkdir()
    folder = tmp_path / "pred"
    pr = {"a": _write_prediction(folder, "a", [human(0, 0, offset=(0.04, 0, 0))]),
          "b": _write_prediction(folder, "b", [human(0, 3, offset=(0, 0.12, 0)), human(-6, 0)])}
    expected = KeypointMetrics()
    for fid, humans in gt.items():
        stored = poses(*humans)  # as the frame files hold it: float32
        stored = Poses.create(stored.boxes.astype(np.float32), stored.keypoints.astype(np.float32),
                              stored.visibility)
        expected.update(stored, pr.get(fid, poses()))
    return tmp_path, expected.result()


def test_scores_a_tiny_dataset(tiny):
    tmp_path, expected = tiny
    result = score.main(["--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                         "--out", str(tmp_path / "out")])
    assert result["frames"] == 3 and result["frames_without_predictions"] == 1
    assert result["metrics"] == expected
    counts = [expected[f"COUNT/{k}"] for k in ("MATCHED", "FALSE_NEGATIVES", "FALSE_POSITIVES")]
    assert counts == [2, 2, 1]
    written = json.loads((tmp_path / "out" / "scores.json").read_text())
    assert written["metrics"]["PEM/ALL"] == pytest.approx(expected["PEM/ALL"])
    assert [row["part"] for row in written["table"]][-1] == "ALL"
    markdown = (tmp_path / "out" / "scores.md").read_text()
    assert re.search(r"^\| ALL +\|", markdown, re.M) and "Matcher: `mean_error`" in markdown
    assert "1 without predictions" in markdown


def test_box_iou_matcher_and_visibility_threshold(tiny, capsys):
    tmp_path, _ = tiny
    result = score.main(["--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                         "--config.eval.matcher=box_iou", "--visibility-threshold", "0.95",
                         "--json", str(tmp_path / "s.json")])
    # Every visibility score is below 0.95: nothing predicted visible, so no false positive and PEM
    # only counts missed ground-truth keypoints.
    assert result["metrics"]["MATCHER"] == "box_iou"
    assert result["metrics"]["COUNT/FALSE_POSITIVES"] == 0
    assert result["metrics"]["PEM/ALL"] == pytest.approx(0.25)
    assert json.loads((tmp_path / "s.json").read_text())["metrics"]["MPJPE/ALL"] is None
    assert "box_iou" in capsys.readouterr().out


def test_settings_and_ground_truth_come_from_a_runs_config(tiny):
    tmp_path, _ = tiny
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "val").symlink_to(tmp_path / "gt")
    config = default.get_config()
    config.input.data_dir = str(tmp_path / "data")
    config.eval.update(dict(matcher="box_iou", pem_penalty=0.5, pck_thresholds=(0.1, 0.3)))
    workdir = run_dir.prepare(tmp_path / "run", config)
    result = score.main(["--config", str(workdir / "config.json"),
                         "--pred", str(tmp_path / "pred")])
    assert result["gt"] == str(tmp_path / "data" / "val")
    assert result["eval"]["matcher"] == result["metrics"]["MATCHER"] == "box_iou"
    expected = score.main(["--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                           "--config.eval.matcher=box_iou", "--config.eval.pem_penalty=0.5",
                           "--config.eval.pck_thresholds=(0.1, 0.3)"])
    assert result["metrics"] == expected["metrics"] and result["table"] == expected["table"]
    assert [k for k in result["table"][-1] if k.startswith("PCK")] == ["PCK @ 0.10", "PCK @ 0.30"]
    # A penalty of 0.5 instead of 0.25 moves PEM: the setting reaches the metrics.
    assert result["metrics"]["PEM/ALL"] != score.main([
        "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
        "--config.eval.matcher=box_iou"])["metrics"]["PEM/ALL"]


def test_bad_prediction_folders_name_the_file(tiny):
    tmp_path, _ = tiny
    args = ["--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred")]
    _write_prediction(tmp_path / "pred", "zzz", [human(0, 0)])
    with pytest.raises(PredictionFileError, match="zzz.json: frame id 'zzz' is not in the gro"):
        score.main(args)
    (tmp_path / "pred" / "zzz.json").write_text('{"frame_id": "a"}')
    with pytest.raises(PredictionFileError, match="zzz.json: missing keys"):
        score.main(args)
    (tmp_path / "pred" / "zzz.json").unlink()
    with pytest.raises(FrameFileError, match="no dataset index"):
        score.main(["--gt", str(tmp_path / "pred"), "--pred", str(tmp_path / "pred")])


def test_runs_as_a_module(tiny):
    tmp_path, expected = tiny
    out = subprocess.run([sys.executable, "-m", "experiments.score", "--gt", str(tmp_path / "gt"),
                          "--pred", str(tmp_path / "pred")], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    assert re.search(rf"^\| ALL +\| {expected['MPJPE/ALL']:.4f} \|", out.stdout, re.M)
    assert "scoring" in out.stderr  # the progress bar
