"""Greedy rotated BEV non-maximum suppression in JAX with fixed counts (jit-able, vmap-able)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from voxelkp_jax.boxes.iou import iou_bev_matrix


def rotated_nms(boxes: jax.Array, scores: jax.Array, mask: jax.Array, *, iou_threshold: float,
                pre_max: int, post_max: int) -> tuple[jax.Array, jax.Array]:
    """Greedy NMS by score: a box is kept unless a kept box of higher score overlaps it with BEV
    IoU > `iou_threshold`.

    Only the `pre_max` best-scoring valid boxes take part (static; all of them when N is smaller)
    and at most `post_max` are kept. The greedy pass is a loop over the `pre_max` candidates, a
    fixed count, so no shape depends on how many boxes are valid. A candidate's IoU with the others
    is computed only when it is kept (a `lax.cond`), so the work is kept boxes x candidates, not
    candidates^2; under `vmap` the cond turns into a select and computes every row, so batch it
    with `lax.map`.

    Args:
      boxes: [N, 7] (cx, cy, cz, l, w, h, heading).
      scores: [N] float.
      mask: [N] bool, which boxes exist.
      iou_threshold: suppress above this BEV IoU.
      pre_max, post_max: static candidate and kept counts.
    Returns:
      (indices [post_max] int32 into the N boxes, best score first; kept [post_max] bool, False on
      the padding slots after the last kept box).
    """
    chex.assert_rank([boxes, scores, mask], [2, 1, 1])
    chex.assert_equal_shape_prefix([boxes, scores, mask], 1)
    num_candidates = min(pre_max, boxes.shape[0])
    _, candidates = jax.lax.top_k(jnp.where(mask, scores, -jnp.inf), num_candidates)
    valid = mask[candidates]
    candidate_boxes = boxes[candidates]

    def suppress(i, suppressed):
        overlaps = iou_bev_matrix(candidate_boxes[i][None], candidate_boxes)[0] > iou_threshold
        return suppressed | overlaps

    def visit(i, state):
        kept, suppressed, num_kept = state
        keep = valid[i] & ~suppressed[i] & (num_kept < post_max)
        suppressed = jax.lax.cond(keep, suppress, lambda _, s: s, i, suppressed)
        return kept.at[i].set(keep), suppressed, num_kept + keep

    no_candidates = jnp.zeros(num_candidates, bool)
    kept, _, _ = jax.lax.fori_loop(0, num_candidates, visit,
                                   (no_candidates, no_candidates, jnp.int32(0)))
    # The kept candidates, already in score order, go to slots 0, 1, ...; the rest to a spare slot.
    slot = jnp.where(kept, jnp.cumsum(kept) - 1, post_max)
    indices = jnp.zeros(post_max + 1, jnp.int32).at[slot].set(candidates.astype(jnp.int32))
    kept_slots = jnp.zeros(post_max + 1, bool).at[slot].set(True)
    return indices[:post_max], kept_slots[:post_max]
