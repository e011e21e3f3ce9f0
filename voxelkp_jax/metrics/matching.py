"""Matching predicted humans to ground truth in one frame, and pairing them for the metrics.

Two matchers return every assigned (gt, prediction) pair:
- `mean_error_matcher`: the official Waymo two-stage matcher of the PEM metric (default).
- `box_iou_matcher`: Hungarian on rotated 3D box IoU >= 0.5, the protocol of the VoxelKP paper's
  MPJPE and OKS numbers (upstream's PEM docstring names IoU Hungarian matching as well).
`pair_objects` then turns a matching into aligned rows the way upstream reorders them: matched
ground truth with visible keypoints, false negatives padded with an empty prediction, false
positives padded with an empty ground truth. Pairs with ground truth that has no visible keypoint
are dropped (neither true nor false positive), and so are unmatched predictions without a visible
keypoint.
"""

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment

from voxelkp_jax.metrics.box_iou import iou_3d_matrix
from voxelkp_jax.metrics.boxes import box_displacement
from voxelkp_jax.metrics.keypoints import PEM_PENALTY, VIS_VISIBLE, pem_terms

MATCHERS = ("mean_error", "box_iou")
# A predicted keypoint this close to a box (metres) counts as inside it, as upstream.
_INSIDE_EPS = 1e-5


@dataclasses.dataclass(frozen=True)
class Poses:
    """Humans of one frame, ground truth or predicted.

    Attributes:
      boxes: [M, 7] float64, (cx, cy, cz, l, w, h, heading).
      keypoints: [M, K, 3] float64.
      visibility: [M, K] int8, 0 missing, 1 occluded, 2 visible.
    """

    boxes: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray

    @classmethod
    def create(cls, boxes, keypoints, visibility) -> "Poses":
        """Validated poses; raises ValueError naming the field that is wrong."""
        boxes = np.asarray(boxes, np.float64)
        if boxes.size == 0:
            boxes = boxes.reshape(0, 7)
        keypoints = np.asarray(keypoints, np.float64)
        visibility = np.asarray(visibility)
        m = boxes.shape[0]
        if boxes.ndim != 2 or boxes.shape[1] != 7:
            raise ValueError(f"boxes must be [M, 7], got {list(boxes.shape)}")
        if keypoints.ndim != 3 or keypoints.shape[0] != m or keypoints.shape[2] != 3:
            raise ValueError(f"keypoints must be [{m}, K, 3], got {list(keypoints.shape)}")
        if visibility.shape != keypoints.shape[:2]:
            raise ValueError(f"visibility must be {list(keypoints.shape[:2])}, "
                             f"got {list(visibility.shape)}")
        if not (np.isfinite(boxes).all() and np.isfinite(keypoints).all()):
            raise ValueError("boxes and keypoints must be finite (no NaN or infinity)")
        if np.any(boxes[:, 3:6] <= 0):
            raise ValueError("box sizes (l, w, h) must be positive")
        if not np.isin(visibility, (0, 1, 2)).all():
            raise ValueError("visibility codes must be 0 (missing), 1 (occluded) or 2 (visible)")
        return cls(boxes, keypoints, visibility.astype(np.int8))

    @classmethod
    def empty(cls, num_keypoints: int) -> "Poses":
        return cls(np.zeros((0, 7)), np.zeros((0, num_keypoints, 3)),
                   np.zeros((0, num_keypoints), np.int8))

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def num_keypoints(self) -> int:
        return int(self.keypoints.shape[1])

    @property
    def has_visible(self) -> np.ndarray:
        """[M] bool: the object has at least one visible (not occluded) keypoint."""
        return (self.visibility == VIS_VISIBLE).any(axis=1)

    def reorder(self, *parts) -> "Poses":
        """Concatenates `parts`, each either an index array of rows or a count of all-zero objects
        (no box, nothing labelled) used as padding."""
        def gather(x):
            return np.concatenate([x[part] if isinstance(part, np.ndarray)
                                   else np.zeros((part,) + x.shape[1:], x.dtype) for part in parts])
        return Poses(gather(self.boxes), gather(self.keypoints), gather(self.visibility))


