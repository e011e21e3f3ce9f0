"""JAX rotated IoU / DIoU against the metrics' exact NumPy IoU and hand-computed values."""

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax.boxes import (
    axis_aligned_distance_iou,
    bev_corners,
    distance_iou,
    iou3d,
    iou_bev_matrix,
)
from voxelkp_jax.metrics import iou_3d_matrix


def _random_boxes(rng, n, spread=1.0):
    return np.concatenate([rng.uniform(-spread, spread, (n, 3)), rng.uniform(0.3, 2.5, (n, 3)),
                           rng.uniform(-4, 4, (n, 1))], axis=1)


def _f32(x):
    return jnp.asarray(np.asarray(x, np.float64), jnp.float32)


def _bev_iou_reference(a, b):
    """BEV IoU from the metrics' exact 3D IoU: give both boxes the same z extent."""
    def flat(box):
        return np.concatenate([box[:2], [0.0], box[3:5], [1.0], box[6:]])
    return iou_3d_matrix(flat(a)[None], flat(b)[None])[0, 0]


_IOU3D = jax.jit(iou3d)


def test_iou3d_matches_exact_numpy_iou_on_random_rotated_boxes():
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 400), _random_boxes(rng, 400)
    expected = np.array([iou_3d_matrix(x[None], y[None])[0, 0]
                         for x, y in zip(a, b, strict=True)])
    assert 0.3 < np.mean(expected > 0) < 0.95      # both overlapping and disjoint pairs
    np.testing.assert_allclose(_IOU3D(_f32(a), _f32(b)), expected, atol=1e-5)


def test_identical_boxes_have_iou_one_anywhere_and_disjoint_boxes_zero():
    rng = np.random.default_rng(1)
    boxes = _random_boxes(rng, 64)
    boxes[:, :2] += rng.uniform(-75, 75, (64, 2))   # far from the origin, float32 rounding bites
    np.testing.assert_allclose(_IOU3D(_f32(boxes), _f32(boxes)), 1.0, atol=1e-6)
    np.testing.assert_allclose(jax.jit(distance_iou)(_f32(boxes), _f32(boxes)), 1.0, atol=1e-6)
    apart = boxes + np.array([0, 0, 3.0, 0, 0, 0, 0])                # stacked, no z overlap
    np.testing.assert_array_equal(_IOU3D(_f32(boxes), _f32(apart)), 0.0)
    beside = boxes + np.array([4.0, 0, 0, 0, 0, 0, 0])                 # no BEV overlap
    np.testing.assert_array_equal(_IOU3D(_f32(boxes), _f32(beside)), 0.0)


def test_hand_computed_ious():
    unit = np.array([0, 0, 0, 1, 1, 1, 0.0])
    octagon = 2 * (np.sqrt(2) - 1)                  # unit square and itself turned by 45 degrees
    cases = [
        (unit + [0.5, 0, 0, 0, 0, 0, 0], 1 / 3),                     # half overlap: 0.5 / 1.5
        (np.array([0, 0, 0, 2, 2, 2, 0.0]), 1 / 8),                  # nested
        (unit + [0, 0, 0, 0, 0, 0, np.pi / 2], 1.0),                 # square turned by 90 degrees
        (unit + [1.0, 0, 0, 0, 0, 0, 0], 0.0),                       # touching faces
        (unit + [0, 0, 0, 0, 0, 0, np.pi / 4], octagon / (2 - octagon)),
    ]
    others, expected = zip(*cases, strict=True)
    np.testing.assert_allclose(_IOU3D(_f32(unit), _f32(others)), expected, atol=1e-6)


def test_iou3d_broadcasts_and_bev_matrix_matches_pairs():
    rng = np.random.default_rng(2)
    a, b = _random_boxes(rng, 5), _random_boxes(rng, 7)
    pairwise = _IOU3D(_f32(a)[:, None], _f32(b)[None])
    assert pairwise.shape == (5, 7)
    np.testing.assert_allclose(pairwise, iou_3d_matrix(a, b), atol=1e-5)
    expected = np.array([[_bev_iou_reference(x, y) for y in b] for x in a])
    np.testing.assert_allclose(jax.jit(iou_bev_matrix)(_f32(a), _f32(b)), expected, atol=1e-5)


def test_distance_iou_penalty_uses_the_rotated_enclosing_box():
    a = np.array([0, 0, 0, 2, 1, 1, 0.0])
    b = np.array([3, 0, 0, 2, 1, 1, np.pi / 2])
    corners = np.concatenate([bev_corners(a), bev_corners(b)])
    extent = np.ptp(corners, axis=0)
    expected = 0.0 - 9.0 / (extent @ extent + 1.0)
    np.testing.assert_allclose(jax.jit(distance_iou)(_f32(a), _f32(b)), expected, atol=1e-6)


