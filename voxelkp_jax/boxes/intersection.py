"""The overlap area of two rotated BEV rectangles in JAX, jit-able, batched by broadcasting, with
finite gradients for every pair (identical, touching, disjoint, nested, zero-size).

The intersection of two convex rectangles is a convex polygon whose vertices come from a fixed set
of 24 candidates: the 4 + 4 corners and the 16 crossings of their edge lines, each kept when it lies
in both rectangles. Masking a fixed candidate set instead of clipping a vertex list keeps every
shape static and every step element-wise, and it cannot overflow a vertex budget when edges coincide
(identical boxes put every corner on the other's boundary). The kept vertices are ordered by angle
about their mean and the area is the shoelace sum; the ordering carries no gradient, the area's
gradient flows into the vertices and from them into the boxes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Corner signs of the BEV rectangle in the box frame, counter-clockwise from front-left (the same
# order as `frames.bev_corners`).
_CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
# How far outside a rectangle, relative to the pair's largest side, a candidate may lie and still
# count: float32 rounding puts the corners of identical boxes on either side of the boundary.
_INSIDE_TOLERANCE = 1e-5
# Edge lines closer to parallel than this (|sin| of their angle, or an absolute floor in m^2 on the
# cross product) have no crossing; a crossing of nearly parallel lines would divide by almost zero.
_PARALLEL_SIN = 1e-7
_PARALLEL_FLOOR = 1e-12


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _rotation(heading: jax.Array) -> tuple[jax.Array, jax.Array]:
    return jnp.cos(heading), jnp.sin(heading)


def rectangle_corners(centre: jax.Array, size: jax.Array, heading: jax.Array) -> jax.Array:
    """Corners of BEV rectangles, counter-clockwise from front-left.

    Args:
      centre: [..., 2] (x, y).
      size: [..., 2] (l, w).
      heading: [...], rotates +x onto the length axis.
    Returns:
      [..., 4, 2].
    """
    local = jnp.asarray(_CORNER_SIGNS, centre.dtype) * size[..., None, :] / 2
    cos, sin = _rotation(heading[..., None])
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return jnp.stack([x, y], axis=-1) + centre[..., None, :]


def _inside(points: jax.Array, centre: jax.Array, size: jax.Array, heading: jax.Array,
            tolerance: jax.Array) -> jax.Array:
    """[..., P] bool: `points` [..., P, 2] within `tolerance` [...] of the rectangle or in it."""
    rel = points - centre[..., None, :]
    cos, sin = _rotation(heading[..., None])
    u = rel[..., 0] * cos + rel[..., 1] * sin
    v = -rel[..., 0] * sin + rel[..., 1] * cos
    half = size[..., None, :] / 2 + tolerance[..., None, None]
    return (jnp.abs(u) <= half[..., 0]) & (jnp.abs(v) <= half[..., 1])


def _line_crossings(corners_a: jax.Array, corners_b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Crossings of every edge line of `corners_a` [..., 4, 2] with every one of `corners_b`:
    points [..., 16, 2] and [..., 16] bool (False for parallel lines)."""
    start_a = corners_a[..., :, None, :]
    along_a = (jnp.roll(corners_a, -1, axis=-2) - corners_a)[..., :, None, :]
    start_b = corners_b[..., None, :, :]
    along_b = (jnp.roll(corners_b, -1, axis=-2) - corners_b)[..., None, :, :]
    denominator = _cross(along_a, along_b)                                    # [..., 4, 4]
    lengths = jnp.linalg.norm(along_a, axis=-1) * jnp.linalg.norm(along_b, axis=-1)
    crosses = jnp.abs(denominator) > jnp.maximum(_PARALLEL_SIN * lengths, _PARALLEL_FLOOR)
    # Guarded twice (jnp.where before and after) so that parallel lines get a zero gradient, not
    # a NaN from 0 / 0.
    safe_denominator = jnp.where(crosses, denominator, 1.0)
    t = jnp.where(crosses, _cross(start_b - start_a, along_b) / safe_denominator, 0.0)
    points = start_a + t[..., None] * along_a
    batch = points.shape[:-3]
    return points.reshape(*batch, 16, 2), crosses.reshape(*batch, 16)