@dataclasses.dataclass(frozen=True)
class Matching:
    """Assigned pairs of one frame: `gt[i]` goes with `pr[i]`, both [P] int64."""

    gt: np.ndarray
    pr: np.ndarray

    @classmethod
    def from_pairs(cls, gt, pr) -> "Matching":
        return cls(np.asarray(gt, np.int64).reshape(-1), np.asarray(pr, np.int64).reshape(-1))

    def __len__(self) -> int:
        return int(self.gt.shape[0])


def _check_frame(gt: Poses, pr: Poses) -> None:
    if len(gt) and len(pr) and gt.num_keypoints != pr.num_keypoints:
        raise ValueError(f"ground truth has {gt.num_keypoints} keypoints per object, predictions "
                         f"{pr.num_keypoints}")


def _hungarian(score: np.ndarray, maximize: bool, keep) -> Matching:
    """scipy's assignment on the full [G, P] matrix (upstream's call, so ties break the same way),
    then only the pairs whose score satisfies `keep`."""
    rows, cols = linear_sum_assignment(score, maximize=maximize)
    kept = keep(score[rows, cols])
    return Matching.from_pairs(rows[kept], cols[kept])


def keypoint_box_distance(gt_boxes: np.ndarray, pr: Poses) -> np.ndarray:
    """Distance of every visible predicted keypoint to every box: [G, M, K], infinity where the
    keypoint is not visible."""
    num_boxes, num_objects, num_keypoints = len(gt_boxes), len(pr), pr.num_keypoints
    locations = np.broadcast_to(pr.keypoints.reshape(1, -1, 3),
                                (num_boxes, num_objects * num_keypoints, 3))
    distance = np.linalg.norm(box_displacement(locations, gt_boxes), axis=-1)
    distance = distance.reshape(num_boxes, num_objects, num_keypoints)
    return np.where((pr.visibility == VIS_VISIBLE)[None], distance, np.inf)


def _absorbable_by_invisible_gt(gt: Poses, pr: Poses, max_distance: float) -> np.ndarray:
    """[G, M]: gt has no visible keypoint, and no visible predicted keypoint lies within
    `max_distance` of the same visible keypoint of any ground truth."""
    both_visible = (gt.visibility == VIS_VISIBLE)[:, None] & (pr.visibility == VIS_VISIBLE)[None]
    near = np.linalg.norm(gt.keypoints[:, None] - pr.keypoints[None], axis=-1) < max_distance
    near_visible_gt = (both_visible & near).any(axis=2).any(axis=0)
    return ~gt.has_visible[:, None] & ~near_visible_gt[None, :]


def mean_error_matcher(gt: Poses, pr: Poses, penalty: float = PEM_PENALTY) -> Matching:
    """The official Waymo matcher of the PEM metric, for one frame.

    A (gt, prediction) pair is a candidate when some visible predicted keypoint lies within
    `penalty` (<=) of the gt box (the shift into the box, official heading sign).
    Stage 1: predictions not near any visible gt keypoint are assigned (Hungarian, maximising the
    number of their visible keypoints inside the box) to gt boxes without a visible keypoint; pairs
    with at least one keypoint inside are kept and their rows and columns leave the candidates.
    Stage 2: Hungarian on the mean over all K keypoints of the per-keypoint PEM cost, clipped to
    `penalty`; non-candidates cost `penalty`; pairs with cost < `penalty` are kept.

    Returns:
      All assigned pairs, stage 2 first; `pair_objects` drops those whose gt has no visible
      keypoint.
    """
    _check_frame(gt, pr)
    if len(gt) == 0 or len(pr) == 0:
        return Matching.from_pairs([], [])
    distance = keypoint_box_distance(gt.boxes, pr)
    candidate = distance.min(axis=2) <= penalty
    inside = (distance < _INSIDE_EPS).sum(axis=2).astype(np.float64)
    stage1 = _hungarian(np.where(_absorbable_by_invisible_gt(gt, pr, penalty), inside, 0.0),
                        maximize=True, keep=lambda n: n > 0)
    candidate[stage1.gt, :] = False
    candidate[:, stage1.pr] = False

    gt_rows, pr_rows = (rows.reshape(-1) for rows in
                        np.meshgrid(np.arange(len(gt)), np.arange(len(pr)), indexing="ij"))
    cost, _ = pem_terms(gt.keypoints[gt_rows], pr.keypoints[pr_rows], gt.visibility[gt_rows],
                        pr.visibility[pr_rows], penalty)
    cost = cost.reshape(len(gt), len(pr), -1)
    mean_cost = np.where(candidate, np.clip(cost.mean(axis=2), 0, penalty), penalty)
    stage2 = _hungarian(mean_cost, maximize=False, keep=lambda c: c < penalty)
    return Matching.from_pairs(np.concatenate([stage2.gt, stage1.gt]),
                               np.concatenate([stage2.pr, stage1.pr]))


