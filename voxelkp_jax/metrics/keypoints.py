"""Per-object and per-keypoint scores of paired ground truth and predictions (official Waymo rules).

Every function takes already paired objects: row i of the ground truth goes with row i of the
predictions (see `matching.pair_objects`). Any number of keypoints K and 2D or 3D locations work.
Visibility codes are 0 missing, 1 occluded, 2 visible; "labelled" means > 0, "visible" means == 2.
"""

import numpy as np

from voxelkp_jax.metrics.boxes import box_displacement, object_scale

PEM_PENALTY = 0.25
DEFAULT_OKS_THRESHOLDS = (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)
# Absolute thresholds in metres (upstream scales its PCK thresholds by keypoint and object size).
DEFAULT_PCK_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5)
VIS_VISIBLE = 2


def _check_pairs(gt_keypoints, pr_keypoints, gt_visibility, pr_visibility):
    gt_keypoints = np.asarray(gt_keypoints, np.float64)
    pr_keypoints = np.asarray(pr_keypoints, np.float64)
    gt_visibility = np.asarray(gt_visibility)
    pr_visibility = np.asarray(pr_visibility)
    if gt_keypoints.ndim != 3 or gt_keypoints.shape[-1] not in (2, 3):
        raise ValueError(f"keypoints must be [P, K, 2 or 3], got shape {list(gt_keypoints.shape)}")
    if pr_keypoints.shape != gt_keypoints.shape:
        raise ValueError(f"paired keypoints differ in shape: ground truth "
                         f"{list(gt_keypoints.shape)}, prediction {list(pr_keypoints.shape)}")
    for name, vis in (("ground-truth", gt_visibility), ("predicted", pr_visibility)):
        if vis.shape != gt_keypoints.shape[:2]:
            raise ValueError(f"{name} visibility has shape {list(vis.shape)}, expected "
                             f"{list(gt_keypoints.shape[:2])}")
    return gt_keypoints, pr_keypoints, gt_visibility, pr_visibility


def position_errors(gt_keypoints, pr_keypoints) -> np.ndarray:
    """L2 distance of each keypoint pair: [P, K, D] x 2 -> [P, K] float64."""
    difference = np.asarray(gt_keypoints, np.float64) - np.asarray(pr_keypoints, np.float64)
    return np.linalg.norm(difference, axis=-1)


def mpjpe_terms(gt_keypoints, pr_keypoints, gt_visibility, pr_visibility):
    """MPJPE numerator terms and weights, both [P, K]: occluded keypoints count on both sides.

    Weight is `(gt_vis > 0) * (pr_vis > 0)`; MPJPE = sum(error * weight) / sum(weight).
    """
    gt_keypoints, pr_keypoints, gt_visibility, pr_visibility = _check_pairs(
        gt_keypoints, pr_keypoints, gt_visibility, pr_visibility)
    weight = ((gt_visibility > 0) & (pr_visibility > 0)).astype(np.float64)
    return position_errors(gt_keypoints, pr_keypoints), weight


def pem_terms(gt_keypoints, pr_keypoints, gt_visibility, pr_visibility,
              penalty: float = PEM_PENALTY):
    """PEM per keypoint, [P, K] costs and [P, K] weights (the 2023 pose-estimation challenge).

    Both visible: `min(error, penalty)`; only one of them visible (an occluded or missing partner
    counts as not visible): `penalty`; neither visible: weight 0, left out of numerator and
    denominator.
    """
    gt_keypoints, pr_keypoints, gt_visibility, pr_visibility = _check_pairs(
        gt_keypoints, pr_keypoints, gt_visibility, pr_visibility)
    gt_visible = gt_visibility == VIS_VISIBLE
    pr_visible = pr_visibility == VIS_VISIBLE
    error = np.minimum(position_errors(gt_keypoints, pr_keypoints), penalty)
    cost = np.where(gt_visible & pr_visible, error, penalty)
    weight = gt_visible | pr_visible
    return np.where(weight, cost, 0.0), weight.astype(np.float64)


def pck_terms(gt_keypoints, pr_keypoints, gt_visibility, pr_visibility,
              thresholds=DEFAULT_PCK_THRESHOLDS):
    """Percentage of correct keypoints: [T, P, K] hits (error <= threshold, metres), [P, K] weights.

    Weights are the MPJPE ones (labelled on both sides); the comparison is `<=` as upstream's.
    """
    errors, weight = mpjpe_terms(gt_keypoints, pr_keypoints, gt_visibility, pr_visibility)
    thresholds = np.asarray(thresholds, np.float64)
    return (errors[None] <= thresholds[:, None, None]).astype(np.float64), weight


