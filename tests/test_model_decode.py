"""Decoding head rows into boxes and keypoints, and `decode` into Detections."""

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax.model.decode import decode_boxes, decode_keypoints
from voxelkp_jax.model.predictions import HEAD_WIDTHS, HeadGrid

GRID = HeadGrid.from_voxelization((-25.6, -12.8, -2.0, 25.6, 12.8, 4.0), (0.1, 0.2, 0.1))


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
    np.testing.assert_allclose(keypoints, np.stack([x[..., 1:], y[..., 1:], heads["loc_z"][..., 1:]],
                                                   -1), rtol=1e-6, atol=1e-5)
    naive3d_coords = np.insert(coords, 1, 7, axis=-1)          # (b, z, y, x) reads the same x, y
    np.testing.assert_array_equal(decode_boxes(heads, naive3d_coords, GRID), boxes)


def test_decoded_box_gradient_is_finite_without_a_rotation():
    heads = {name: jnp.zeros((width,)) for name, width in HEAD_WIDTHS.items()}
    coords = jnp.array([0, 3, 4], jnp.int32)
    grads = jax.grad(lambda h: decode_boxes(h, coords, GRID).sum())(heads)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
    assert float(decode_boxes(heads, coords, GRID)[6]) == 0.0
