"""Decoding head rows into boxes and keypoints, and `decode` into Detections."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import default, synthetic_demo
from voxelkp_jax.evaluation.scoring import detections_to_prediction
from voxelkp_jax.metrics import read_prediction, visibility_from_scores, write_prediction
from voxelkp_jax.model.decode import (
    centre_peaks,
    decode,
    decode_boxes,
    decode_keypoints,
    direction_bin,
    with_direction,
)
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.predictions import HEAD_WIDTHS, Predictions

GRID = HeadGrid.from_voxelization((-25.6, -12.8, -2.0, 25.6, 12.8, 4.0), (0.1, 0.2, 0.1), 8)


def _random_heads(rng, shape):
    return {name: rng.normal(size=(*shape, width)).astype(np.float32)
            for name, width in HEAD_WIDTHS.items()}


def test_decode_boxes_and_keypoints_invert_the_head_encoding_for_any_leading_shape():
    rng = np.random.default_rng(0)
    heads = _random_heads(rng, (2, 3))
    coords = np.stack([rng.integers(0, 2, (2, 3)), rng.integers(0, 16, (2, 3)),
                       rng.integers(0, 64, (2, 3))], axis=-1).astype(np.int32)
    boxes = np.asarray(decode_boxes(heads, coords, GRID))
    keypoints = np.asarray(decode_keypoints(heads, coords, GRID))
    assert boxes.shape == (2, 3, 7) and keypoints.shape == (2, 3, 14, 3)
    # Cells are 0.8 m in x and 1.6 m in y; origin (-25.6, -12.8).
    x = -25.6 + (coords[..., 2, None] + heads["loc_x"]) * 0.8
    y = -12.8 + (coords[..., 1, None] + heads["loc_y"]) * 1.6
    np.testing.assert_allclose(boxes[..., 0], x[..., 0], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(boxes[..., 1], y[..., 0], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(boxes[..., 2], heads["loc_z"][..., 0], rtol=1e-6)
    np.testing.assert_allclose(boxes[..., 3:6], np.exp(heads["dim"]), rtol=1e-6)
    np.testing.assert_allclose(np.cos(boxes[..., 6]) * np.hypot(*heads["rot"].transpose(2, 0, 1)),
                               heads["rot"][..., 0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.sin(boxes[..., 6]) * np.hypot(*heads["rot"].transpose(2, 0, 1)),
                               heads["rot"][..., 1], rtol=1e-5, atol=1e-6)
    expected = np.stack([x[..., 1:], y[..., 1:], heads["loc_z"][..., 1:]], axis=-1)
    np.testing.assert_allclose(keypoints, expected, rtol=1e-6, atol=1e-5)
    naive3d_coords = np.insert(coords, 1, 7, axis=-1)          # (b, z, y, x) reads the same x, y
    np.testing.assert_array_equal(decode_boxes(heads, naive3d_coords, GRID), boxes)


def test_decoded_box_gradient_is_finite_without_a_rotation():
    heads = {name: jnp.zeros((width,)) for name, width in HEAD_WIDTHS.items()}
    coords = jnp.array([0, 3, 4], jnp.int32)

    def boxes_and_grads(heads):
        return (decode_boxes(heads, coords, GRID),
                jax.grad(lambda h: decode_boxes(h, coords, GRID).sum())(heads))

    boxes, grads = jax.jit(boxes_and_grads)(heads)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
    assert float(boxes[6]) == 0.0


def _decode_config(**changes):
    config = default.get_config().decode
    config.unlock()
    config.update({**dict(point_range=(-25.6, -25.6, -2.0, 25.6, 25.6, 4.0), top_k=8, nms_pre=8,
                          nms_post=4, max_humans=3), **changes})
    return config


def _decode(predictions, **changes):
    config = _decode_config(**changes)
    return jax.jit(lambda p: decode(p, DEMO_GRID, config))(predictions)


DEMO_GRID = HeadGrid.from_voxelization((-25.6, -25.6, -2.0, 25.6, 25.6, 4.0), (0.1, 0.1, 0.1), 8)
# Rows: (sample, iy, ix, heatmap logit, iou head, valid); every row is a 0.6 x 0.8 x 1.7 m human
# at the cell's centre offset by 0.25 cells, heading 0.3.
ROWS = [
    (0, 20, 10, 3.0, 0.6, True),     # kept
    (0, 20, 10, 2.0, 0.6, True),     # the same box, lower score: suppressed by NMS
    (0, 40, 30, -2.0, 0.9, True),    # sigmoid 0.12 below the 0.3 threshold
    (0, 5, 63, 4.0, 0.9, True),      # centre pushed out of the range (see loc_x below)
    (0, 50, 50, 1.0, -0.2, True),    # kept, second
    (1, 20, 10, 9.0, 0.9, False),    # padding row: never decoded
    (1, 33, 12, 0.5, 1.0, True),     # kept, the only human of sample 1
    (0, 0, 0, 9.0, 1.0, False),      # padding row
]


def _predictions(rows, capacity=10):
    n = len(rows)
    heads = {name: np.zeros((capacity, width), np.float32) for name, width in HEAD_WIDTHS.items()}
    sample, iy, ix, logit, iou, valid = (np.array(c) for c in zip(*rows, strict=True))
    heads["hm"][:n, 0] = logit
    heads["iou"][:n, 0] = iou
    heads["loc_x"][:n] = 0.25 + np.arange(15) * 0.1
    heads["loc_x"][3, 0] = 5.0
    heads["loc_y"][:n] = 0.25 - np.arange(15) * 0.1
    heads["loc_z"][:n] = np.linspace(0.85, 1.7, 15)
    heads["dim"][:n] = np.log([0.6, 0.8, 1.7])
    heads["rot"][:n] = [np.cos(0.3), np.sin(0.3)]
    heads["vis"][:n] = np.linspace(0.0, 2.0, 14)
    coords = np.zeros((capacity, 3), np.int32)
    coords[:n] = np.stack([sample, iy, ix], axis=-1)
    mask = np.zeros(capacity, bool)
    mask[:n] = valid
    return Predictions(heads={k: jnp.asarray(v) for k, v in heads.items()},
                       coords=jnp.asarray(coords), mask=jnp.asarray(mask), overflow={},
                       spatial_shape=(64, 64), batch_size=2)


def _expected_box(iy, ix):
    return [-25.6 + (ix + 0.25) * 0.8, -25.6 + (iy + 0.25) * 0.8, 0.85, 0.6, 0.8, 1.7, 0.3]


def _rectified(logit, iou, a=0.68):
    return (1 / (1 + np.exp(-logit))) ** (1 - a) * np.clip((iou + 1) / 2, 0, 1) ** a


def test_decode_finds_the_hand_made_humans():
    detections = _decode(_predictions(ROWS))
    assert detections.boxes.shape == (2, 3, 7) and detections.keypoints.shape == (2, 3, 14, 3)
    np.testing.assert_array_equal(detections.mask, [[True, True, False], [True, False, False]])
    kept = [(0, 0), (0, 4), (1, 6)]                  # (sample, slot) -> row
    for (sample, row), slot in zip(kept, [0, 1, 0], strict=True):
        _, iy, ix, logit, iou, _ = ROWS[row]
        np.testing.assert_allclose(detections.boxes[sample, slot], _expected_box(iy, ix),
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(detections.scores[sample, slot], _rectified(logit, iou),
                                   rtol=1e-5)
        keypoint_x = -25.6 + (ix + 0.25 + np.arange(1, 15) * 0.1) * 0.8
        np.testing.assert_allclose(detections.keypoints[sample, slot, :, 0], keypoint_x,
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(detections.visibility[sample, slot], np.linspace(0, 2, 14),
                                   atol=1e-6)
    assert not np.asarray(detections.boxes)[~np.asarray(detections.mask)].any()


def test_naive3d_rows_decode_as_the_bev_rows_of_their_columns():
    bev = _predictions(ROWS)
    levels = np.arange(len(bev.mask)) % 3       # any z level reads the same box
    naive3d = dataclasses.replace(bev, coords=jnp.insert(bev.coords, 1, levels, axis=1),
                                  spatial_shape=(3, 64, 64))
    expected, actual = _decode(bev), _decode(naive3d)
    for name in ("boxes", "scores", "keypoints", "visibility", "mask"):
        np.testing.assert_array_equal(getattr(actual, name), getattr(expected, name), name)


def test_decode_thresholds_and_nms_are_config():
    predictions = _predictions(ROWS)
    loose = _decode(predictions, score_threshold=0.05, nms_iou=1.0)
    # The low-score row and the duplicate now pass; the out-of-range centre still does not.
    assert int(loose.mask[0].sum()) == 3
    everything = _decode(predictions, score_threshold=0.05, nms_iou=1.0, max_humans=4)
    assert int(everything.mask[0].sum()) == 4
    np.testing.assert_array_less(everything.boxes[0, :, 0], 25.6)
    with pytest.raises(ValueError, match="max_humans"):
        decode(predictions, DEMO_GRID, _decode_config(max_humans=5))


def test_the_direction_classifier_picks_the_regressed_heading_or_its_reverse():
    rng = np.random.default_rng(5)
    true = rng.uniform(-np.pi, np.pi, 200)
    regressed = true + rng.normal(0, 0.2, 200) + np.pi * rng.integers(0, 2, 200)
    bins = np.asarray(direction_bin(jnp.asarray(true)))
    # bin 0 is the half turn [pi / 4, 5 pi / 4)
    np.testing.assert_array_equal(bins, np.mod(true - np.pi / 4, 2 * np.pi) >= np.pi)
    logits = np.eye(2, dtype=np.float32)[bins] * 3.0
    decoded = np.asarray(with_direction(jnp.asarray(regressed), jnp.asarray(logits)))
    error = np.abs(np.angle(np.exp(1j * (decoded - true))))
    near_boundary = np.abs(np.angle(np.exp(1j * (true - np.pi / 4)))) < 0.7
    near_boundary |= np.abs(np.angle(np.exp(1j * (true - np.pi / 4 - np.pi)))) < 0.7
    assert np.all(error[~near_boundary] < 0.7)
    # Where the regressed heading already lies in the chosen half it is kept as it is.
    same_half = np.asarray(direction_bin(jnp.asarray(regressed))) == bins
    np.testing.assert_allclose(np.cos(decoded[same_half]), np.cos(regressed[same_half]), atol=1e-5)
    heads = _random_heads(rng, (4,))
    coords = np.array([[0, 1, 2]] * 4, np.int32)
    with_dir = {**heads, "dir": np.array([[2.0, 0.0]] * 4, np.float32)}
    boxes = np.asarray(decode_boxes(with_dir, coords, GRID))
    assert np.all(np.asarray(direction_bin(jnp.asarray(boxes[:, 6]))) == 0)


def test_centre_peaks_match_a_brute_force_max_pool_over_decoded_centres():
    rng = np.random.default_rng(3)
    count, cell, kernel = 60, 0.2, 3
    centres = rng.uniform(-2.0, 2.0, (count, 2)).astype(np.float32)
    scores = rng.choice(np.linspace(0, 1, 12), count).astype(np.float32)     # ties happen
    candidate = rng.random(count) < 0.8
    peaks = np.asarray(jax.jit(centre_peaks, static_argnums=(3, 4))(
        jnp.asarray(centres), jnp.asarray(scores), jnp.asarray(candidate), cell, kernel))
    # The release's grid: origin at the candidates' smallest x and y, centres rounded to cells.
    cells = np.round((centres - centres[candidate].min(axis=0)) / cell)
    expected = np.zeros(count, bool)
    for i in np.flatnonzero(candidate):
        near = candidate & np.all(np.abs(cells - cells[i]) <= kernel // 2, axis=1)
        expected[i] = scores[i] >= scores[near].max()
    np.testing.assert_array_equal(peaks, expected)
    assert 0 < expected.sum() < candidate.sum()


def test_peak_filter_drops_a_duplicate_centre_and_keeps_a_neighbouring_human():
    # Rows in neighbouring head cells: (20, 10) and (20, 11) decode centres 0.8 m apart, two
    # humans; a third row at (20, 10)'s neighbour (21, 10) is moved onto (20, 10)'s centre, a
    # duplicate that NMS at IoU 1 would keep.
    rows = [(0, 20, 10, 3.0, 0.6, True), (0, 20, 11, 2.5, 0.6, True),
            (0, 21, 10, 2.0, 0.6, True)]
    predictions = _predictions(rows)
    loc_y = np.asarray(predictions.heads["loc_y"]).copy()
    loc_y[2, 0] -= 1.0
    predictions = dataclasses.replace(
        predictions, heads={**predictions.heads, "loc_y": jnp.asarray(loc_y)})
    loose = dict(nms_iou=1.0, score_threshold=0.05)
    np.testing.assert_array_equal(_decode(predictions, **loose).mask[0], [True] * 3)
    filtered = _decode(predictions, peak_filter=True, **loose)
    np.testing.assert_array_equal(filtered.mask[0], [True, True, False])
    np.testing.assert_allclose(filtered.boxes[0, :2],
                               [_expected_box(20, 10), _expected_box(20, 11)], rtol=1e-5, atol=1e-5)


def test_decode_compiles_once_for_different_valid_counts():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(predictions):
        return decode(predictions, DEMO_GRID, _decode_config())

    chex.clear_trace_counter()
    first = run(_predictions(ROWS))
    second = run(_predictions(ROWS[:2]))
    assert int(first.mask.sum()) == 3 and int(second.mask.sum()) == 1


def test_detections_to_prediction_writes_a_valid_prediction_file(tmp_path):
    detections = _decode(_predictions(ROWS))
    prediction = detections_to_prediction(detections, 0, "frame_a")
    assert len(prediction) == 2 and prediction.keypoints.shape == (2, 14, 3)
    np.testing.assert_array_equal(prediction.visibility[0],
                                  np.rint(np.linspace(0, 2, 14)).astype(np.int8))
    np.testing.assert_array_equal(visibility_from_scores(prediction.visibility_score[0]),
                                  np.where(np.linspace(0, 2, 14) >= 1, 2, 0))
    write_prediction(tmp_path / "a.json", prediction)
    np.testing.assert_allclose(read_prediction(tmp_path / "a.json").boxes, prediction.boxes)
    assert len(detections_to_prediction(detections, 1, "frame_b")) == 1


def test_decode_config_checks_the_range_the_data_config_sets():
    config = synthetic_demo.get_config()
    assert config.decode.point_range == config.data.point_range == (-12.8, -12.8, 0.05, 12.8,
                                                                     12.8, 3.25)
    config.data.point_range = (-10.0, -10.0, -1.0, 10.0, 10.0, 3.0)
    assert config.decode.point_range == config.data.point_range
    assert default.get_config().decode.point_range == default.get_config().data.point_range
