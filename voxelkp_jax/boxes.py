"""Box geometry shared by data and metrics (plain NumPy; boxes are (cx, cy, cz, l, w, h, heading))."""

import numpy as np

# Corner signs of the BEV rectangle in the box frame, counter-clockwise from front-left.
_CORNER_SIGNS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)


def bev_corners(boxes) -> np.ndarray:
    """The bird's-eye-view corners of `boxes` [..., 7], counter-clockwise: [..., 4, 2] float64.

    `heading` rotates the box's +x (length) axis onto its forward direction.
    """
    boxes = np.asarray(boxes, np.float64)
    local = _CORNER_SIGNS * boxes[..., None, 3:5] / 2                       # [..., 4, 2]
    cos, sin = np.cos(boxes[..., 6])[..., None], np.sin(boxes[..., 6])[..., None]
    x = local[..., 0] * cos - local[..., 1] * sin + boxes[..., None, 0]
    y = local[..., 0] * sin + local[..., 1] * cos + boxes[..., None, 1]
    return np.stack([x, y], axis=-1)
