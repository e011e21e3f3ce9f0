"""VoxelKP assembled from config, and the predictions it hands to training and decoding.

    model = build_model(config.model, batch_size=B)   # VoxelKP for B frames per application
    predictions = model.apply(variables, voxels)      # Predictions on the head grid
    grid = head_grid(config.data.point_range, config.data.voxel_size, config.model)
    detections = decode(predictions, grid, config.decode)   # Detections, humans per sample
"""

from voxelkp_jax.model.decode import (
    Detections,
    decode,
    decode_boxes,
    decode_keypoints,
)
from voxelkp_jax.model.grid import HeadGrid, head_grid, head_stride
from voxelkp_jax.model.heads import Heads
from voxelkp_jax.model.neck import Neck
from voxelkp_jax.model.predictions import HEAD_WIDTHS, Predictions
from voxelkp_jax.model.voxelkp import (
    ATTENTION_KINDS,
    BLOCK_LAYOUTS,
    STAGE_NAMES,
    VoxelKP,
    build_model,
    stage_blocks,
)

__all__ = [
    "ATTENTION_KINDS", "BLOCK_LAYOUTS", "HEAD_WIDTHS", "Detections", "HeadGrid",
    "Heads", "Neck", "Predictions", "STAGE_NAMES", "VoxelKP", "build_model", "decode",
    "decode_boxes", "decode_keypoints", "head_grid", "head_stride", "stage_blocks",
]
