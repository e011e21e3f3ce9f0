import numpy as np
import pytest

from voxelkp_jax.boxes import (
    bev_corners,
    bev_overlap,
    box_to_world,
    first_box_of_point,
    points_in_boxes,
    world_to_box,
    wrap_angle,
)


def _random_boxes(rng, n, spread=3.0):
    return np.concatenate([rng.uniform(-spread, spread, (n, 3)), rng.uniform(0.3, 2.5, (n, 3)),
                           rng.uniform(-4, 4, (n, 1))], axis=1)


def test_box_frame_roundtrip_and_axes():
    box = np.array([1.0, 2.0, 0.5, 2.0, 1.0, 1.0, np.pi / 2])
    np.testing.assert_allclose(world_to_box(np.array([1.0, 3.0, 0.5]), box), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(world_to_box(np.array([0.0, 2.0, 1.5]), box), [0, 1, 1], atol=1e-12)
    rng = np.random.default_rng(0)
    xyz, boxes = rng.normal(size=(20, 3)), _random_boxes(rng, 20)
    np.testing.assert_allclose(box_to_world(world_to_box(xyz, boxes), boxes), xyz, atol=1e-12)


def test_wrap_angle_range():
    angles = wrap_angle(np.linspace(-20, 20, 101))
    assert np.all((angles >= -np.pi) & (angles < np.pi))
    np.testing.assert_allclose(np.cos(angles), np.cos(np.linspace(-20, 20, 101)), atol=1e-12)


def test_points_in_boxes_matches_rotated_reference():
    rng = np.random.default_rng(1)
    boxes = _random_boxes(rng, 5)
    xyz = rng.uniform(-5, 5, (400, 3))
    expected = np.zeros((400, 5), bool)
    for j, (cx, cy, cz, l, w, h, yaw) in enumerate(boxes):
        d = xyz - [cx, cy, cz]
        u = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
        v = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
        expected[:, j] = (abs(u) <= l / 2) & (abs(v) <= w / 2) & (abs(d[:, 2]) <= h / 2)
    np.testing.assert_array_equal(points_in_boxes(xyz, boxes), expected)
    owner = first_box_of_point(xyz, boxes)
    np.testing.assert_array_equal(owner, np.where(expected.any(1), expected.argmax(1), -1))
    assert expected.any() and (owner == -1).any()


def _segments_cross(p, q, r, s):
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    return orient(p, q, r) * orient(p, q, s) < 0 and orient(r, s, p) * orient(r, s, q) < 0


def _inside_polygon(point, corners):
    edges = np.roll(corners, -1, axis=0) - corners
    rel = point - corners
    return np.all(edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0] > 0)


def _overlap_reference(a, b):
    """Convex rectangles overlap iff a vertex of one is strictly inside the other or edges cross."""
    ca, cb = bev_corners(a[None])[0], bev_corners(b[None])[0]
    if any(_inside_polygon(p, cb) for p in ca) or any(_inside_polygon(p, ca) for p in cb):
        return True
    return any(_segments_cross(ca[i], ca[(i + 1) % 4], cb[j], cb[(j + 1) % 4])
               for i in range(4) for j in range(4))


def test_bev_overlap_matches_vertex_and_edge_reference():
    rng = np.random.default_rng(2)
    a, b = _random_boxes(rng, 30, spread=2.0), _random_boxes(rng, 40, spread=2.0)
    got = bev_overlap(a, b)
    expected = np.array([[_overlap_reference(x, y) for y in b] for x in a])
    np.testing.assert_array_equal(got, expected)
    assert 0.2 < expected.mean() < 0.9


@pytest.mark.parametrize("offset,overlaps", [(0.69, True), (0.72, False)])
def test_bev_overlap_of_rotated_boxes_whose_bounding_boxes_overlap(offset, overlaps):
    # Two unit squares turned 45 degrees, displaced along the diagonal: their edges meet at an
    # offset of sqrt(2)/2 per axis, while their axis-aligned bounding boxes overlap up to sqrt(2).
    a = np.array([[0, 0, 0, 1, 1, 1, np.pi / 4]])
    b = np.array([[offset, offset, 0, 1, 1, 1, -np.pi / 4]])
    assert bev_overlap(a, b)[0, 0] == overlaps
    assert bev_overlap(b, a)[0, 0] == overlaps


def test_bev_corners_are_the_rotated_box_corners_counter_clockwise():
    box = np.array([1.0, 2.0, 0.5, 4.0, 2.0, 1.5, np.pi / 2])
    np.testing.assert_allclose(bev_corners(box), [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
    boxes = np.stack([box, box])
    assert bev_corners(boxes).shape == (2, 4, 2)
    np.testing.assert_allclose(bev_corners(boxes)[1], bev_corners(box))
