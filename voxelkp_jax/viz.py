"""Pictures of frames: a bird's-eye view of points, boxes and skeletons, and 3D close-ups of humans.

Ground truth is drawn in green, predictions in orange. Figures are plain `matplotlib.figure.Figure`
objects rendered with the Agg canvas (no pyplot, no display needed); `save_png` writes atomically.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from voxelkp_jax.atomic import atomic_path
from voxelkp_jax.boxes import bev_corners
from voxelkp_jax.data.frame import CLASS_NAMES, HUMAN, FrameRecord
from voxelkp_jax.keypoints import BONES, EXTRA_BONES, NUM_KEYPOINTS, VIS_VISIBLE

TRUTH_COLOUR = "#1a9850"
PREDICTION_COLOUR = "#f46d43"
OTHER_BOX_COLOUR = "#4575b4"


@dataclasses.dataclass(frozen=True)
class Skeletons:
    """Humans to draw: boxes [K, 7], keypoints [K, 14, 3], visibility [K, 14] (0: not drawn)."""

    boxes: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray

    def __post_init__(self):
        k = np.shape(self.boxes)[0]
        for name, shape in (("boxes", (k, 7)), ("keypoints", (k, NUM_KEYPOINTS, 3)),
                            ("visibility", (k, NUM_KEYPOINTS))):
            if np.shape(getattr(self, name)) != shape:
                got = list(np.shape(getattr(self, name)))
                raise ValueError(f"Skeletons.{name} has shape {got}, "
                                 f"expected {list(shape)}")

    def __len__(self) -> int:
        return int(np.shape(self.boxes)[0])

    @classmethod
    def of_frame(cls, frame: FrameRecord) -> Skeletons:
        """The frame's labelled humans (boxes with keypoints)."""
        sel = (frame.box_class == HUMAN) & frame.has_keypoints
        return cls(frame.boxes[sel], frame.keypoints[sel], frame.visibility[sel])

    @classmethod
    def of(cls, prediction) -> Skeletons:
        """From anything with `boxes`, `keypoints` and `visibility` (e.g. a `FramePrediction`)."""
        return cls(np.asarray(prediction.boxes, float), np.asarray(prediction.keypoints, float),
                   np.asarray(prediction.visibility))


def draw_bev(ax, points: np.ndarray, boxes: np.ndarray, box_class: np.ndarray, truth: Skeletons,
             prediction: Skeletons | None = None, extent: float | None = None,
             centre=(0.0, 0.0)) -> None:
    """Bird's-eye view on `ax`: points coloured by height, boxes, skeletons (truth, predictions).

    Args:
      points: [N, >=3]; boxes: [M, 7]; box_class: [M] (humans green, other classes blue).
      extent: half width of the square shown around `centre`, metres; default fits the humans.
    """
    if extent is None:
        far = np.abs(truth.boxes[:, :2] - centre).max() if len(truth) else 20.0
        extent = float(np.clip(far + 5.0, 15.0, 75.0))
    x0, y0 = centre
    near = (np.abs(points[:, 0] - x0) < extent) & (np.abs(points[:, 1] - y0) < extent)
    z = np.clip(points[near, 2], -1.0, 4.0)
    ax.scatter(points[near, 0], points[near, 1], c=z, s=0.3 if extent < 40 else 0.1, cmap="viridis",
               linewidths=0, rasterized=True)
    for box, cls in zip(boxes, box_class, strict=True):
        colour = TRUTH_COLOUR if cls == HUMAN else OTHER_BOX_COLOUR
        _box_outline(ax, box, colour, lw=0.8)
    _bev_skeletons(ax, truth, TRUTH_COLOUR)
    if prediction is not None:
        for box in prediction.boxes:
            _box_outline(ax, box, PREDICTION_COLOUR, lw=0.8, ls="--")
        _bev_skeletons(ax, prediction, PREDICTION_COLOUR)
    ax.set_xlim(x0 - extent, x0 + extent)
    ax.set_ylim(y0 - extent, y0 + extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")


def _box_outline(ax, box, colour, **style) -> None:
    corners = bev_corners(box)
    ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor=colour, **style))
    front = corners[[0, 3]].mean(axis=0)
    ax.plot([box[0], front[0]], [box[1], front[1]], color=colour, lw=style.get("lw", 1.0))


