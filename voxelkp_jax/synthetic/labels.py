"""Labels from the true geometry: tight boxes, points inside boxes, keypoint visibility."""

from __future__ import annotations

import numpy as np

from voxelkp_jax.keypoints import VIS_OCCLUDED, VIS_VISIBLE
from voxelkp_jax.synthetic.primitives import Primitives
from voxelkp_jax.synthetic.raycast import Ground, nearest_hits


def heading_axes(heading: float) -> np.ndarray:
    """[3, 3] rows: the box's forward, left and up unit vectors."""
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def tight_box(prims: Primitives, heading: float) -> np.ndarray:
    """[7] (cx, cy, cz, l, w, h, heading): the smallest box with this heading around all of
    `prims`."""
    if not len(prims):
        raise ValueError("tight_box needs at least one primitive")
    axes = heading_axes(heading)
    along = prims.centres() @ axes.T
    half = prims.half_extents_along(axes)
    lo, hi = (along - half).min(axis=0), (along + half).max(axis=0)
    centre = axes.T @ (0.5 * (lo + hi))
    return np.concatenate([centre, hi - lo, [heading]])


def in_box(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """[N] bool: whether each point [N, 3] lies inside `box` [7] (faces included)."""
    rel = xyz - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    forward = rel[:, 0] * c + rel[:, 1] * s
    left = -rel[:, 0] * s + rel[:, 1] * c
    up = rel[:, 2]
    half = box[3:6] / 2
    return (np.abs(forward) <= half[0]) & (np.abs(left) <= half[1]) & (np.abs(up) <= half[2])


def count_points_in_boxes(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """[M] int: how many points [N, 3] lie inside each box [M, 7].

    Points are sorted by x once, so each box only tests the slice within its bounding circle.
    """
    order = np.argsort(xyz[:, 0], kind="stable")
    xs = xyz[order, 0]
    counts = np.zeros(len(boxes), np.int64)
    for i, box in enumerate(boxes):
        reach = 0.5 * np.hypot(box[3], box[4])
        lo, hi = np.searchsorted(xs, [box[0] - reach, box[0] + reach])
        counts[i] = int(in_box(xyz[order[lo:hi]], box).sum())
    return counts


def keypoint_visibility(origin: np.ndarray, keypoints: np.ndarray, owners: np.ndarray,
                        prims: Primitives,
                        ground: Ground | None, points_xyz: np.ndarray, point_owner: np.ndarray,
                        depth_tolerance: float = 0.15, near_radius: float = 0.25) -> np.ndarray:
    """[M, 14] int8 visibility, VIS_VISIBLE or VIS_OCCLUDED, of each person's true joints.

    A joint is visible when the sensor sees it: the first surface on the line of sight from `origin`
    belongs to the person itself and lies within `depth_tolerance` in front of the joint (joints sit
    inside the limbs), and at least one of the person's own returns lies within `near_radius` of it
    (between the beams, or below the lowest beam, nothing was measured there).

    Args:
      origin: [3] sensor position.
      keypoints: [M, 14, 3] true joint positions.
      owners: [M] the owner id of each person's primitives and returns.
      prims, ground: the scene.
      points_xyz: [N, 3] returns; point_owner: [N] their owners.
    """
    origin = np.asarray(origin, float)
    m, k = keypoints.shape[:2]
    if m == 0:
        return np.zeros((0, k), np.int8)
    gap = keypoints.reshape(-1, 3) - origin
    dist = np.linalg.norm(gap, axis=-1)
    hits = nearest_hits(origin, gap / dist[:, None], prims, ground)
    hit_owner = np.where(hits.index >= 0, prims.owner[np.maximum(hits.index, 0)], -10**9)
    clear = (hit_owner == np.repeat(owners, k)) & (hits.distance >= dist - depth_tolerance)
    near = np.zeros((m, k), bool)
    for i, owner in enumerate(owners):
        own = points_xyz[point_owner == owner]
        if own.size:
            d2 = np.sum((keypoints[i][:, None, :] - own[None]) ** 2, axis=-1)
            near[i] = d2.min(axis=1) <= near_radius ** 2
    return np.where(clear.reshape(m, k) & near, VIS_VISIBLE, VIS_OCCLUDED).astype(np.int8)
