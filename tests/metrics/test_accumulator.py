"""KeypointMetrics over frames: official key names, hand-worked frames, every matching outcome."""

import numpy as np
import pytest

from support.metrics_frames import C, K, human, poses
from voxelkp_jax.keypoints import OKS_SCALES, PART_GROUPS
from voxelkp_jax.metrics import DEFAULT_OKS_THRESHOLDS, KeypointMetrics, Poses

THRESHOLDS = np.asarray(DEFAULT_OKS_THRESHOLDS)
SCALE = (0.6 * 0.6 * 1.8) ** (1 / 3)


def _oks_of_shift(shift, slots=slice(None)):
    return np.mean(np.exp(-shift ** 2 / (2 * (OKS_SCALES[slots] * SCALE) ** 2)))


def _counts(result):
    return tuple(result[f"COUNT/{k}"] for k in ("MATCHED", "FALSE_NEGATIVES", "FALSE_POSITIVES"))


def test_result_keys_follow_the_official_naming():
    result = KeypointMetrics().result()
    for group in PART_GROUPS:
        for key in (f"MPJPE/{group}", f"PEM/{group}", f"OKS/{group} AP", f"OKS/{group} P @ 0.50",
                    f"OKS/{group} P @ 0.95", f"PCK/{group} @ 0.20", f"PCK/{group} @ 0.05"):
            assert key in result, key
    assert result["MATCHER"] == "mean_error"
    counts = ("FRAMES", "MATCHED", "FALSE_NEGATIVES", "FALSE_POSITIVES")
    assert {f"COUNT/{name}" for name in counts} <= set(result)
    assert np.isnan(result["MPJPE/ALL"]) and np.isnan(result["OKS/ALL AP"])


def test_frame_with_a_match_a_false_negative_and_a_false_positive():
    metrics = KeypointMetrics()
    metrics.update(poses(human(0, 0), human(10, 0)),
                   poses(human(0, 0, offset=(0.1, 0, 0)), human(-10, 0)))
    result = metrics.result()
    assert _counts(result) == (1, 1, 1)
    assert result["MPJPE/ALL"] == pytest.approx(0.1)
    # 14 matched keypoints at 0.1 m, 14 missed and 14 false ones at C.
    assert result["PEM/ALL"] == pytest.approx((14 * 0.1 + 28 * C) / 42)
    assert result["PCK/ALL @ 0.20"] == 1.0 and result["PCK/ALL @ 0.05"] == 0.0
    # Objects for OKS: the match and the false negative (OKS 0); the false positive has no ground
    # truth.
    precisions = (_oks_of_shift(0.1) > THRESHOLDS) / 2
    assert result["OKS/ALL AP"] == pytest.approx(precisions.mean())
    assert result["OKS/ALL P @ 0.50"] == pytest.approx(precisions[0])


def test_oks_thresholds_are_strict():
    # A perfect prediction has OKS exactly 1, which is not above a threshold of 1.
    metrics = KeypointMetrics(oks_thresholds=(0.5, 1.0))
    metrics.update(poses(human(0, 0)), poses(human(0, 0)))
    result = metrics.result()
    precisions = (result["OKS/ALL P @ 0.50"], result["OKS/ALL P @ 1.00"], result["OKS/ALL AP"])
    assert precisions == (1, 0, 0.5)


def test_averages_are_over_keypoints_of_all_frames():
    metrics = KeypointMetrics()
    metrics.update(poses(human(0, 0)), poses(human(0, 0, offset=(0.1, 0, 0))))
    half = np.where(np.arange(K) < 7, 2, 0)
    metrics.update(poses(human(0, 0, visibility=half)), poses(human(0, 0, offset=(0, 0.2, 0))))
    result = metrics.result()
    assert result["MPJPE/ALL"] == pytest.approx((14 * 0.1 + 7 * 0.2) / 21)
    # Unlabelled ground truth keypoints predicted visible cost C in PEM.
    assert result["PEM/ALL"] == pytest.approx((14 * 0.1 + 7 * 0.2 + 7 * C) / 28)
    assert result["COUNT/FRAMES"] == 2


def test_frames_without_predictions_and_empty_frames():
    metrics = KeypointMetrics()
    metrics.update(poses(human(0, 0)), poses())
    metrics.update(poses(), poses())
    result = metrics.result()
    assert result["COUNT/FRAMES"] == 2 and result["COUNT/FALSE_NEGATIVES"] == 1
    assert np.isnan(result["MPJPE/ALL"]) and np.isnan(result["PCK/ALL @ 0.20"])
    assert result["PEM/ALL"] == pytest.approx(C) and result["OKS/ALL AP"] == 0.0


def test_ground_truth_without_visible_keypoints_absorbs_without_penalty():
    metrics = KeypointMetrics()
    metrics.update(poses(human(0, 0, visibility=0)), poses(human(0, 0)))
    result = metrics.result()
    assert result["COUNT/FALSE_POSITIVES"] == 0 and result["COUNT/FALSE_NEGATIVES"] == 0
    assert np.isnan(result["PEM/ALL"])


