"""IoU of rotated boxes in JAX: 3D IoU and distance-IoU of box pairs (rotated, and the released
axis-aligned one), the BEV IoU matrix.

Boxes are `(cx, cy, cz, l, w, h, heading)` [..., 7] in metres and radians. Every function is
jit-able, element-wise over broadcast pairs, and finite with finite gradients for identical,
touching, disjoint, nested and zero-size boxes (every division is guarded). The IoU target, the DIoU
loss (docs/design.md, Targets and losses) and the decoder's NMS (docs/design.md, Decoding) use them.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from voxelkp_jax.boxes.intersection import bev_intersection_area, rectangle_corners

# Smallest union (m^3 or m^2) or enclosing diagonal^2 (m^2) divided by; below it the pair is
# degenerate (zero-size boxes) and the ratio is taken as 0.
_TINY = 1e-12


def _safe_ratio(numerator: jax.Array, denominator: jax.Array) -> jax.Array:
    positive = denominator > _TINY
    return jnp.where(positive, numerator / jnp.where(positive, denominator, 1.0), 0.0)


def _z_overlap(a: jax.Array, b: jax.Array) -> jax.Array:
    top = jnp.minimum(a[..., 2] + a[..., 5] / 2, b[..., 2] + b[..., 5] / 2)
    bottom = jnp.maximum(a[..., 2] - a[..., 5] / 2, b[..., 2] - b[..., 5] / 2)
    return jnp.maximum(top - bottom, 0.0)


def _check_boxes(a, b) -> tuple[jax.Array, jax.Array]:
    a, b = jnp.asarray(a), jnp.asarray(b)
    chex.assert_axis_dimension(a, -1, 7)
    chex.assert_axis_dimension(b, -1, 7)
    return jnp.broadcast_arrays(a, b)


def iou3d(a: jax.Array, b: jax.Array) -> jax.Array:
    """3D IoU of rotated box pairs: [..., 7] x [..., 7] (broadcast) -> [...] in [0, 1]."""
    a, b = _check_boxes(a, b)
    intersection = bev_intersection_area(a, b) * _z_overlap(a, b)
    union = jnp.prod(a[..., 3:6], axis=-1) + jnp.prod(b[..., 3:6], axis=-1) - intersection
    return _safe_ratio(intersection, union)


def _enclosing_diagonal_squared(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared diagonal [...] of the axis-aligned box around both rotated boxes (their BEV
    corners in x and y, their floors and roofs in z), so the heading counts."""
    corners = jnp.concatenate([rectangle_corners(a[..., :2], a[..., 3:5], a[..., 6]),
                               rectangle_corners(b[..., :2], b[..., 3:5], b[..., 6])], axis=-2)
    extent_xy = jnp.max(corners, axis=-2) - jnp.min(corners, axis=-2)
    extent_z = (jnp.maximum(a[..., 2] + a[..., 5] / 2, b[..., 2] + b[..., 5] / 2)
                - jnp.minimum(a[..., 2] - a[..., 5] / 2, b[..., 2] - b[..., 5] / 2))
    return jnp.sum(extent_xy ** 2, axis=-1) + extent_z ** 2


def distance_iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """DIoU of rotated box pairs: iou3d - |centre_a - centre_b|^2 / enclosing_diagonal^2.

    [..., 7] x [..., 7] (broadcast) -> [...] in [-1, 1]; the DIoU loss is `1 - distance_iou`. The
    enclosing box is the axis-aligned box around both rotated boxes, so turning a box changes it
    (the released code's enclosing box ignores the heading).
    """
    a, b = _check_boxes(a, b)
    centre_distance_squared = jnp.sum((a[..., :3] - b[..., :3]) ** 2, axis=-1)
    penalty = _safe_ratio(centre_distance_squared, _enclosing_diagonal_squared(a, b))
    return iou3d(a, b) - penalty


def axis_aligned_distance_iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """The released DIoU: both boxes read as axis-aligned (l along x, w along y, heading ignored).

    [..., 7] x [..., 7] (broadcast) -> [...] in [-1, 1]: axis-aligned 3D IoU minus
    |centre_a - centre_b|^2 / enclosing_diagonal^2. The heading takes no part, so the DIoU loss
    sends it no gradient (a box turned by 180 degrees has the same IoU: the term carries no
    front/back signal, and through atan2 of a hedging (cos, sin) its gradient would grow without
    bound).
    """
    a, b = _check_boxes(a, b)
    low = jnp.maximum(a[..., :2] - a[..., 3:5] / 2, b[..., :2] - b[..., 3:5] / 2)
    high = jnp.minimum(a[..., :2] + a[..., 3:5] / 2, b[..., :2] + b[..., 3:5] / 2)
    intersection = jnp.prod(jnp.maximum(high - low, 0.0), axis=-1) * _z_overlap(a, b)
    union = jnp.prod(a[..., 3:6], axis=-1) + jnp.prod(b[..., 3:6], axis=-1) - intersection
    lo = jnp.minimum(a[..., :3] - a[..., 3:6] / 2, b[..., :3] - b[..., 3:6] / 2)
    hi = jnp.maximum(a[..., :3] + a[..., 3:6] / 2, b[..., :3] + b[..., 3:6] / 2)
    diagonal_squared = jnp.sum((hi - lo) ** 2, axis=-1)
    centre_distance_squared = jnp.sum((a[..., :3] - b[..., :3]) ** 2, axis=-1)
    return _safe_ratio(intersection, union) - _safe_ratio(centre_distance_squared,
                                                          diagonal_squared)


def iou_bev_matrix(a: jax.Array, b: jax.Array) -> jax.Array:
    """Rotated BEV IoU of every pair: a [N, 7], b [M, 7] -> [N, M] in [0, 1]."""
    chex.assert_rank([a, b], 2)
    a, b = _check_boxes(a[:, None], b[None, :])
    intersection = bev_intersection_area(a, b)
    union = a[..., 3] * a[..., 4] + b[..., 3] * b[..., 4] - intersection
    # Clipping the polygons of two equal boxes can give an IoU a few ulps above 1 (seen with
    # XLA's optimisations off), which an NMS threshold of 1 must not read as an overlap.
    return jnp.clip(_safe_ratio(intersection, union), 0.0, 1.0)
