"""Which points lie in which boxes, and which boxes overlap, on the host (NumPy)."""

from __future__ import annotations

import numpy as np

from voxelkp_jax.boxes.frames import bev_corners, world_to_box


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which points lie inside which boxes (faces included).

    Args:
      xyz: [N, 3] point coordinates.
      boxes: [M, 7] boxes.
    Returns:
      [N, M] bool.
    """
    # Boxes are small against a frame: sort the points by x once, and test each box only against the
    # points within its BEV circumradius in x (plus a margin for rounding).
    inside = np.zeros((len(xyz), len(boxes)), bool)
    order = np.argsort(xyz[:, 0])
    sorted_x = xyz[order, 0]
    reach = np.hypot(boxes[:, 3], boxes[:, 4]) / 2 + 1e-3
    starts = np.searchsorted(sorted_x, boxes[:, 0] - reach, side="left")
    stops = np.searchsorted(sorted_x, boxes[:, 0] + reach, side="right")
    for j, box in enumerate(boxes):
        candidates = order[starts[j]:stops[j]]
        local = world_to_box(xyz[candidates], box)
        inside[candidates, j] = np.all(np.abs(local) <= box[3:6] / 2, axis=-1)
    return inside


def first_box_of_point(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """[N] int: the lowest-index box containing each point of `xyz` [N, 3], or -1 when none does.

    Per-object transforms move each point with exactly one box, so a point in two overlapping boxes
    belongs to the first.
    """
    if len(boxes) == 0:
        return np.full(len(xyz), -1)
    inside = points_in_boxes(xyz, boxes)
    return np.where(inside.any(axis=1), inside.argmax(axis=1), -1)


def bev_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether the rotated BEV rectangles of `a` [M, 7] and `b` [K, 7] overlap with positive area.

    Separating-axis test: two convex polygons are disjoint exactly when their projections onto one
    of the polygons' edge normals do not overlap. Rectangles that only touch do not overlap.

    Returns:
      [M, K] bool.
    """
    corners_a, corners_b = bev_corners(a), bev_corners(b)
    pair_shape = (len(a), len(b), 2, 2)
    axes = np.concatenate([np.broadcast_to(_edge_normals(a)[:, None], pair_shape),
                           np.broadcast_to(_edge_normals(b)[None, :], pair_shape)], axis=2)
    proj_a = np.einsum("mcd,mkad->mkac", corners_a, axes)
    proj_b = np.einsum("kcd,mkad->mkac", corners_b, axes)
    separated = (proj_a.max(-1) <= proj_b.min(-1)) | (proj_b.max(-1) <= proj_a.min(-1))
    return ~separated.any(axis=-1)


def _edge_normals(boxes: np.ndarray) -> np.ndarray:
    """[M, 2, 2] unit normals of a BEV rectangle's two edge directions (heading and across it)."""
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    return np.stack([np.stack([cos, sin], -1), np.stack([-sin, cos], -1)], axis=1)
