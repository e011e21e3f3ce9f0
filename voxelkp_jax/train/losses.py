"""The training loss: heatmap, box, keypoint, visibility, IoU, DIoU and skeleton terms
(docs/design.md, Targets and losses).

    total, terms = total_loss(predictions, targets, grid, config.loss)

How the weights compose (every number from `config.loss`, experiments/configs/default.py):

    total = heatmap_weight * heatmap
          + regression_scale * (box_weight * box + keypoint_weight * keypoints)
          + visibility_weight * visibility + iou_weight * iou + diou_weight * diou
          + skeleton_weight * skeleton + direction_weight * direction + part_weight * parts

With the defaults (1; 0.5 x (2, 2); 1; 1; 2; 1) this is the paper's heatmap + (box + keypoints) / 2
+ visibility + iou + DIoU + skeleton with the released code's per-term weights. The direction term
(SECOND's cross-entropy of the heading's half turn) exists only with `model.direction_classifier`,
which the released model does not have; nor does the parts term, a backbone stage's per-row
body-part classification (`model.part_stage`, `voxelkp_jax.train.parts`), 0 without it. `terms`
holds each
weighted summand, so the terms add up to the total.

Normalisers: the heatmap term divides by the number of positive rows, every per-object term by the
number of objects with a positive (each at least 1), and the batch-mean skeleton variant by the
number of objects counted per bone. As in the released head, the box term sums its 8 numbers,
the keypoint term sums over the 14 keypoints (with per-keypoint weights) the mean of x, y and z,
the visibility term is the mean over the 14 keypoints, and the skeleton term sums over 13 bones.
The box and keypoint L1 compare the heads' encodings (x, y offsets in head cells, z and the rest
as encoded); IoU, DIoU and skeleton compare decoded boxes and keypoints in metres, the DIoU on
axis-aligned boxes as released (`loss.diou`, DIOU_KINDS). Padding rows,
padded objects and objects without a positive contribute exactly nothing, to the loss and to its
gradient.

Multi-device: with `axis_name`, every normaliser (and the batch-mean variant's bone-length sums) is
`lax.psum`-ed over that axis and each replica returns its share, so the psum of the replicas' totals
(and of their gradients) equals one device's loss on the whole batch.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax

from voxelkp_jax.boxes import axis_aligned_distance_iou, distance_iou, iou3d
from voxelkp_jax.keypoints import BONES, NUM_KEYPOINTS
from voxelkp_jax.model.decode import decode_boxes, decode_keypoints, direction_bin
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.predictions import Predictions
from voxelkp_jax.train.parts import part_labels, part_loss
from voxelkp_jax.train.targets import REGRESSED_HEADS, Targets, bev_coords

SKELETON_LOSSES = ("huber", "batch_mean")
# The DIoU term's boxes: "axis_aligned" as released (the heading gets no gradient from it) or
# "rotated" (the heading's gradient through atan2 grows as 1 / (cos^2 + sin^2) where the output
# hedges between front and back, while a box turned by 180 degrees has the same IoU).
DIOU_KINDS = {"axis_aligned": axis_aligned_distance_iou, "rotated": distance_iou}
_BONES = np.asarray(BONES, np.int32)                  # [13, 2]


def _psum(x, axis_name):
    return x if axis_name is None else jax.lax.psum(x, axis_name)


def focal_heatmap_loss(logits: jax.Array, targets: Targets, mask: jax.Array, *, alpha: float,
                       beta: float, clamp: float, axis_name=None) -> jax.Array:
    """CornerNet's focal loss over valid rows, normalised by the number of positive rows.

    logits: [cap] heatmap logits; mask: [cap] bool valid rows. Positives add
    log(p) (1 - p)^alpha, other valid rows log(1 - p) p^alpha (1 - gt)^beta, with
    p = sigmoid(logit) clamped to [clamp, 1 - clamp].
    """
    p = jnp.clip(jax.nn.sigmoid(logits), clamp, 1 - clamp)
    positive = targets.positive_rows & mask
    negative = mask & ~targets.positive_rows
    positive_terms = jnp.log(p) * (1 - p) ** alpha
    negative_terms = jnp.log(1 - p) * p ** alpha * (1 - targets.heatmap) ** beta
    total = jnp.sum(jnp.where(positive, positive_terms, 0.0)
                    + jnp.where(negative, negative_terms, 0.0))
    count = _psum(jnp.sum(positive, dtype=jnp.float32), axis_name)
    return -total / jnp.maximum(count, 1.0)


def _neutral_rows(like: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Head rows that decode to a finite 1 m cube at the voxel: what objects without a positive are
    decoded from, so that their (discarded) IoU and bone terms have finite gradients."""
    neutral = {name: jnp.zeros_like(value) for name, value in like.items()}
    neutral["rot"] = neutral["rot"].at[..., 0].set(1.0)
    return neutral