def _bones(visibility: np.ndarray):
    """The bones (and extra bones) whose two keypoints are both labelled."""
    return [(a, b) for a, b in BONES + EXTRA_BONES if visibility[a] > 0 and visibility[b] > 0]


def _bev_skeletons(ax, skeletons: Skeletons, colour) -> None:
    for kp, vis in zip(skeletons.keypoints, skeletons.visibility, strict=True):
        for a, b in _bones(vis):
            ax.plot(kp[[a, b], 0], kp[[a, b], 1], color=colour, lw=0.6)


def draw_closeup(ax, points: np.ndarray, box: np.ndarray, truth_kp: np.ndarray | None,
                 truth_vis: np.ndarray | None, pred_kp: np.ndarray | None = None,
                 pred_vis: np.ndarray | None = None,
                 title: str = "", box_colour: str = TRUTH_COLOUR) -> None:
    """3D view on `ax` (a 3D axes) of one human: nearby points, true and predicted skeletons (None:
    not drawn) and `box` in `box_colour`.

    Visible keypoints are filled dots, occluded ones hollow; missing ones are not drawn.
    """
    margin = 0.3
    reach = np.hypot(box[3], box[4]) / 2 + margin
    near = (np.abs(points[:, 0] - box[0]) < reach) & (np.abs(points[:, 1] - box[1]) < reach) & \
        (np.abs(points[:, 2] - box[2]) < box[5] / 2 + margin)
    # Sparse (far) people get bigger dots so that their few returns stay visible.
    size = float(np.clip(1500.0 / max(int(near.sum()), 1), 1.5, 10.0))
    ax.scatter(points[near, 0], points[near, 1], points[near, 2], s=size, c="0.4", alpha=0.5,
               depthshade=False, linewidths=0)
    _box_wireframe(ax, box, box_colour)
    for kp, vis, colour in ((truth_kp, truth_vis, TRUTH_COLOUR),
                            (pred_kp, pred_vis, PREDICTION_COLOUR)):
        if kp is None:
            continue
        for a, b in _bones(vis):
            ax.plot(kp[[a, b], 0], kp[[a, b], 1], kp[[a, b], 2], color=colour, lw=2.0)
        shown = vis > 0
        visible = vis == VIS_VISIBLE
        ax.scatter(*kp[shown & visible].T, s=14, c=colour, depthshade=False)
        ax.scatter(*kp[shown & ~visible].T, s=14, facecolors="none", edgecolors=colour,
                   depthshade=False)
    half = max(box[3], box[4], box[5]) / 2 + margin
    ax.set_xlim(box[0] - half, box[0] + half)
    ax.set_ylim(box[1] - half, box[1] + half)
    ax.set_zlim(box[2] - half, box[2] + half)
    ax.set_box_aspect((1, 1, 1))
    # Seen from the sensor's side (the origin), turned a little for depth.
    ax.view_init(elev=15, azim=np.rad2deg(np.arctan2(-box[1], -box[0])) + 30)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def _box_wireframe(ax, box: np.ndarray, colour) -> None:
    corners = bev_corners(box)
    bottom, top = box[2] - box[5] / 2, box[2] + box[5] / 2
    for z in (bottom, top):
        ring = np.vstack([corners, corners[:1]])
        ax.plot(ring[:, 0], ring[:, 1], np.full(5, z), color=colour, lw=0.4, alpha=0.6)
    for x, y in corners:
        ax.plot([x, x], [y, y], [bottom, top], color=colour, lw=0.4, alpha=0.6)


