"""The official mean-error matcher and the 3D-IoU matcher: hand-worked rules and brute force."""

import itertools

import numpy as np
import pytest

from support.metrics_frames import PATTERN, C, K, human, poses
from voxelkp_jax.metrics import (
    Poses,
    box_iou_matcher,
    iou_3d_matrix,
    mean_error_matcher,
    pair_objects,
)


def _pairs(matching):
    return sorted(zip(matching.gt.tolist(), matching.pr.tolist(), strict=True))


def test_close_prediction_matches_and_far_one_does_not():
    gt = poses(human(0, 0), human(5, 0))
    pr = poses(human(5, 0, offset=(0.05, 0, 0)), human(20, 0))
    assert _pairs(mean_error_matcher(gt, pr)) == [(1, 0)]
    paired = pair_objects(gt, pr, mean_error_matcher(gt, pr))
    assert (paired.num_matched, paired.num_false_negatives, paired.num_false_positives) == (1, 1, 1)
    # Rows: the match, then the false negative with an all-zero prediction, then the false positive
    # with an all-zero ground truth.
    np.testing.assert_array_equal(paired.gt.boxes[0], gt.boxes[1])
    np.testing.assert_array_equal(paired.gt.boxes[1], gt.boxes[0])
    assert not paired.pr.visibility[1].any() and not paired.gt.visibility[2].any()
    np.testing.assert_array_equal(paired.pr.keypoints[2], pr.keypoints[1])
    np.testing.assert_array_equal(paired.has_gt, [True, True, False])


def test_prediction_without_visible_keypoint_is_never_a_false_positive():
    pr = poses(human(20, 0, visibility=1), human(30, 0, visibility=0))
    paired = pair_objects(poses(), pr, mean_error_matcher(poses(), pr))
    assert len(paired.gt) == 0 and paired.num_false_positives == 0


def test_ground_truth_without_visible_keypoints_absorbs_predictions_in_stage_1():
    # Occluded-only ground truth: it is not a false negative, and the prediction inside it is
    # dropped.
    gt = poses(human(0, 0, visibility=1))
    pr = poses(human(0, 0))
    assert _pairs(mean_error_matcher(gt, pr)) == [(0, 0)]
    paired = pair_objects(gt, pr, mean_error_matcher(gt, pr))
    assert (len(paired.gt), paired.num_false_negatives, paired.num_false_positives) == (0, 0, 0)


def test_prediction_near_visible_ground_truth_is_not_absorbed_by_an_overlapping_invisible_box():
    # A big invisible box covers the visible human. Its prediction has 14 keypoints inside the big
    # box, but it lies near the visible human's keypoints, so stage 1 must leave it to stage 2.
    big = np.array([0.0, 0.0, 0.9, 4.0, 4.0, 3.0, 0.0])
    gt = Poses.create(np.stack([big, human(0, 0)[0]]), np.stack([np.zeros((K, 3)), human(0, 0)[1]]),
                      np.stack([np.zeros(K), np.full(K, 2)]))
    pr = poses(human(0, 0, offset=(0.1, 0, 0)))
    assert _pairs(mean_error_matcher(gt, pr)) == [(1, 0)]
    paired = pair_objects(gt, pr, mean_error_matcher(gt, pr))
    assert (paired.num_matched, paired.num_false_negatives, paired.num_false_positives) == (1, 0, 0)


def test_candidates_use_the_official_heading_sign():
    # A thin box at 45 degrees; the human's keypoints sit at (0.6, -0.6) from its centre: inside
    # with upstream's sign, 0.75 m outside with the usual one, and only the box decides candidacy
    # (no visible predicted keypoint is within C of the box otherwise).
    box = np.array([0.0, 0.0, 0.9, 2.0, 0.2, 1.8, np.pi / 4])
    keypoints = np.tile([0.6, -0.6, 0.9], (K, 1)) + PATTERN * 0.01
    gt = Poses.create(box[None], keypoints[None], np.full((1, K), 2))
    pr = Poses.create(box[None], keypoints[None] + 0.01, np.full((1, K), 2))
    assert _pairs(mean_error_matcher(gt, pr)) == [(0, 0)]
    mirrored = Poses.create(box[None], keypoints[None] * [1, -1, 1], np.full((1, K), 2))
    far = Poses.create(box[None], mirrored.keypoints + 0.01, np.full((1, K), 2))
    assert _pairs(mean_error_matcher(mirrored, far)) == []


def test_pair_costing_the_full_penalty_is_not_a_match():
    # Every keypoint 0.3 m off: each costs C, the mean is C, and a match needs cost < C.
    gt = poses(human(0, 0))
    assert _pairs(mean_error_matcher(gt, poses(human(0, 0, offset=(0.3, 0, 0))))) == []
    assert _pairs(mean_error_matcher(gt, poses(human(0, 0, offset=(0.2, 0, 0))))) == [(0, 0)]


def test_poses_are_validated():
    box, keypoints, visibility = human(0, 0)
    for bad, problem in (((box[:6], keypoints, visibility), "boxes must be"),
                         ((box, keypoints[:, :2], visibility), "keypoints must be"),
                         ((box, keypoints, visibility[:5]), "visibility must be"),
                         ((box * [1, 1, 1, 0, 1, 1, 1], keypoints, visibility), "positive"),
                         ((box, keypoints * np.nan, visibility), "finite"),
                         ((box, keypoints, visibility + 1), "visibility codes")):
        bad_box, bad_keypoints, bad_visibility = bad
        with pytest.raises(ValueError, match=problem):
            Poses.create(bad_box[None], bad_keypoints[None], bad_visibility[None])