def test_occluded_keypoints_count_in_mpjpe_but_not_as_pem_true_positives():
    metrics = KeypointMetrics()
    occluded_head = np.where(np.isin(np.arange(K), PART_GROUPS["HEAD"]), 1, 2)
    metrics.update(poses(human(0, 0, visibility=occluded_head)),
                   poses(human(0, 0, visibility=occluded_head, offset=(0.1, 0, 0))))
    result = metrics.result()
    assert result["MPJPE/HEAD"] == pytest.approx(0.1)
    assert np.isnan(result["PEM/HEAD"])  # both occluded: left out
    assert result["PEM/ALL"] == pytest.approx(0.1)


def test_part_group_without_labels_falls_back_to_the_enlarged_box_as_upstream():
    # The head is not labelled but the rest is: upstream scores the head group against the 3x box,
    # and predicted head keypoints inside it score 1.
    metrics = KeypointMetrics()
    no_head = np.where(np.isin(np.arange(K), PART_GROUPS["HEAD"]), 0, 2)
    metrics.update(poses(human(5, 0, visibility=no_head)), poses(human(5, 0, offset=(0.1, 0, 0))))
    assert metrics.result()["COUNT/MATCHED"] == 1
    assert metrics.result()["OKS/HEAD AP"] == 1.0
    expected = np.mean(_oks_of_shift(0.1, no_head > 0) > THRESHOLDS)
    assert metrics.result()["OKS/ALL AP"] == pytest.approx(expected)


def test_the_matcher_is_chosen_by_argument_and_named_in_the_result():
    gt, pr = poses(human(0, 0)), poses(human(0, 0, offset=(0.6, 0, 0)))
    pr = Poses.create(gt.boxes, pr.keypoints, pr.visibility)  # same box, keypoints 0.6 m off
    by_error, by_box = KeypointMetrics("mean_error"), KeypointMetrics("box_iou")
    by_error.update(gt, pr)
    by_box.update(gt, pr)
    assert _counts(by_error.result()) == (0, 1, 1)
    assert by_box.result()["MATCHER"] == "box_iou"
    assert by_box.result()["MPJPE/ALL"] == pytest.approx(0.6)
    with pytest.raises(ValueError, match="unknown matcher"):
        KeypointMetrics("nearest")


def test_any_number_of_keypoints_and_custom_groups():
    metrics = KeypointMetrics(part_groups={"A": (0, 1), "ALL": (0, 1, 2)},
                              oks_scales=np.full(3, 0.1))
    gt = Poses.create(np.array([[0.0, 0, 0.9, 0.6, 0.6, 1.8, 0]]), np.zeros((1, 3, 3)),
                      np.full((1, 3), 2))
    pr = Poses.create(gt.boxes, gt.keypoints + [0, 0, 0.1], gt.visibility)
    metrics.update(gt, pr)
    assert metrics.result()["MPJPE/A"] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="set up for 3"):
        metrics.update(poses(human(0, 0)), poses())
    with pytest.raises(ValueError, match="part group"):
        KeypointMetrics(part_groups={"A": (0, 5)}, oks_scales=np.full(3, 0.1))


def test_heading_shares_count_matched_humans_near_the_truth_and_near_its_reverse():
    metrics = KeypointMetrics()
    assert np.isnan(metrics.result()["HEADING/WITHIN 30"])
    truth = [human(4.0 * i, 0, heading=h) for i, h in enumerate((0.1, 3.0, -3.0, 1.0))]
    # Off by 25 degrees (across -pi / pi), reversed within 20 degrees, off by 90 degrees, exact;
    # the far false positive counts for neither.
    predicted_headings = (0.1 + np.deg2rad(25), 3.0 - np.pi + np.deg2rad(20),
                          -3.0 + np.pi / 2, 1.0)
    predicted = [human(4.0 * i, 0, heading=h) for i, h in enumerate(predicted_headings)]
    metrics.update(poses(*truth), poses(*predicted, human(40, 0, heading=0.1)))
    result = metrics.result()
    assert _counts(result) == (4, 0, 1)
    assert result["HEADING/WITHIN 30"] == pytest.approx(2 / 4)
    assert result["HEADING/REVERSED 30"] == pytest.approx(1 / 4)


def test_front_share_counts_matched_humans_less_than_a_quarter_turn_off():
    metrics = KeypointMetrics()
    truth = [human(4.0 * i, 0, heading=0.5) for i in range(4)]
    errors = np.deg2rad([10.0, 80.0, 100.0, -170.0])
    metrics.update(poses(*truth), poses(*(human(4.0 * i, 0, heading=0.5 + e)
                                          for i, e in enumerate(errors))))
    assert metrics.result()["HEADING/FRONT"] == pytest.approx(2 / 4)