def _pseudo_angle(offsets: jax.Array) -> jax.Array:
    """A monotonic stand-in for atan2 of `offsets` [..., 2], in (-2, 2], 0 for the zero vector;
    cheaper than atan2 and enough to order vertices by angle."""
    x, y = offsets[..., 0], offsets[..., 1]
    norm = jnp.abs(x) + jnp.abs(y)
    ratio = 1 - x / jnp.where(norm > 0, norm, 1.0)
    return jnp.where(norm > 0, jnp.where(y < 0, -ratio, ratio), 0.0)


def _polygon_area(points: jax.Array, mask: jax.Array) -> jax.Array:
    """Area [...] of the convex polygon whose vertices are `points` [..., P, 2] where `mask`
    [..., P]; duplicate vertices and fewer than three vertices are fine."""
    count = jnp.sum(mask, axis=-1, keepdims=True)
    mean = jnp.sum(jnp.where(mask[..., None], points, 0.0), axis=-2) / jnp.maximum(count, 1)
    offsets = points - jax.lax.stop_gradient(mean)[..., None, :]
    angle = jnp.where(mask, _pseudo_angle(jax.lax.stop_gradient(offsets)), jnp.inf)
    order = jnp.argsort(angle, axis=-1)
    ordered = jnp.take_along_axis(offsets, order[..., None], axis=-2)
    ordered_mask = jnp.take_along_axis(mask, order, axis=-1)
    # Masked slots repeat the first vertex: zero-length edges that close the ring.
    ordered = jnp.where(ordered_mask[..., None], ordered, ordered[..., :1, :])
    following = jnp.roll(ordered, -1, axis=-2)
    # The trapezoid form of the shoelace sum: a repeated vertex adds exactly 0 (x y' - x' y can
    # leave a rounding residue when the compiler fuses it into a multiply-add).
    twice_area = jnp.sum((ordered[..., 0] + following[..., 0])
                         * (following[..., 1] - ordered[..., 1]), axis=-1)
    return jnp.maximum(twice_area, 0.0) / 2


def bev_intersection_area(a: jax.Array, b: jax.Array) -> jax.Array:
    """Overlap area of the BEV rectangles of box pairs.

    Args:
      a, b: [..., 7] boxes (cx, cy, cz, l, w, h, heading), broadcast against each other; only
        x, y, l, w and heading are read.
    Returns:
      [...] float, square metres.
    """
    a, b = jnp.broadcast_arrays(jnp.asarray(a), jnp.asarray(b))
    # Work about the pair's midpoint: float32 rounding then scales with the boxes, not with their
    # distance from the sensor. The area does not depend on the origin: the shift has no gradient.
    midpoint = jax.lax.stop_gradient((a[..., :2] + b[..., :2]) / 2)
    centre_a, centre_b = a[..., :2] - midpoint, b[..., :2] - midpoint
    size_a, size_b = a[..., 3:5], b[..., 3:5]
    corners_a = rectangle_corners(centre_a, size_a, a[..., 6])
    corners_b = rectangle_corners(centre_b, size_b, b[..., 6])
    crossings, crosses = _line_crossings(corners_a, corners_b)
    candidates = jnp.concatenate([corners_a, corners_b, crossings], axis=-2)    # [..., 24, 2]
    largest_side = jnp.maximum(jnp.max(size_a, axis=-1), jnp.max(size_b, axis=-1))
    tolerance = jax.lax.stop_gradient(_INSIDE_TOLERANCE * largest_side)
    in_both = (_inside(candidates, centre_a, size_a, a[..., 6], tolerance)
               & _inside(candidates, centre_b, size_b, b[..., 6], tolerance))
    kept = in_both & jnp.concatenate([jnp.ones(crosses.shape[:-1] + (8,), bool), crosses], -1)
    return _polygon_area(candidates, kept)
