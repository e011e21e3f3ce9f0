"""Ground footprints (oriented rectangles) of placed objects, so new ones do not overlap them."""

from __future__ import annotations

import numpy as np


def _corners(rect: np.ndarray) -> np.ndarray:
    """[4, 2] corners of a rectangle (cx, cy, length, width, heading)."""
    cx, cy, l, w, h = rect
    c, s = np.cos(h), np.sin(h)
    local = np.array([[l, w], [l, -w], [-l, -w], [-l, w]]) / 2
    return local @ np.array([[c, s], [-s, c]]) + (cx, cy)


class Footprints:
    """A growing set of rectangles with a separating-axis overlap test."""

    def __init__(self):
        self._corners: list[np.ndarray] = []

    def add(self, rect) -> None:
        self._corners.append(_corners(np.asarray(rect, float)))

    def overlaps(self, rect, margin: float = 0.0) -> bool:
        """Whether `rect` (cx, cy, l, w, heading), grown by `margin`, touches a stored one."""
        if not self._corners:
            return False
        rect = np.asarray(rect, float) + (0, 0, 2 * margin, 2 * margin, 0)
        new = _corners(rect)
        old = np.stack(self._corners)  # [R, 4, 2]
        new_edges = np.broadcast_to(new[[1, 3]] - new[[0, 0]], (len(old), 2, 2))
        edges = np.concatenate([old[:, [1, 3]] - old[:, [0, 0]], new_edges], axis=1)
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # [R, 4, 2]
        proj_old = np.einsum("rcd,rad->rac", old, normals)
        proj_new = np.einsum("cd,rad->rac", new, normals)
        separated = (proj_old.max(-1) < proj_new.min(-1)) | (proj_new.max(-1) < proj_old.min(-1))
        return bool(np.any(~separated.any(axis=1)))