def test_empty_frames():
    one = poses(human(0, 0))
    cases = ((poses(), poses(), (0, 0, 0)), (one, poses(), (0, 1, 0)), (poses(), one, (0, 0, 1)))
    for gt, pr, counts in cases:
        for matcher in (mean_error_matcher, box_iou_matcher):
            paired = pair_objects(gt, pr, matcher(gt, pr))
            assert (paired.num_matched, paired.num_false_negatives,
                    paired.num_false_positives) == counts
            assert len(paired.gt) == len(paired.pr) == sum(counts)


def test_iou_matcher_drops_invisible_ground_truth_matches_and_needs_the_threshold():
    gt = poses(human(0, 0, visibility=1), human(3, 0))
    pr = poses(human(0, 0), human(3.5, 0), human(3.15, 0))
    matching = box_iou_matcher(gt, pr)
    # A 0.15 m shift of the 0.6 m box gives IoU 0.45 / 0.75 = 0.6; 0.5 m gives 0.1 / 1.1.
    assert _pairs(matching) == [(0, 0), (1, 2)]
    paired = pair_objects(gt, pr, matching)
    assert (paired.num_matched, paired.num_false_negatives, paired.num_false_positives) == (1, 0, 1)


def _best_partial_matching(score, allowed):
    """Of all partial one-to-one matchings over `allowed` pairs, the one with the largest total."""
    num_gt, num_pr = score.shape
    best, best_pairs = 0.0, []
    for size in range(1, min(num_gt, num_pr) + 1):
        for rows in itertools.combinations(range(num_gt), size):
            for cols in itertools.permutations(range(num_pr), size):
                if all(allowed[r, c] for r, c in zip(rows, cols, strict=True)):
                    total = sum(score[r, c] for r, c in zip(rows, cols, strict=True))
                    if total > best + 1e-12:
                        best, best_pairs = total, sorted(zip(rows, cols, strict=True))
    return best_pairs


def _usual_frame_to_official(point, box):
    """The shift length, reimplemented: upstream's R(+heading) into the box frame."""
    cos, sin = np.cos(box[6]), np.sin(box[6])
    d = point - box[:3]
    local = np.array([cos * d[0] - sin * d[1], sin * d[0] + cos * d[1], d[2]])
    return np.linalg.norm(np.clip(local, -box[3:6] / 2, box[3:6] / 2) - local)


def _reference_mean_error(gt, pr):
    cost = np.zeros((len(gt), len(pr)))
    candidate = np.zeros((len(gt), len(pr)), bool)
    for g, p in itertools.product(range(len(gt)), range(len(pr))):
        terms = []
        for k in range(K):
            gv, pv = gt.visibility[g, k] == 2, pr.visibility[p, k] == 2
            error = np.linalg.norm(gt.keypoints[g, k] - pr.keypoints[p, k])
            terms.append(min(error, C) if gv and pv else (C if gv or pv else 0.0))
            if pv and _usual_frame_to_official(pr.keypoints[p, k], gt.boxes[g]) <= C:
                candidate[g, p] = True
        cost[g, p] = np.mean(terms)
    return cost, candidate & (cost < C)


@pytest.mark.parametrize("num_gt,num_pr", [(4, 4), (3, 5), (5, 2), (1, 3)])
def test_mean_error_matcher_agrees_with_brute_force(num_gt, num_pr):
    rng = np.random.default_rng(num_gt * 10 + num_pr)
    for _ in range(10):
        # Humans crowded within 0.3 m so that most errors stay below C and costs do not tie.
        def frame(n):
            vis = rng.choice([0, 1, 2], size=(n, K), p=[0.1, 0.1, 0.8])
            vis[:, 0] = 2  # every ground truth has a visible keypoint: stage 1 has nothing to do
            return poses(*(human(x, y, visibility=v, heading=rng.uniform(-np.pi, np.pi),
                                 offset=rng.normal(0, 0.05, 3))
                           for (x, y), v in zip(rng.uniform(-0.15, 0.15, (n, 2)), vis,
                                                strict=True)))
        gt, pr = frame(num_gt), frame(num_pr)
        cost, allowed = _reference_mean_error(gt, pr)
        assert _pairs(mean_error_matcher(gt, pr)) == _best_partial_matching(C - cost, allowed)


@pytest.mark.parametrize("num_gt,num_pr", [(4, 4), (3, 5), (5, 3)])
def test_iou_matcher_agrees_with_brute_force(num_gt, num_pr):
    rng = np.random.default_rng(num_gt * 10 + num_pr)
    for _ in range(10):
        def frame(n):
            return poses(*(human(x, y, heading=rng.uniform(-np.pi, np.pi),
                                 size=rng.uniform(0.5, 1.2, 3))
                           for x, y in rng.uniform(-0.6, 0.6, (n, 2))))
        gt, pr = frame(num_gt), frame(num_pr)
        iou = iou_3d_matrix(gt.boxes, pr.boxes)
        expected = _best_partial_matching(iou, iou >= 0.3)
        assert _pairs(box_iou_matcher(gt, pr, iou_threshold=0.3)) == expected