def _neutral_boxes(boxes: jax.Array) -> jax.Array:
    return jnp.zeros_like(boxes).at[..., 3:6].set(1.0)


def _bone_lengths(keypoints: jax.Array) -> jax.Array:
    """[..., 14, 3] -> [..., 13] metres; the gradient of a zero-length bone is 0, not NaN."""
    vectors = keypoints[..., _BONES[:, 1], :] - keypoints[..., _BONES[:, 0], :]
    squared = jnp.sum(vectors ** 2, axis=-1)
    nonzero = squared > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, squared, 1.0)), 0.0)


def _huber(x: jax.Array, delta: float) -> jax.Array:
    abs_x = jnp.abs(x)
    return jnp.where(abs_x <= delta, 0.5 * x ** 2, delta * (abs_x - 0.5 * delta))


def skeleton_loss(predicted: jax.Array, target: jax.Array, bone_mask: jax.Array, *, kind: str,
                  huber_delta: float, num_objects: jax.Array, axis_name=None) -> jax.Array:
    """Bone-length loss of decoded keypoints.

    predicted, target: [B, M, 14, 3] metres; bone_mask: [B, M, 13] bool, bones that count.
    "huber" (the paper): Huber between each object's predicted and true bone lengths, summed over
    bones, divided by `num_objects`. "batch_mean" (the released code): L1 between the batch means of
    the predicted and true lengths of each bone, summed over bones. Its share on one replica is
    sign(global difference) * local difference, which adds up over replicas to the L1 of the global
    means and has that L1's gradient.
    """
    difference = _bone_lengths(predicted) - _bone_lengths(target)               # [B, M, 13]
    if kind == "huber":
        per_bone = jnp.where(bone_mask, _huber(difference, huber_delta), 0.0)
        return jnp.sum(per_bone) / num_objects
    if kind == "batch_mean":
        local_sum = jnp.sum(jnp.where(bone_mask, difference, 0.0), axis=(0, 1))  # [13]
        counts = _psum(jnp.sum(bone_mask, axis=(0, 1), dtype=jnp.float32), axis_name)
        direction = jax.lax.stop_gradient(jnp.sign(_psum(local_sum, axis_name)))
        return jnp.sum(direction * local_sum / jnp.maximum(counts, 1.0))
    raise ValueError(f"unknown skeleton loss {kind!r}; use one of {SKELETON_LOSSES}")


def regression_errors(heads: dict[str, jax.Array], regression: dict[str, jax.Array],
                      keypoint_weights: np.ndarray, mask_missing_keypoints: bool
                      ) -> dict[str, jax.Array]:
    """The box, keypoint and visibility L1 of head rows [..., width] against their targets in the
    heads' encodings (`Targets.regression` or `dense_regression`): {"box", "keypoints",
    "visibility": [...]}, each reduced over its channels as the released head does."""
    error = {name: jnp.abs(heads[name] - regression[name]) for name in REGRESSED_HEADS}
    box = (error["loc_x"][..., 0] + error["loc_y"][..., 0] + error["loc_z"][..., 0]
           + jnp.sum(error["dim"], axis=-1) + jnp.sum(error["rot"], axis=-1))
    # The released head averages its x, y and z keypoint terms.
    keypoints = (error["loc_x"][..., 1:] + error["loc_y"][..., 1:] + error["loc_z"][..., 1:]) / 3
    labelled = (regression["vis"] > 0) if mask_missing_keypoints else \
        jnp.ones_like(regression["vis"], bool)
    keypoints = jnp.sum(jnp.where(labelled, keypoints * keypoint_weights, 0.0), axis=-1)
    return {"box": box, "keypoints": keypoints, "visibility": jnp.mean(error["vis"], axis=-1)}


def direction_cross_entropy(logits: jax.Array, heading: jax.Array) -> jax.Array:
    """Cross-entropy of direction logits [..., 2] against the half turn of `heading` [...]."""
    return optax.softmax_cross_entropy_with_integer_labels(logits, direction_bin(heading))


