"""OKS against the 60 official Waymo test cases (2D, 17 COCO keypoints) and hand-worked 3D cases."""

import json
from pathlib import Path

import numpy as np
import pytest

from voxelkp_jax.keypoints import OKS_SCALES
from voxelkp_jax.metrics import object_keypoint_similarity, oks_average_precision, oks_precisions

# A copy of the official fixture (shared/fixtures), kept in the repo so the test can never be
# skipped.
FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "waymo_oks_testdata.json"
COCO_SCALES = np.array([.26, .25, .25, .35, .35, .79, .79, .72, .72, .62, .62, 1.07, 1.07, .87, .87,
                        .89, .89]) / 5


def _fixture_cases():
    return json.loads(FIXTURE.read_text())


def _as_arrays(sample):
    gt = np.array(sample["ground_truth"]["keypoints"], np.float64).reshape(-1, 3)
    pr = np.array(sample["prediction"]["keypoints"], np.float64).reshape(-1, 3)
    left, top, width, height = sample["ground_truth"]["bbox"]
    box = np.array([left + width / 2, top + height / 2, width, height])
    return gt[None, :, :2], pr[None, :, :2], gt[None, :, 2], pr[None, :, 2], box[None]


def test_all_60_official_cases_agree():
    cases = _fixture_cases()
    assert len(cases) == 60
    no_labels = 0
    for i, sample in enumerate(cases):
        gt, pr, gt_vis, pr_vis, box = _as_arrays(sample)
        no_labels += int((gt_vis == 0).all())
        oks = object_keypoint_similarity(gt, pr, gt_vis, pr_vis, box, COCO_SCALES)
        np.testing.assert_allclose(oks, [sample["oks"]], rtol=1e-9, atol=1e-12, err_msg=f"case {i}")
    assert no_labels >= 10, "the fixture should exercise the fallback for unlabelled ground truth"


def test_all_official_cases_in_one_batch_match_one_by_one():
    cases = _fixture_cases()
    arrays = [np.concatenate(parts) for parts in zip(*(_as_arrays(s) for s in cases), strict=True)]
    np.testing.assert_allclose(object_keypoint_similarity(*arrays, COCO_SCALES),
                               [s["oks"] for s in cases], rtol=1e-9, atol=1e-12)


def _box(l=0.5, w=0.5, h=2.0, heading=0.0):
    return np.array([[0.0, 0.0, 1.0, l, w, h, heading]])


def test_3d_hand_worked_value():
    # One keypoint 0.1 m off; object scale = cbrt(0.5 * 0.5 * 2) = cbrt(0.5).
    gt = np.zeros((1, 2, 3))
    pr = gt.copy()
    pr[0, 0, 0] = 0.1
    scales = np.array([0.1, 0.2])
    s = 0.1 * 0.5 ** (1 / 3)
    expected = (np.exp(-0.01 / (2 * s * s)) + 1.0) / 2
    oks = object_keypoint_similarity(gt, pr, [[2, 1]], [[2, 2]], _box(), scales)
    np.testing.assert_allclose(oks, [expected], rtol=1e-12)


def test_missing_prediction_is_ignored_not_penalised():
    gt = np.zeros((1, 2, 3))
    pr = gt.copy()
    pr[0, 1] = [50.0, 0, 0]  # far off, but predicted missing
    oks = object_keypoint_similarity(gt, pr, [[2, 2]], [[2, 0]], _box(), np.array([0.1, 0.1]))
    np.testing.assert_allclose(oks, [1.0])


def test_nothing_predicted_for_labelled_ground_truth_scores_zero():
    gt = np.zeros((1, 3, 3))
    oks = object_keypoint_similarity(gt, gt, [[2, 1, 0]], [[0, 0, 0]], _box(), np.full(3, 0.1))
    assert oks[0] == 0.0


def test_fallback_uses_the_3x_box_axis_aligned_and_all_keypoints():
    # No labelled keypoint: distances to the box enlarged 3x (1.5 x 1.5 x 6 around the centre),
    # averaged over all keypoints; the box heading is ignored (upstream builds the enlarged box
    # without it).
    pr = np.array([[[0.7, 0.0, 1.0], [1.75, 0.0, 1.0]]])  # inside; 1.0 m beyond the +x face
    scales = np.array([0.1, 0.2])
    s = scales * 0.5 ** (1 / 3)
    expected = (1.0 + np.exp(-1.0 / (2 * s[1] ** 2))) / 2
    for heading in (0.0, np.pi / 4):
        oks = object_keypoint_similarity(np.zeros((1, 2, 3)), pr, [[0, 0]], [[2, 2]],
                                         _box(heading=heading), scales)
        np.testing.assert_allclose(oks, [expected], rtol=1e-12)


def test_works_for_any_number_of_keypoints():
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(4, 5, 3))
    visible, boxes = np.full((4, 5), 2), np.tile(_box(), (4, 1))
    oks = object_keypoint_similarity(gt, gt, visible, visible, boxes, np.full(5, 0.1))
    np.testing.assert_allclose(oks, np.ones(4))
    with pytest.raises(ValueError, match="scales"):
        object_keypoint_similarity(gt, gt, visible, visible, boxes, OKS_SCALES)


def test_precision_thresholds_are_strict():
    oks = np.array([0.5, 0.55, 0.951, 0.2])
    np.testing.assert_allclose(oks_precisions(oks, (0.5, 0.55, 0.95)), [0.5, 0.25, 0.25])
    assert oks_average_precision(oks, (0.5, 0.55, 0.95)) == pytest.approx(1 / 3)
    assert np.isnan(oks_precisions(np.zeros(0))).all()
