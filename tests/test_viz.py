"""Pictures: figure structure, prediction overlay, atomic PNG writing, the show_frame command."""

import numpy as np
import pytest

from experiments import show_frame
from voxelkp_jax.data.frame import FrameFileError, write_dataset
from voxelkp_jax.metrics.predictions import FramePrediction, PredictionFileError, write_prediction
from voxelkp_jax.synthetic import generate_frame, synthetic_config
from voxelkp_jax.viz import PREDICTION_COLOUR, Skeletons, frame_figure, save_png

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def frame():
    config = synthetic_config(num_humans=(4, 6), lidar=dict(num_azimuths=500))
    return generate_frame(3, config)


def _prediction(frame, shift=0.1):
    truth = Skeletons.of_frame(frame)
    return FramePrediction(frame.frame_id, truth.boxes.astype(float) + [shift, 0, 0, 0, 0, 0, 0],
                           np.full(len(truth), 0.9), truth.keypoints.astype(float) + [shift, 0, 0],
                           np.where(truth.visibility > 0, 2, 0).astype(np.int8))


def test_figure_has_a_bev_and_one_closeup_per_human(frame):
    fig = frame_figure(frame, max_closeups=2)
    bev, *closeups = fig.axes
    assert bev.name == "rectilinear" and len(closeups) == 2
    assert all(ax.name == "3d" for ax in closeups)
    fig = frame_figure(frame, humans=[0])
    assert len(fig.axes) == 2 and "human 0" in fig.axes[1].get_title()


def test_predictions_are_drawn_in_their_own_colour(frame):
    prediction = _prediction(frame)
    fig = frame_figure(frame, prediction, max_closeups=1)
    colours = {line.get_color() for line in fig.axes[0].lines}
    assert PREDICTION_COLOUR in colours
    assert f"{len(prediction)} predicted" in fig.axes[0].get_title()
    closeup_colours = {line.get_color() for line in fig.axes[1].lines}
    assert PREDICTION_COLOUR in closeup_colours


def test_bad_inputs_are_named(frame):
    with pytest.raises(ValueError, match="keypoints"):
        Skeletons(np.zeros((2, 7)), np.zeros((2, 13, 3)), np.zeros((2, 14)))
    with pytest.raises(ValueError, match="labelled humans"):
        frame_figure(frame, humans=[99])


def test_save_png_is_atomic_and_valid(tmp_path, frame):
    path = tmp_path / "out" / "frame.png"
    save_png(frame_figure(frame, max_closeups=1), path, dpi=40)
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert [p.name for p in path.parent.iterdir()] == ["frame.png"]


def test_show_frame_command(tmp_path, frame):
    write_dataset(tmp_path / "ds", [frame])
    pred = tmp_path / "pred.json"
    write_prediction(pred, _prediction(frame))
    out = tmp_path / "frame.png"
    show_frame.main(["--data", str(tmp_path / "ds"), "--index", "0", "--pred", str(pred),
                     "--out", str(out),
                     "--closeups", "1", "--dpi", "40"])
    assert out.read_bytes()[:8] == PNG_MAGIC
    other = tmp_path / "other.json"
    empty = FramePrediction("another-frame", np.zeros((0, 7)), np.zeros(0), np.zeros((0, 14, 3)),
                            np.zeros((0, 14), np.int8))
    write_prediction(other, empty)
    with pytest.raises(PredictionFileError, match="another-frame"):
        show_frame.main(["--data", str(tmp_path / "ds"), "--pred", str(other), "--out", str(out),
                         "--overwrite"])
    with pytest.raises(ValueError, match="the dataset has 1 frames"):
        show_frame.main(["--data", str(tmp_path / "ds"), "--index", "5", "--out", str(out),
                         "--overwrite"])
    with pytest.raises(FrameFileError, match="no dataset index"):
        show_frame.main(["--data", str(tmp_path / "missing"), "--out", str(out), "--overwrite"])