def frame_figure(frame: FrameRecord, prediction=None, humans=None, max_closeups: int = 3,
                 extent: float | None = None, sensor_xy=(0.0, 0.0)) -> Figure:
    """A figure: the bird's-eye view on the left, 3D close-ups of selected humans on the right.

    Args:
      frame: the frame (its labelled humans are the ground truth).
      prediction: optional predictions, anything `Skeletons.of` accepts (boxes [K, 7], keypoints
        [K, 14, 3], visibility [K, 14]); each close-up shows the prediction nearest its box
        (within 1 m). In a frame without labelled humans (a bare point cloud) the close-ups show
        the first `max_closeups` predicted humans instead, in their order (best score first).
      humans: indices into the frame's labelled humans to close up (default: most points).
      extent, sensor_xy: BEV half width and centre.
    """
    truth = Skeletons.of_frame(frame)
    pred = None if prediction is None else Skeletons.of(prediction)
    if humans is None and not len(truth) and pred is not None:
        closeups = _prediction_closeups(frame.points, pred, max_closeups, sensor_xy)
    else:
        closeups = _truth_closeups(frame.points, truth, pred, humans, max_closeups, sensor_xy)
    rows = max(len(closeups), 1)
    fig = Figure(figsize=(12, 8), dpi=100)
    grid = fig.add_gridspec(rows, 3)
    bev = fig.add_subplot(grid[:, :2])
    draw_bev(bev, frame.points, frame.boxes, frame.box_class, truth, pred, extent, sensor_xy)
    legend = ", ".join([f"{frame.frame_id}: {frame.num_points} points",
                        f"{len(truth)} labelled humans",
                        *(f"{int(np.sum(frame.box_class == c))} {CLASS_NAMES[c]}"
                          for c in np.unique(frame.box_class))])
    bev.set_title(legend + ("" if pred is None else f"; {len(pred)} predicted (orange)"),
                  fontsize=9)
    for row, closeup in enumerate(closeups):
        draw_closeup(fig.add_subplot(grid[row, 2], projection="3d"), frame.points, **closeup)
    fig.tight_layout()
    return fig


def _truth_closeups(points, truth: Skeletons, pred: Skeletons | None, humans, max_closeups: int,
                    sensor_xy) -> list[dict]:
    """`draw_closeup` arguments for labelled humans, each with its nearest prediction."""
    if humans is None:
        counts = [_points_near(points, box) for box in truth.boxes]
        humans = list(np.argsort(counts)[::-1][:max_closeups])
    humans = [int(h) for h in humans]
    if any(not 0 <= h < len(truth) for h in humans):
        raise ValueError(f"humans {humans} must index the frame's {len(truth)} labelled humans")
    closeups = []
    for h in humans:
        box = truth.boxes[h]
        pk = pv = None
        if pred is not None and len(pred):
            gap = np.linalg.norm(pred.boxes[:, :2] - box[:2], axis=1)
            if gap.min() < 1.0:
                pk, pv = pred.keypoints[gap.argmin()], pred.visibility[gap.argmin()]
        dist = np.hypot(*(box[:2] - np.asarray(sensor_xy)))
        closeups.append(dict(box=box, truth_kp=truth.keypoints[h], truth_vis=truth.visibility[h],
                             pred_kp=pk, pred_vis=pv,
                             title=f"human {h}: {dist:.1f} m, {_points_near(points, box)} points"))
    return closeups


def _prediction_closeups(points, pred: Skeletons, max_closeups: int, sensor_xy) -> list[dict]:
    """`draw_closeup` arguments for the first predicted humans, boxes in the prediction colour."""
    closeups = []
    for k in range(min(max_closeups, len(pred))):
        box = pred.boxes[k]
        dist = np.hypot(*(box[:2] - np.asarray(sensor_xy)))
        closeups.append(dict(box=box, truth_kp=None, truth_vis=None, pred_kp=pred.keypoints[k],
                             pred_vis=pred.visibility[k], box_colour=PREDICTION_COLOUR,
                             title=f"predicted {k}: {dist:.1f} m, "
                                   f"{_points_near(points, box)} points"))
    return closeups


def _points_near(points: np.ndarray, box: np.ndarray) -> int:
    rel = points[:, :3] - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    inside = (np.abs(rel[:, 0] * c + rel[:, 1] * s) <= box[3] / 2) & \
        (np.abs(-rel[:, 0] * s + rel[:, 1] * c) <= box[4] / 2) & (np.abs(rel[:, 2]) <= box[5] / 2)
    return int(inside.sum())


def save_png(fig: Figure, path: str | os.PathLike, dpi: int = 100) -> None:
    """Writes the figure as a PNG atomically."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
