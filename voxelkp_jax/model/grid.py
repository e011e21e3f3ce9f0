"""The head grid: where the cells of the heads' output lie in the vehicle frame, derived from the
voxelization and the network's own strides (docs/design.md, Network and Heads).

    grid = head_grid(config.data.point_range, config.data.voxel_size, config.model)
    # or, from a whole run config: voxelkp_jax.build.head_grid(config)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import ml_collections

from voxelkp_jax.model.voxelkp import NUM_FUSED, STAGE_NAMES, stage_strides

FINEST_FUSED = STAGE_NAMES[-NUM_FUSED]  # the BEV fusion lands on this stage's grid (conv4)


def head_stride(model_config: ml_collections.ConfigDict) -> int:
    """Input voxels per head cell along x and y: the strides up to the finest fused stage (the
    coarser fused stages are aligned onto its grid, and the neck keeps it); 8 for the paper's
    network (conv2, conv3 and conv4 each halve the grid)."""
    return stage_strides(model_config.stage_down_kernels)[FINEST_FUSED]


@dataclasses.dataclass(frozen=True)
class HeadGrid:
    """Head cell (ix, iy) spans [origin + i * cell_size, origin + (i + 1) * cell_size) in x and y.

    Attributes:
      origin: (x0, y0) metres, the point range's minimum corner.
      cell_size: (cx, cy) metres per head cell, the voxel size times the head stride.
      voxel_origin, voxel_size: (x0, y0, z0) and (vx, vy, vz) metres of the input voxels, where
        the backbone's rows lie (`Predictions.parts`); None on a grid built without them.
    """

    origin: tuple[float, float]
    cell_size: tuple[float, float]
    voxel_origin: tuple[float, float, float] | None = None
    voxel_size: tuple[float, float, float] | None = None

    @classmethod
    def from_voxelization(cls, point_range: Sequence[float], voxel_size: Sequence[float],
                          stride: int) -> HeadGrid:
        """The head grid of a network of head stride `stride` fed voxels of `voxel_size` over
        `point_range` (x0, y0, z0, x1, y1, z1)."""
        return cls(origin=(float(point_range[0]), float(point_range[1])),
                   cell_size=(float(voxel_size[0]) * stride, float(voxel_size[1]) * stride),
                   voxel_origin=tuple(float(v) for v in point_range[:3]),
                   voxel_size=tuple(float(v) for v in voxel_size))


def head_grid(point_range: Sequence[float], voxel_size: Sequence[float],
              model_config: ml_collections.ConfigDict) -> HeadGrid:
    """The head grid of the network of `model_config` fed voxels of `voxel_size` over
    `point_range`."""
    return HeadGrid.from_voxelization(point_range, voxel_size, head_stride(model_config))
