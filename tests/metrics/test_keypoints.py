"""Per-keypoint MPJPE, PEM and PCK terms on paired objects: every visibility rule, hand-worked."""

import numpy as np
import pytest

from voxelkp_jax.metrics import mpjpe_terms, pck_terms, pem_terms, weighted_mean

C = 0.25
#                     k0  k1  k2  k3  k4  k5  k6  k7
GT_VIS = np.array([[2, 2, 1, 0, 2, 1, 0, 2]])
PR_VIS = np.array([[2, 0, 2, 2, 1, 1, 0, 2]])
ERRORS = np.array([0.4, 0.1, 0.1, 0.1, 0.1, 0.15, 0.1, 0.05])


def _keypoints():
    gt = np.zeros((1, 8, 3))
    pr = gt.copy()
    pr[0, :, 1] = ERRORS
    return gt, pr


def test_pem_rules():
    cost, weight = pem_terms(*_keypoints(), GT_VIS, PR_VIS, penalty=C)
    # k0 both visible, clipped at C; k1 prediction missing; k2 ground truth occluded; k3 ground
    # truth missing; k4 prediction occluded: all C. k5 both occluded and k6 both missing: left out.
    # k7 both visible: its error.
    np.testing.assert_allclose(cost, [[C, C, C, C, C, 0, 0, 0.05]])
    np.testing.assert_array_equal(weight, [[1, 1, 1, 1, 1, 0, 0, 1]])
    assert weighted_mean(cost, weight) == pytest.approx((5 * C + 0.05) / 6)


def test_pem_penalty_is_configurable():
    cost, _ = pem_terms(*_keypoints(), GT_VIS, PR_VIS, penalty=0.5)
    np.testing.assert_allclose(cost[0, [0, 1, 7]], [0.4, 0.5, 0.05])


def test_mpjpe_counts_occluded_keypoints_on_both_sides():
    errors, weight = mpjpe_terms(*_keypoints(), GT_VIS, PR_VIS)
    np.testing.assert_allclose(errors, ERRORS[None])
    np.testing.assert_array_equal(weight, [[1, 0, 1, 0, 1, 1, 0, 1]])
    assert weighted_mean(errors, weight) == pytest.approx((0.4 + 0.1 + 0.1 + 0.15 + 0.05) / 5)


def test_pck_is_error_at_most_the_threshold_in_metres_over_mpjpe_keypoints():
    hits, weight = pck_terms(*_keypoints(), GT_VIS, PR_VIS, thresholds=(0.1, 0.2))
    assert hits.shape == (2, 1, 8)
    # Counted keypoints k0 (0.4), k2 (0.1), k4 (0.1), k5 (0.15), k7 (0.05).
    assert weighted_mean(hits[0], weight) == pytest.approx(3 / 5)
    assert weighted_mean(hits[1], weight) == pytest.approx(4 / 5)


def test_shapes_are_checked():
    gt, pr = _keypoints()
    with pytest.raises(ValueError, match="differ in shape"):
        pem_terms(gt, pr[:, :4], GT_VIS, PR_VIS)
    with pytest.raises(ValueError, match="visibility"):
        mpjpe_terms(gt, pr, GT_VIS[:, :4], PR_VIS)
    assert np.isnan(weighted_mean(np.zeros(3), np.zeros(3)))
