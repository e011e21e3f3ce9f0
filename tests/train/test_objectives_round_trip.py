"""Ground truth -> targets -> a perfect network's predictions -> decode -> metrics: nothing lost."""

import jax
import numpy as np

from experiments.configs.default import get_config
from support.objective_cases import (
    GRID,
    SHAPE,
    predictions_from_targets,
    random_humans,
    random_predictions,
    without_shared_positives,
)
from voxelkp_jax.evaluation.scoring import detections_to_prediction, predicted_poses
from voxelkp_jax.metrics import KeypointMetrics, Poses
from voxelkp_jax.model.decode import decode
from voxelkp_jax.train.targets import assign_targets


def decode_config():
    c = get_config().decode
    x0, y0 = GRID.origin
    x1, y1 = x0 + SHAPE[1] * GRID.cell_size[0], y0 + SHAPE[0] * GRID.cell_size[1]
    c.update(dict(top_k=16, nms_pre=16, nms_post=8, max_humans=8,
                  point_range=(x0, y0, -2.0, x1, y1, 4.0)))
    return c


def test_perfect_predictions_decode_to_the_ground_truth_and_score_perfectly():
    rng = np.random.default_rng(11)
    predictions = random_predictions(rng, capacity=128, valid=120)
    boxes, box_mask, keypoints, visibility = random_humans(rng)
    box_mask = without_shared_positives(box_mask, assign_targets(
        boxes, box_mask, keypoints, visibility, predictions, GRID))
    targets = assign_targets(boxes, box_mask, keypoints, visibility, predictions, GRID)
    assert np.array_equal(targets.positive, box_mask) and box_mask.sum() >= 5
    perfect = predictions_from_targets(predictions, targets)
    detections = jax.jit(lambda p: decode(p, GRID, decode_config()))(perfect)

    metrics = {matcher: KeypointMetrics(matcher) for matcher in ("mean_error", "box_iou")}
    for sample in range(predictions.batch_size):
        found = detections_to_prediction(detections, sample, f"frame{sample}")
        valid = box_mask[sample]
        assert len(found) == valid.sum()
        order = [int(np.argmin(np.linalg.norm(found.boxes[:, :2] - centre, axis=1)))
                 for centre in boxes[sample, valid, :2]]
        np.testing.assert_allclose(found.boxes[order], boxes[sample, valid], atol=1e-4)
        np.testing.assert_allclose(found.keypoints[order], keypoints[sample, valid], atol=1e-4)
        np.testing.assert_array_equal(found.visibility[order], visibility[sample, valid])
        truth = Poses.create(boxes[sample, valid], keypoints[sample, valid],
                             visibility[sample, valid])
        for accumulator in metrics.values():
            accumulator.update(truth, predicted_poses(found, None))
    for matcher, accumulator in metrics.items():
        result = accumulator.result()
        assert result["COUNT/FALSE_POSITIVES"] == 0 and result["COUNT/FALSE_NEGATIVES"] == 0
        np.testing.assert_allclose(result["MPJPE/ALL"], 0.0, atol=1e-4, err_msg=matcher)
        np.testing.assert_allclose(result["OKS/ALL AP"], 1.0, err_msg=matcher)
