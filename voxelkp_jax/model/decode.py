"""Head outputs to humans in metres (docs/design.md, Decoding).

`decode_boxes` and `decode_keypoints` undo the head encodings (docs/design.md, Heads) on any rows,
for the losses (rows gathered at the positives) as for the decoder. `decode` turns a batch of
`Predictions` into a fixed number of `Detections` per sample: top-K voxels by heatmap, score
threshold, centre inside the point range, IoU-rectified score, rotated BEV NMS.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from voxelkp_jax.boxes import rotated_nms
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.predictions import DIRECTION_OFFSET, Predictions

# Below this squared norm (cos, sin) has no direction; the heading is taken as 0 with zero gradient
# instead of atan2's NaN gradient at the origin.
_TINY_ROTATION = 1e-12

LOG_SIZE_LIMIT = 5.0  # decoded box sizes lie in [e^-5, e^5] metres


def _cell_positions(offsets_x: jax.Array, offsets_y: jax.Array, coords: jax.Array,
                    grid: HeadGrid) -> tuple[jax.Array, jax.Array]:
    """Metric x, y of offsets [..., K] (cells) from the voxels at coords [..., 3 or 4]."""
    ix = coords[..., -1:].astype(offsets_x.dtype)
    iy = coords[..., -2:-1].astype(offsets_y.dtype)
    x = grid.origin[0] + (ix + offsets_x) * grid.cell_size[0]
    y = grid.origin[1] + (iy + offsets_y) * grid.cell_size[1]
    return x, y


def _heading(cos: jax.Array, sin: jax.Array) -> jax.Array:
    has_direction = cos ** 2 + sin ** 2 > _TINY_ROTATION
    return jnp.where(has_direction, jnp.arctan2(jnp.where(has_direction, sin, 0.0),
                                                jnp.where(has_direction, cos, 1.0)), 0.0)


def direction_bin(heading: jax.Array) -> jax.Array:
    """The half turn a heading lies in, the direction classifier's target: 0 for headings in
    [DIRECTION_OFFSET, DIRECTION_OFFSET + pi) (mod 2 pi), else 1. [...] float -> [...] int32."""
    return (jnp.mod(heading - DIRECTION_OFFSET, 2 * jnp.pi) >= jnp.pi).astype(jnp.int32)


def with_direction(heading: jax.Array, direction_logits: jax.Array) -> jax.Array:
    """SECOND's decoding: the regressed heading moved into the half turn the classifier picks.

    heading: [...] radians; direction_logits: [..., 2] -> [...] in [offset - pi, offset + pi).
    Where the regressed heading already lies in the chosen half it is returned unchanged.
    """
    in_half = jnp.mod(heading - DIRECTION_OFFSET, jnp.pi) + DIRECTION_OFFSET
    chosen = jnp.argmax(direction_logits, axis=-1)
    return jnp.where(chosen == 1, in_half - jnp.pi, in_half)


def decode_boxes(heads: dict[str, jax.Array], coords: jax.Array, grid: HeadGrid) -> jax.Array:
    """Boxes predicted by head rows.

    Args:
      heads: {"loc_x", "loc_y", "loc_z": [..., 15], "dim": [..., 3], "rot": [..., 2], ...} float;
        with a "dir" head [..., 2], the heading is put into the half turn it picks
        (`with_direction`).
      coords: [..., 3] (b, y, x) or [..., 4] (b, z, y, x) int, the rows' head-grid voxels.
      grid: where the head cells lie.
    Returns:
      [..., 7] (cx, cy, cz, l, w, h, heading), metres and radians, vehicle frame.
    """
    x, y = _cell_positions(heads["loc_x"][..., :1], heads["loc_y"][..., :1], coords, grid)
    heading = _heading(heads["rot"][..., 0], heads["rot"][..., 1])
    if "dir" in heads:
        heading = with_direction(heading, heads["dir"])
    # Clamped before exp, as VoxelNeXt does: an untrained head's large log size would overflow
    # and give the DIoU loss a NaN gradient. e^5 = 148 m bounds any real box.
    size = jnp.exp(jnp.clip(heads["dim"], -LOG_SIZE_LIMIT, LOG_SIZE_LIMIT))
    return jnp.concatenate([x, y, heads["loc_z"][..., :1], size, heading[..., None]], axis=-1)


def decode_keypoints(heads: dict[str, jax.Array], coords: jax.Array, grid: HeadGrid
                     ) -> jax.Array:
    """Keypoints predicted by head rows: heads {"loc_x", "loc_y", "loc_z": [..., 15]} and coords
    [..., 3 or 4] -> [..., 14, 3] (x, y, z) metres, vehicle frame."""
    x, y = _cell_positions(heads["loc_x"][..., 1:], heads["loc_y"][..., 1:], coords, grid)
    return jnp.stack([x, y, heads["loc_z"][..., 1:]], axis=-1)


@dataclasses.dataclass(frozen=True)
class Detections:
    """The humans found in each sample of a batch, a fixed number of rows per sample.

    Attributes:
      boxes: [B, max_humans, 7] (cx, cy, cz, l, w, h, heading), metres and radians.
      scores: [B, max_humans] IoU-rectified scores in [0, 1], best first.
      keypoints: [B, max_humans, 14, 3] metres, vehicle frame.
      visibility: [B, max_humans, 14] the regressed visibility (towards 0 / 1 / 2).
      mask: [B, max_humans] bool, which rows hold a human; every other field is 0 where False.
    """

    boxes: jax.Array
    scores: jax.Array
    keypoints: jax.Array
    visibility: jax.Array
    mask: jax.Array


jax.tree_util.register_dataclass(
    Detections, data_fields=["boxes", "scores", "keypoints", "visibility", "mask"], meta_fields=[])


def centre_peaks(centres: jax.Array, scores: jax.Array, candidate: jax.Array, cell: float,
                 kernel: int) -> jax.Array:
    """The released max-pool head's filter (`voxelnext_head_maxpool.py`, `forward_test_waymo`):
    the candidates' decoded centres are put on a grid of `cell` metres whose origin is their
    smallest x and y, and a candidate is kept where its score is the largest of the candidates in
    its `kernel` x `kernel` cells (a submanifold max pool compared with its input), ties kept.
    Neighbouring rows that decode the same human then leave one detection, while two people in
    neighbouring head cells keep theirs.

    centres: [K, 2] x, y metres; scores, candidate: [K] -> [K] bool, False where not a
    candidate. The release takes the origin over the whole batch; here it is the sample's, so a
    frame decodes the same in any batch."""
    big = jnp.finfo(centres.dtype).max
    origin = jnp.min(jnp.where(candidate[:, None], centres, big), axis=0)
    cells = jnp.round((centres - origin) / cell)                                   # [K, 2]
    near = jnp.all(jnp.abs(cells[:, None] - cells[None]) <= kernel // 2, axis=-1)  # [K, K]
    rival = jnp.where(near & candidate[None], scores[None], -jnp.inf)
    return candidate & (scores >= jnp.max(rival, axis=1))


def _check_decode_config(config) -> None:
    if config.max_humans > config.nms_post:
        raise ValueError(f"decode.max_humans ({config.max_humans}) exceeds decode.nms_post "
                         f"({config.nms_post}); NMS keeps at most nms_post humans, raise it")
    if not 0.0 <= config.iou_rectify <= 1.0:
        raise ValueError(f"decode.iou_rectify must lie in [0, 1], got {config.iou_rectify}")
    if len(config.point_range) != 6:
        raise ValueError(f"decode.point_range must be (x0, y0, z0, x1, y1, z1), got "
                         f"{config.point_range}")


def decode(predictions: Predictions, grid: HeadGrid, config) -> Detections:
    """Detections of every sample (docs/design.md, Decoding); jit-able, fixed shapes.

    Per sample: the `top_k` valid voxels of that sample by heatmap sigmoid, kept when the sigmoid
    exceeds `score_threshold` and the decoded centre lies in `point_range`; their score rectified
    to `hm ** (1 - a) * iou ** a` (a = `iou_rectify`, iou = clip((iou head + 1) / 2, 0, 1)); with
    `peak_filter`, only those whose rectified score is the largest near their decoded centre
    (`centre_peaks` over the above-threshold voxels, `peak_cell` metres, `peak_kernel` cells);
    rotated BEV NMS at `nms_iou` over the `nms_pre` best, keeping `nms_post`; the `max_humans`
    best rows.

    Naive 3D predictions ((b, z, y, x) rows) decode the same way: each row is a candidate at its
    (y, x) column (loc_z is absolute, so no z index is needed), and NMS merges the rows of one
    human on several levels.

    Args:
      predictions: the model's head outputs, coords (b, y, x) on the BEV grid or (b, z, y, x).
      grid: where the head cells lie.
      config: the `decode` config section (experiments/configs/default.py).
    """
    _check_decode_config(config)
    if predictions.coords.shape[-1] not in (3, 4):
        raise ValueError(f"decode reads (b, y, x) or (b, z, y, x) coords, got coords of shape "
                         f"{predictions.coords.shape}")
    num_rows = predictions.mask.shape[0]
    heatmap = jax.nn.sigmoid(predictions.heads["hm"][:, 0])
    point_range = jnp.asarray(config.point_range, heatmap.dtype)

    def decode_sample(sample):
        in_sample = predictions.mask & (predictions.coords[:, 0] == sample)
        hm, rows = jax.lax.top_k(jnp.where(in_sample, heatmap, -1.0), min(config.top_k, num_rows))
        heads = {name: values[rows] for name, values in predictions.heads.items()}
        coords = predictions.coords[rows]
        boxes = decode_boxes(heads, coords, grid)
        in_range = jnp.all((boxes[:, :3] >= point_range[:3]) & (boxes[:, :3] <= point_range[3:]),
                           axis=-1)
        above = in_sample[rows] & (hm > config.score_threshold)
        iou = jnp.clip((heads["iou"][:, 0] + 1) / 2, 0.0, 1.0)
        score = jnp.maximum(hm, 0.0) ** (1 - config.iou_rectify) * iou ** config.iou_rectify
        if config.peak_filter:
            above = centre_peaks(boxes[:, :2], score, above, config.peak_cell, config.peak_kernel)
        candidate = above & in_range
        chosen, kept = rotated_nms(boxes, score, candidate, iou_threshold=config.nms_iou,
                                   pre_max=config.nms_pre, post_max=config.nms_post)
        chosen, kept = chosen[:config.max_humans], kept[:config.max_humans]

        def rows_of(values):
            picked = values[chosen]
            return jnp.where(kept.reshape(kept.shape + (1,) * (picked.ndim - 1)), picked, 0)

        return Detections(boxes=rows_of(boxes), scores=rows_of(score),
                          keypoints=rows_of(decode_keypoints(heads, coords, grid)),
                          visibility=rows_of(heads["vis"]), mask=kept)

    # lax.map, not vmap: NMS skips the IoU rows of suppressed boxes only outside vmap.
    return jax.lax.map(decode_sample, jnp.arange(predictions.batch_size))
