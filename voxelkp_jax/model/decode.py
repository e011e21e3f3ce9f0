"""Head outputs to humans in metres (docs/design.md, Decoding).

`decode_boxes` and `decode_keypoints` undo the head encodings (docs/design.md, Heads) on any rows,
for the losses (rows gathered at the positives) as for the decoder. `decode` turns a batch of
`Predictions` into a fixed number of `Detections` per sample: top-K voxels by heatmap, score
threshold, centre inside the point range, IoU-rectified score, rotated BEV NMS.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from voxelkp_jax.model.predictions import HeadGrid

# Below this squared norm (cos, sin) has no direction; the heading is taken as 0 with zero gradient
# instead of atan2's NaN gradient at the origin.
_TINY_ROTATION = 1e-12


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


def decode_boxes(heads: dict[str, jax.Array], coords: jax.Array, grid: HeadGrid) -> jax.Array:
    """Boxes predicted by head rows.

    Args:
      heads: {"loc_x", "loc_y", "loc_z": [..., 15], "dim": [..., 3], "rot": [..., 2], ...} float.
      coords: [..., 3] (b, y, x) or [..., 4] (b, z, y, x) int, the rows' head-grid voxels.
      grid: where the head cells lie.
    Returns:
      [..., 7] (cx, cy, cz, l, w, h, heading), metres and radians, vehicle frame.
    """
    x, y = _cell_positions(heads["loc_x"][..., :1], heads["loc_y"][..., :1], coords, grid)
    heading = _heading(heads["rot"][..., 0], heads["rot"][..., 1])
    return jnp.concatenate([x, y, heads["loc_z"][..., :1], jnp.exp(heads["dim"]),
                            heading[..., None]], axis=-1)


def decode_keypoints(heads: dict[str, jax.Array], coords: jax.Array, grid: HeadGrid
                     ) -> jax.Array:
    """Keypoints predicted by head rows: heads {"loc_x", "loc_y", "loc_z": [..., 15]} and coords
    [..., 3 or 4] -> [..., 14, 3] (x, y, z) metres, vehicle frame."""
    x, y = _cell_positions(heads["loc_x"][..., 1:], heads["loc_y"][..., 1:], coords, grid)
    return jnp.stack([x, y, heads["loc_z"][..., 1:]], axis=-1)
