"""Box geometry of the keypoint metrics: the shift that moves a point into a box, the object scale.

This stays here instead of in `voxelkp_jax.boxes` because it follows the official Waymo metrics'
heading sign (see `box_displacement`), which is the inverse of the rest of the project's box frame,
and the 2D boxes of the COCO-style OKS fixtures; the scores must match upstream, not our frame.

A box over D-dimensional points is `(centre[D], size[D])`, optionally followed by a heading:
`[..., 2D]` is axis-aligned, `[..., 2D + 1]` is rotated about z. For 3D that is
`(cx, cy, cz, l, w, h[, heading])`; for 2D (the COCO-style OKS fixtures)
`(cx, cy, w, h[, heading])`.
"""

import numpy as np


def _split_boxes(boxes: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    if boxes.shape[-1] not in (2 * dims, 2 * dims + 1):
        raise ValueError(f"boxes over {dims}D points need {2 * dims} (axis-aligned) or "
                         f"{2 * dims + 1} (with heading) values in the last axis, "
                         f"got shape {list(boxes.shape)}")
    heading = boxes[..., 2 * dims] if boxes.shape[-1] == 2 * dims + 1 else None
    return boxes[..., :dims], boxes[..., dims:2 * dims], heading


def _rotate_xy(points: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Rotates x, y of `points [..., P, D]` by `heading [...]` anticlockwise; other axes stay."""
    cos, sin = np.cos(heading)[..., None], np.sin(heading)[..., None]
    x, y = points[..., 0], points[..., 1]
    rotated = points.copy()
    rotated[..., 0] = cos * x - sin * y
    rotated[..., 1] = sin * x + cos * y
    return rotated


def box_displacement(points, boxes) -> np.ndarray:
    """The shift that moves each point to the closest point of its box (zero inside the box).

    Follows the official Waymo metrics including their heading sign: a point enters the box frame as
    `R(+heading) (p - c)`, `R(t) = [[cos t, -sin t], [sin t, cos t]]`, which is the inverse of the
    usual world-to-box rotation. The length of the shift is the same in both frames; it is returned
    in the input frame, as upstream does.

    Args:
      points: [..., P, D] float, D = 2 or 3.
      boxes: [..., 2D] or [..., 2D + 1] float, one box per leading index, broadcast over the P
      points.

    Returns:
      [..., P, D] float64, `points + shift` lies in the box.
    """
    points = np.asarray(points, np.float64)
    boxes = np.asarray(boxes, np.float64)
    if points.ndim < 2 or points.shape[-1] not in (2, 3):
        raise ValueError(f"points must be [..., P, 2 or 3], got shape {list(points.shape)}")
    centre, size, heading = _split_boxes(boxes, points.shape[-1])
    local = points - centre[..., None, :]
    if heading is not None:
        local = _rotate_xy(local, heading)
    half = size[..., None, :] / 2
    shift_local = np.clip(local, -half, half) - local
    if heading is None:
        return shift_local
    return _rotate_xy(shift_local, -heading)


def object_scale(boxes) -> np.ndarray:
    """Square root of the box area (2D) or cube root of its volume (3D): [..., 2D(+1)] -> [...].

    `boxes` must hold sizes only up to the heading; D is read from the last axis
    (4/5 -> 2D, 6/7 -> 3D).
    """
    boxes = np.asarray(boxes, np.float64)
    dims = {4: 2, 5: 2, 6: 3, 7: 3}.get(boxes.shape[-1])
    if dims is None:
        raise ValueError(f"boxes must have 4 or 5 (2D) or 6 or 7 (3D) values, "
                         f"got shape {list(boxes.shape)}")
    return np.prod(boxes[..., dims:2 * dims], axis=-1) ** (1.0 / dims)
