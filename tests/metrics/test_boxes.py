"""Box shift (official heading sign), object scale, rotated 3D IoU against Monte Carlo sampling."""

import numpy as np
import pytest

from voxelkp_jax.metrics import box_displacement, intersection_volume, iou_3d_matrix, object_scale

# A thin box along its heading: 2 m long, 0.2 m wide, at 45 degrees.
DIAGONAL_BOX = np.array([0.0, 0.0, 0.0, 2.0, 0.2, 10.0, np.pi / 4])


def test_shift_uses_the_official_heading_sign():
    # With the usual convention (0.6, 0.6) lies on the box's long axis and (0.6, -0.6) outside.
    # Upstream rotates points by +heading into the box frame, which mirrors that: the first is
    # 0.8485 - 0.1 m outside across the width and the second is inside.
    points = np.array([[0.6, 0.6, 0.0], [0.6, -0.6, 0.0]])
    shift = box_displacement(points, DIAGONAL_BOX)
    np.testing.assert_allclose(np.linalg.norm(shift, axis=-1), [0.6 * np.sqrt(2) - 0.1, 0.0],
                               atol=1e-12)
    np.testing.assert_allclose(box_displacement(points + shift, DIAGONAL_BOX), 0.0, atol=1e-12)


def test_shift_is_zero_inside_and_per_axis_outside_an_axis_aligned_box():
    box = np.array([1.0, 2.0, 3.0, 2.0, 4.0, 6.0])  # no heading: axis-aligned
    points = np.array([[1.5, 2.5, 3.5], [3.0, 2.0, 7.0], [-1.0, -1.0, 3.0]])
    np.testing.assert_allclose(box_displacement(points, box), [[0, 0, 0], [-1, 0, -1], [1, 1, 0]])


def test_shift_z_is_measured_from_the_box_centre():
    box = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 0.3])
    np.testing.assert_allclose(box_displacement(np.array([[0.0, 0.0, 2.5]]), box), [[0, 0, -0.5]],
                               atol=1e-12)


def test_shift_broadcasts_boxes_over_points_and_rejects_bad_shapes():
    boxes = np.array([[0.0, 0, 0, 1, 1, 1, 0], [5.0, 0, 0, 1, 1, 1, 0]])
    points = np.zeros((2, 4, 3))
    assert box_displacement(points, boxes).shape == (2, 4, 3)
    np.testing.assert_allclose(box_displacement(points, boxes)[1, :, 0], 4.5)
    with pytest.raises(ValueError, match="6 .*7"):
        box_displacement(points, np.zeros((2, 5)))


def test_object_scale_is_sqrt_area_in_2d_and_cbrt_volume_in_3d():
    np.testing.assert_allclose(object_scale(np.array([[0, 0, 4.0, 9.0]])), [6.0])
    np.testing.assert_allclose(object_scale(np.array([[0, 0, 0, 2.0, 4.0, 1.0, 0.7]])), [2.0])


def _inside(points, box):
    """Usual convention: world point -> box frame by R(-heading)."""
    cos, sin = np.cos(box[6]), np.sin(box[6])
    d = points - box[:3]
    local = np.stack([cos * d[:, 0] + sin * d[:, 1], -sin * d[:, 0] + cos * d[:, 1], d[:, 2]],
                     axis=1)
    return np.all(np.abs(local) <= box[3:6] / 2, axis=1)


def _monte_carlo_intersection(box_a, box_b, rng, samples):
    local = (rng.random((samples, 3)) - 0.5) * box_a[3:6]
    cos, sin = np.cos(box_a[6]), np.sin(box_a[6])
    world = np.stack([cos * local[:, 0] - sin * local[:, 1], sin * local[:, 0] + cos * local[:, 1],
                      local[:, 2]], axis=1) + box_a[:3]
    return np.prod(box_a[3:6]) * _inside(world, box_b).mean()


def test_intersection_matches_monte_carlo_on_random_rotated_pairs():
    rng = np.random.default_rng(0)
    samples = 200_000
    # 5 standard deviations of a sampled fraction, at its worst (p = 1/2).
    tolerance_fraction = 5 * 0.5 / np.sqrt(samples)
    for _ in range(20):
        box_a = np.r_[rng.uniform(-0.5, 0.5, 3), rng.uniform(0.3, 2.0, 3), rng.uniform(-3.2, 3.2)]
        box_b = np.r_[box_a[:3] + rng.uniform(-0.6, 0.6, 3), rng.uniform(0.3, 2.0, 3),
                      rng.uniform(-3.2, 3.2)]
        reference = _monte_carlo_intersection(box_a, box_b, rng, samples)
        exact = intersection_volume(box_a, box_b)
        assert abs(exact - reference) <= tolerance_fraction * np.prod(box_a[3:6]), (box_a, box_b)
        assert exact == pytest.approx(intersection_volume(box_b, box_a), rel=1e-9, abs=1e-12)


def test_iou_hand_worked_cases():
    base = np.array([0.0, 0, 0, 2, 2, 2, 0])
    shifted = base + [1, 0, 0, 0, 0, 0, 0]
    above = base + [0, 0, 3, 0, 0, 0, 0]
    far = base + [10, 0, 0, 0, 0, 0, 0]
    iou = iou_3d_matrix(np.stack([base]), np.stack([base, shifted, above, far]))
    np.testing.assert_allclose(iou, [[1.0, 4 / 12, 0.0, 0.0]], atol=1e-12)
    # A quarter turn swaps length and width.
    box = np.array([[0.3, -0.2, 0.5, 3.0, 1.0, 1.5, 0.2]])
    turned = box[:, [0, 1, 2, 4, 3, 5, 6]] + [0, 0, 0, 0, 0, 0, np.pi / 2]
    other = np.array([[0.8, 0.1, 0.4, 1.2, 2.0, 1.0, -0.4]])
    np.testing.assert_allclose(iou_3d_matrix(box, other), iou_3d_matrix(turned, other), rtol=1e-9)
    # Rotating a square by 45 degrees about its centre: the octagon of area 8 (sqrt(2) - 1) for
    # side 2.
    diamond = base + [0, 0, 0, 0, 0, 0, np.pi / 4]
    inter = 8 * (np.sqrt(2) - 1) * 2
    np.testing.assert_allclose(iou_3d_matrix(base[None], diamond[None]), [[inter / (16 - inter)]],
                               rtol=1e-9)


def test_iou_matrix_shapes_and_errors():
    assert iou_3d_matrix(np.zeros((0, 7)), np.array([[0.0, 0, 0, 1, 1, 1, 0]])).shape == (0, 1)
    with pytest.raises(ValueError, match="positive sizes"):
        iou_3d_matrix(np.array([[0.0, 0, 0, 0, 1, 1, 0]]), np.zeros((0, 7)))
    with pytest.raises(ValueError, match=r"\[N, 7\]"):
        iou_3d_matrix(np.zeros((2, 6)), np.zeros((0, 7)))
