"""What `voxelkp_jax.build` makes from a run config: the head grid follows the network's own
strides (the cells of the predictions it describes), and each builder reads its sections."""

import jax
import numpy as np

from support.train_cases import POINT_RANGE, VOXEL_SIZE, tiny_config
from voxelkp_jax import build, sparse
from voxelkp_jax.model import build_model, head_stride


def _head_spatial_shape(config) -> tuple[int, ...]:
    """(H, W) of the predictions of `config.model`'s network on `config.data`'s grid (shapes)."""
    shape = sparse.sparse_shape(config.data.point_range, config.data.voxel_size)
    capacity = config.data.max_voxels
    voxels = sparse.SparseVoxels(jax.ShapeDtypeStruct((capacity, 5), np.float32),
                                 jax.ShapeDtypeStruct((capacity, 4), np.int32),
                                 jax.ShapeDtypeStruct((capacity,), bool), shape, 1)
    model = build_model(config.model, batch_size=1)
    variables = jax.eval_shape(model.init, jax.random.key(0), voxels)
    return jax.eval_shape(model.apply, variables, voxels).spatial_shape


def test_head_grid_cells_are_the_networks_output_cells():
    config = tiny_config()
    stride = head_stride(config.model)
    assert stride == 8  # conv2, conv3 and conv4 halve the grid; conv5 and conv6 fuse onto conv4's
    assert _head_spatial_shape(config) == (128 // stride, 128 // stride)
    grid = build.head_grid(config)
    assert grid.origin == (POINT_RANGE[0], POINT_RANGE[1])
    np.testing.assert_allclose(grid.cell_size, (VOXEL_SIZE[0] * stride, VOXEL_SIZE[1] * stride))


def test_head_stride_counts_only_the_strided_convs_before_the_fusion():
    config = tiny_config()
    config.model.stage_down_kernels = (0, 3, 3, 3)   # conv3 keeps conv2's grid
    assert head_stride(config.model) == 4
    config.model.stage_down_kernels = (5, 3, 5, 5)   # conv5 and conv6 are aligned onto conv4
    assert head_stride(config.model) == 8


def test_builders_read_their_sections():
    config = tiny_config()
    config.input.point_capacity, config.input.max_objects = 700, 5
    batch_config = build.batcher(config).config
    assert (batch_config.point_range, batch_config.voxel_size) == (POINT_RANGE, VOXEL_SIZE)
    assert (batch_config.point_capacity, batch_config.max_objects) == (700, 5)
    assert batch_config.max_voxels == config.data.max_voxels
    predictor = build.predictor(config)
    assert predictor.batch_config == batch_config
    assert predictor.grid == build.head_grid(config)
    driver = build.train_driver(config, kind="jit", batch_size=2, devices=jax.devices()[:1])
    assert (driver.kind, driver.frames_per_step) == ("jit", 2)