def test_axis_aligned_distance_iou_ignores_the_heading():
    # 2 x 1 x 1 at the origin against 2 x 2 x 1 shifted by (1, 0.5, 0.5): overlap 1 x 1 x 0.5.
    a = np.array([0, 0, 0, 2, 1, 1, 0.0])
    b = np.array([1, 0.5, 0.5, 2, 2, 1, 0.0])
    iou = 0.5 / (2 + 4 - 0.5)
    enclosing = np.array([3.0, 2.0, 1.5])         # x -1..2, y -1..1, z -0.5..1
    expected = iou - 1.5 / (enclosing @ enclosing)
    diou = jax.jit(axis_aligned_distance_iou)
    for heading_a, heading_b in [(0.0, 0.0), (0.7, -2.0), (np.pi, np.pi / 2)]:
        turned_a, turned_b = a.copy(), b.copy()
        turned_a[6], turned_b[6] = heading_a, heading_b
        np.testing.assert_allclose(diou(_f32(turned_a), _f32(turned_b)), expected, atol=1e-6)
    grad = jax.grad(axis_aligned_distance_iou)(_f32(a) + 0.1, _f32(b))
    assert float(grad[6]) == 0.0 and np.all(np.isfinite(grad))
    np.testing.assert_allclose(diou(_f32(a), _f32(a)), 1.0, atol=1e-6)


def test_gradients_are_finite_on_degenerate_pairs():
    rng = np.random.default_rng(3)
    box = _random_boxes(rng, 1)[0]
    zero = box * np.array([1, 1, 1, 0, 0, 0, 1])
    along = np.array([np.cos(box[6]), np.sin(box[6]), 0, 0, 0, 0, 0])
    pairs = {
        "identical": (box, box),
        "touching": (box, box + box[3] * along),
        "disjoint": (box, box + 10 * along),
        "nested": (box, box * np.array([1, 1, 1, 0.5, 0.5, 0.5, 1])),
        "shared edge line": (np.array([0, 0, 0, 2, 1, 1, 0.0]),
                             np.array([1.0, 0, 0, 1, 1, 1, 0.0])),
        "both zero-size": (zero, zero),
        "one zero-size": (zero, box),
        "zero width": (box * np.array([1, 1, 1, 1, 0, 1, 1]), box),
    }
    a, b = (_f32([pair[k] for pair in pairs.values()]) for k in (0, 1))

    def values_and_grads(a, b):
        results = {}
        for name, fn in {"iou3d": iou3d, "distance_iou": distance_iou,
                         "axis_aligned_distance_iou": axis_aligned_distance_iou,
                         "bev": lambda x, y: iou_bev_matrix(x[None], y[None])[0, 0]}.items():
            pair_fn = jax.vmap(jax.value_and_grad(fn, argnums=(0, 1)))
            results[name] = pair_fn(a, b)
        return results

    for fn_name, (value, grads) in jax.jit(values_and_grads)(a, b).items():
        for row, pair_name in enumerate(pairs):
            assert np.isfinite(value[row]), (fn_name, pair_name)
            assert np.isfinite(grads[0][row]).all() and np.isfinite(grads[1][row]).all(), \
                (fn_name, pair_name)
    expected = {"identical": 1.0, "touching": 0.0, "disjoint": 0.0, "nested": 0.125,
                "shared edge line": 0.2, "both zero-size": 0.0, "one zero-size": 0.0,
                "zero width": 0.0}
    np.testing.assert_allclose(_IOU3D(a, b), list(expected.values()), atol=1e-6)


def test_iou3d_gradient_matches_finite_differences_of_the_exact_iou():
    rng = np.random.default_rng(4)
    a, b = _random_boxes(rng, 1, 0.3)[0], _random_boxes(rng, 1, 0.3)[0]
    assert iou_3d_matrix(a[None], b[None])[0, 0] > 0.05
    step = 1e-5
    numeric = np.array([(iou_3d_matrix((a + step * e)[None], b[None])[0, 0]
                         - iou_3d_matrix((a - step * e)[None], b[None])[0, 0]) / (2 * step)
                        for e in np.eye(7)])
    analytic = jax.jit(jax.grad(iou3d))(_f32(a), _f32(b))
    np.testing.assert_allclose(analytic, numeric, atol=2e-3)
