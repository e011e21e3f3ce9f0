"""Official Waymo Open Dataset keypoint metrics in NumPy and SciPy (no JAX); the prediction file.

Per-object terms on paired arrays (`keypoints`), box geometry (`boxes`, `box_iou`), the two matchers
and the pairing (`matching`), the accumulator over frames (`accumulator`), the prediction file
(`predictions`). Every function works for any number of keypoints; OKS works for 2D and 3D.
"""

from voxelkp_jax.metrics.accumulator import KeypointMetrics
from voxelkp_jax.metrics.box_iou import intersection_volume, iou_3d_matrix
from voxelkp_jax.metrics.boxes import box_displacement, object_scale
from voxelkp_jax.metrics.keypoints import (
    DEFAULT_OKS_THRESHOLDS,
    DEFAULT_PCK_THRESHOLDS,
    PEM_PENALTY,
    mpjpe_terms,
    object_keypoint_similarity,
    oks_above,
    oks_average_precision,
    oks_precisions,
    pck_terms,
    pem_terms,
    position_errors,
    weighted_mean,
)
from voxelkp_jax.metrics.matching import (
    MATCHERS,
    Matching,
    PairedPoses,
    Poses,
    box_iou_matcher,
    match,
    mean_error_matcher,
    pair_objects,
)
from voxelkp_jax.metrics.predictions import (
    SUMMARY_FILE,
    FramePrediction,
    PredictionFileError,
    PredictionFolder,
    prediction_filename,
    prediction_from_dict,
    read_prediction,
    read_prediction_dir,
    visibility_from_scores,
    write_prediction,
)

__all__ = [
    "DEFAULT_OKS_THRESHOLDS", "DEFAULT_PCK_THRESHOLDS", "MATCHERS", "PEM_PENALTY", "SUMMARY_FILE",
    "FramePrediction", "KeypointMetrics", "Matching", "PairedPoses", "Poses", "PredictionFileError",
    "PredictionFolder", "box_displacement", "box_iou_matcher", "intersection_volume",
    "iou_3d_matrix", "match", "mean_error_matcher", "mpjpe_terms", "object_keypoint_similarity",
    "object_scale", "oks_above", "oks_average_precision", "oks_precisions", "pair_objects",
    "pck_terms", "pem_terms", "position_errors", "prediction_filename", "prediction_from_dict",
    "read_prediction", "read_prediction_dir", "visibility_from_scores", "weighted_mean",
    "write_prediction",
]