def object_keypoint_similarity(gt_keypoints, pr_keypoints, gt_visibility, pr_visibility, gt_boxes,
                               scales) -> np.ndarray:
    """OKS of each paired object, [P] float64 in [0, 1].

    `sum_k w_k exp(-d_k^2 / (2 (s_k S)^2)) / sum_k w_k` with `w = (gt_vis > 0)(pr_vis > 0)`, S the
    object scale of the ground-truth box and s the per-keypoint scales; a pair whose weights are all
    zero scores 0. If the ground truth has no labelled keypoint the prediction is compared with the
    box instead: the mean over all K keypoints of the same term with d = the shift into the
    ground-truth box enlarged 3x, axis-aligned (upstream builds that box without its heading).

    Args:
      gt_keypoints, pr_keypoints: [P, K, D] float, D = 2 or 3.
      gt_visibility, pr_visibility: [P, K] int codes.
      gt_boxes: [P, 2D] or [P, 2D + 1] ground-truth boxes (see `boxes`).
      scales: [K] per-keypoint scales (`voxelkp_jax.keypoints.OKS_SCALES` for the 14 laser
      keypoints).
    """
    gt_keypoints, pr_keypoints, gt_visibility, pr_visibility = _check_pairs(
        gt_keypoints, pr_keypoints, gt_visibility, pr_visibility)
    num, num_keypoints, dims = gt_keypoints.shape
    gt_boxes = np.asarray(gt_boxes, np.float64)
    scales = np.asarray(scales, np.float64)
    if gt_boxes.shape[:1] != (num,) or gt_boxes.ndim != 2:
        raise ValueError(f"gt_boxes must be [{num}, {2 * dims} or {2 * dims + 1}], "
                         f"got {list(gt_boxes.shape)}")
    if scales.shape != (num_keypoints,):
        raise ValueError(f"scales must be [{num_keypoints}] (one per keypoint), "
                         f"got {list(scales.shape)}")
    keypoint_scale = scales[None, :] * object_scale(gt_boxes[:, :2 * dims])[:, None]
    labelled = (gt_visibility > 0).any(axis=-1)
    enlarged = np.concatenate([gt_boxes[:, :dims], 3 * gt_boxes[:, dims:2 * dims]], axis=-1)
    diff = np.where(labelled[:, None, None], gt_keypoints - pr_keypoints,
                    box_displacement(pr_keypoints, enlarged))
    squared = np.sum(diff * diff, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_point = np.exp(np.where(keypoint_scale > 0, -squared / (2 * keypoint_scale ** 2), 0.0))
    weight = ((gt_visibility > 0) & (pr_visibility > 0)).astype(np.float64)
    weight_sum = weight.sum(axis=-1)
    similarity = np.divide((per_point * weight).sum(axis=-1), weight_sum,
                           out=np.zeros(num), where=weight_sum > 0)
    return np.where(labelled, similarity, per_point.mean(axis=-1) if num_keypoints else 0.0)


def oks_above(oks, thresholds=DEFAULT_OKS_THRESHOLDS) -> np.ndarray:
    """[N] -> [T, N] bool: OKS strictly above each threshold (upstream compares with `>`)."""
    return np.asarray(oks, np.float64)[None, :] > np.asarray(thresholds, np.float64)[:, None]


def oks_precisions(oks, thresholds=DEFAULT_OKS_THRESHOLDS) -> np.ndarray:
    """Fraction of objects with OKS strictly above each threshold: [N] -> [T] (NaN when N = 0)."""
    if np.size(oks) == 0:
        return np.full(len(thresholds), np.nan)
    return oks_above(oks, thresholds).mean(axis=-1)


def oks_average_precision(oks, thresholds=DEFAULT_OKS_THRESHOLDS) -> float:
    """OKS "AP": the mean over thresholds (0.50 to 0.95) of `oks_precisions`."""
    return float(np.mean(oks_precisions(oks, thresholds)))


def weighted_mean(values, weights) -> float:
    """sum(values * weights) / sum(weights); NaN when there is no weight (nothing to average)."""
    total = float(np.sum(weights))
    return float(np.sum(np.asarray(values) * weights) / total) if total > 0 else float("nan")
