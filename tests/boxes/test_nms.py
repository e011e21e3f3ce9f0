"""Rotated NMS against a brute-force NumPy greedy NMS on the metrics' exact IoU."""

import jax
import numpy as np
import pytest

from voxelkp_jax.boxes import rotated_nms
from voxelkp_jax.metrics import iou_3d_matrix

THRESHOLD = 0.3


def _bev_iou(a, b):
    flat = np.array([1, 1, 0, 1, 1, 0, 1.0]), np.array([0, 0, 0, 0, 0, 1, 0.0])
    return iou_3d_matrix(a * flat[0] + flat[1], b * flat[0] + flat[1])


def _greedy_reference(boxes, scores, mask, pre_max, post_max):
    order = [i for i in np.argsort(-scores, kind="stable") if mask[i]][:pre_max]
    iou = _bev_iou(boxes, boxes)
    kept = []
    for i in order:
        if all(iou[i, j] <= THRESHOLD for j in kept):
            kept.append(i)
    return kept[:post_max], iou


def _scene(seed, n=48):
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([rng.uniform(-3, 3, (n, 2)), rng.uniform(-1, 1, (n, 1)),
                            rng.uniform(0.4, 1.5, (n, 3)), rng.uniform(-3, 3, (n, 1))], axis=1)
    return boxes, rng.permutation(n) / n, rng.random(n) < 0.8


_NMS = jax.jit(rotated_nms, static_argnames=("iou_threshold", "pre_max", "post_max"))


@pytest.mark.parametrize("pre_max,post_max", [(64, 64), (20, 64), (64, 5)])
def test_rotated_nms_matches_brute_force_greedy(pre_max, post_max):
    boxes, scores, mask = _scene(0)
    expected, iou = _greedy_reference(boxes, scores, mask, pre_max, post_max)
    assert not np.any(np.abs(iou - THRESHOLD) < 1e-4), "pick a seed without near-threshold pairs"
    indices, kept = _NMS(boxes.astype(np.float32), scores.astype(np.float32), mask,
                         iou_threshold=THRESHOLD, pre_max=pre_max, post_max=post_max)
    assert indices.shape == kept.shape == (post_max,)
    assert 1 < len(expected) < mask.sum()           # some boxes were suppressed, some kept
    np.testing.assert_array_equal(np.asarray(indices)[np.asarray(kept)], expected)
    assert not np.asarray(kept)[len(expected):].any()


def test_rotated_nms_keeps_nothing_without_valid_boxes():
    boxes, scores, _ = _scene(1, n=8)
    _, kept = _NMS(boxes.astype(np.float32), scores.astype(np.float32), np.zeros(8, bool),
                   iou_threshold=THRESHOLD, pre_max=8, post_max=4)
    assert not np.asarray(kept).any()