def total_loss(predictions: Predictions, targets: Targets, grid: HeadGrid,
               loss_config: Mapping, axis_name: str | None = None
               ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The weighted loss (see the module docstring) and its terms.

    Args:
      predictions: the network's output; heads {name: [cap, width]}.
      targets: `assign_targets` of the same batch on the same predictions.
      grid: the head grid the targets were encoded on.
      loss_config: `config.loss` (experiments/configs/default.py).
      axis_name: a mapped axis to share the normalisers over, or None on one device.

    Returns:
      (total float32 scalar, {name: weighted float32 scalar}) with names heatmap, box, keypoints,
      visibility, iou, diou, skeleton, direction (0 without a "dir" head) and parts (0 without
      `Predictions.parts`).
    """
    c = loss_config
    keypoint_weights = np.asarray(c.keypoint_weights, np.float32)
    if keypoint_weights.shape != (NUM_KEYPOINTS,):
        raise ValueError(f"loss.keypoint_weights needs {NUM_KEYPOINTS} weights, got "
                         f"{keypoint_weights.shape[0]}")
    if c.skeleton not in SKELETON_LOSSES:
        raise ValueError(f"unknown loss.skeleton {c.skeleton!r}; use one of {SKELETON_LOSSES}")
    if c.diou not in DIOU_KINDS:
        raise ValueError(f"unknown loss.diou {c.diou!r}; use one of {sorted(DIOU_KINDS)}")
    positive = targets.positive                                                 # [B, M]
    num_objects = jnp.maximum(_psum(jnp.sum(positive, dtype=jnp.float32), axis_name), 1.0)

    def per_object(values):
        """Sum over positive objects of [B, M] values, over the number of positive objects."""
        return jnp.sum(jnp.where(positive, values, 0.0)) / num_objects

    gathered = {name: predictions.heads[name][targets.positive_index]
                for name in (*REGRESSED_HEADS, "iou")}
    rows = jax.tree.map(lambda row, neutral: jnp.where(positive[..., None], row, neutral),
                        gathered, _neutral_rows(gathered))
    columns = bev_coords(predictions.coords[targets.positive_index])            # [B, M, 3]
    if c.dense_regression:
        # Every row an object owns, weighted so that the object's rows weigh 1 (TTFNet).
        dense = regression_errors(predictions.heads, targets.dense_regression, keypoint_weights,
                                  c.mask_missing_keypoints)
        regression_terms = {name: jnp.sum(targets.dense_weight * value) / num_objects
                            for name, value in dense.items()}
    else:
        errors = regression_errors(rows, targets.regression, keypoint_weights,
                                   c.mask_missing_keypoints)
        regression_terms = {name: per_object(value) for name, value in errors.items()}

    predicted_boxes = decode_boxes(rows, columns, grid)                      # [B, M, 7]
    gt_boxes = jnp.where(positive[..., None], targets.boxes, _neutral_boxes(targets.boxes))
    iou_target = 2 * iou3d(jax.lax.stop_gradient(predicted_boxes), gt_boxes) - 1
    diou = 1 - DIOU_KINDS[c.diou](predicted_boxes, gt_boxes)

    predicted_keypoints = decode_keypoints(rows, columns, grid)              # [B, M, 14, 3]
    gt_keypoints = jnp.where(positive[..., None, None], targets.keypoints, 0.0)
    # A bone has a ground-truth length only where both ends are labelled: a missing keypoint sits
    # at the box centre, whatever `mask_missing_keypoints` says about regressing it there.
    labelled_keypoint = targets.visibility > 0
    labelled = labelled_keypoint[..., _BONES[:, 0]] & labelled_keypoint[..., _BONES[:, 1]]
    skeleton = skeleton_loss(predicted_keypoints, gt_keypoints, labelled & positive[..., None],
                             kind=c.skeleton, huber_delta=c.skeleton_huber_delta,
                             num_objects=num_objects, axis_name=axis_name)

    direction = jnp.zeros((), jnp.float32)
    if "dir" in predictions.heads:
        if c.dense_regression:
            heading = jnp.arctan2(targets.dense_regression["rot"][:, 1],
                                  targets.dense_regression["rot"][:, 0])
            direction = jnp.sum(targets.dense_weight * direction_cross_entropy(
                predictions.heads["dir"], heading)) / num_objects
        else:
            direction = per_object(direction_cross_entropy(
                predictions.heads["dir"][targets.positive_index], targets.boxes[..., 6]))
    parts = jnp.zeros((), jnp.float32)
    if predictions.parts is not None:
        # Objects without a positive are zero in the targets and count for nothing, as elsewhere.
        labels = part_labels(predictions.parts, targets.keypoints, targets.visibility, positive,
                             grid, radius=c.part_radius)
        parts = part_loss(predictions.parts, labels, axis_name)
    heatmap = focal_heatmap_loss(predictions.heads["hm"][:, 0], targets, predictions.mask,
                                 alpha=c.focal_alpha, beta=c.focal_beta, clamp=c.heatmap_clamp,
                                 axis_name=axis_name)
    terms = {
        "heatmap": c.heatmap_weight * heatmap,
        "box": c.regression_scale * c.box_weight * regression_terms["box"],
        "keypoints": c.regression_scale * c.keypoint_weight * regression_terms["keypoints"],
        "visibility": c.visibility_weight * regression_terms["visibility"],
        "iou": c.iou_weight * per_object(jnp.abs(rows["iou"][..., 0] - iou_target)),
        "diou": c.diou_weight * per_object(diou),
        "skeleton": c.skeleton_weight * skeleton,
        "direction": c.direction_weight * direction,
        "parts": c.part_weight * parts,
    }
    return sum(terms.values()), terms