def box_iou_matcher(gt: Poses, pr: Poses, iou_threshold: float = 0.5) -> Matching:
    """Hungarian matching maximising the total rotated 3D IoU of pairs with IoU >= threshold."""
    _check_frame(gt, pr)
    if len(gt) == 0 or len(pr) == 0:
        return Matching.from_pairs([], [])
    iou = iou_3d_matrix(gt.boxes, pr.boxes)
    return _hungarian(np.where(iou >= iou_threshold, iou, 0.0), maximize=True,
                      keep=lambda v: v >= iou_threshold)


def match(gt: Poses, pr: Poses, matcher: str = "mean_error", pem_penalty: float = PEM_PENALTY,
          iou_threshold: float = 0.5) -> Matching:
    """Runs the matcher named `matcher` (one of `MATCHERS`)."""
    if matcher == "mean_error":
        return mean_error_matcher(gt, pr, pem_penalty)
    if matcher == "box_iou":
        return box_iou_matcher(gt, pr, iou_threshold)
    raise ValueError(f"unknown matcher {matcher!r}; use one of {MATCHERS}")


@dataclasses.dataclass(frozen=True)
class PairedPoses:
    """Aligned rows for the metrics: `gt[i]` goes with `pr[i]`.

    Rows are the `num_matched` matches, then `num_false_negatives` ground truth with an all-zero
    prediction, then `num_false_positives` predictions with an all-zero ground truth (no box).
    """

    gt: Poses
    pr: Poses
    num_matched: int
    num_false_negatives: int
    num_false_positives: int

    @property
    def has_gt(self) -> np.ndarray:
        """[P] bool: the row holds a real ground-truth object (matched or false negative)."""
        return np.arange(len(self.gt)) < self.num_matched + self.num_false_negatives


def pair_objects(gt: Poses, pr: Poses, matching: Matching) -> PairedPoses:
    """Aligns a frame's ground truth and predictions for the metrics, as upstream's reorder does.

    Matches whose gt has no visible keypoint are dropped. Unmatched gt with a visible keypoint are
    false negatives; unmatched predictions with a visible keypoint are false positives. Everything
    else (gt without visible keypoints, predictions without visible keypoints) is left out.
    """
    _check_frame(gt, pr)
    num_keypoints = gt.num_keypoints if len(gt) else pr.num_keypoints
    if len(gt) == 0:
        gt = Poses.empty(num_keypoints)
    if len(pr) == 0:
        pr = Poses.empty(num_keypoints)
    matched_visible = gt.has_visible[matching.gt]
    gt_matched, pr_matched = matching.gt[matched_visible], matching.pr[matched_visible]
    gt_used = np.zeros(len(gt), bool)
    gt_used[matching.gt] = True
    pr_used = np.zeros(len(pr), bool)
    pr_used[matching.pr] = True
    false_negatives = np.nonzero(~gt_used & gt.has_visible)[0]
    false_positives = np.nonzero(~pr_used & pr.has_visible)[0]
    return PairedPoses(
        gt=gt.reorder(gt_matched, false_negatives, len(false_positives)),
        pr=pr.reorder(pr_matched, len(false_negatives), false_positives),
        num_matched=len(gt_matched), num_false_negatives=len(false_negatives),
        num_false_positives=len(false_positives))
