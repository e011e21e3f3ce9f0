"""Every number of docs/design.md (Network, Heads) on the built paper model, by shape-only
evaluation at Waymo scale."""

import functools

import flax.linen as nn
import jax
import numpy as np
import pytest

from experiments.configs import synthetic_demo, voxelkp_waymo
from voxelkp_jax import sparse
from voxelkp_jax.model import HEAD_WIDTHS, build_model
from voxelkp_jax.nn.stage import Stage

CAPACITY = 150_000


def input_voxels(config) -> sparse.SparseVoxels:
    """Shapes of one frame's voxels at the config's grid, at the paper's 150k capacity."""
    spatial_shape = sparse.sparse_shape(config.data.point_range, config.data.voxel_size)
    return sparse.SparseVoxels(
        jax.ShapeDtypeStruct((CAPACITY, 5), np.float32),
        jax.ShapeDtypeStruct((CAPACITY, 4), np.int32),
        jax.ShapeDtypeStruct((CAPACITY,), bool), spatial_shape, 1)


@functools.cache
def paper_model():
    """(config, params shapes, intermediates, predictions) of the paper model, shapes only."""
    config = voxelkp_waymo.get_config()
    voxels = input_voxels(config)
    model = build_model(config.model, batch_size=1)
    variables = jax.eval_shape(model.init, jax.random.key(0), voxels)
    predictions, state = jax.eval_shape(
        functools.partial(model.apply, mutable=["intermediates"]), variables, voxels)
    return config, variables["params"], state["intermediates"], predictions


def kernel(params, *path):
    for key in path:
        params = params[key]
    return params["kernel"].shape


def stage_blocks(params):
    """Block kinds in order and their parameters without the scan axis: a stage's blocks are one
    scanned unit (see `voxelkp_jax.nn.stage`), so every block parameter has the repeats in front."""
    blocks = params["blocks"]
    unit = sorted(blocks)
    repeats = {leaf.shape[0] for leaf in jax.tree.leaves(blocks)}
    assert len(repeats) == 1
    (repeats,) = repeats
    strip = lambda tree: jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), tree)
    return [(name.split("_")[1], strip(blocks[name])) for name in unit] * repeats


def test_input_grid_is_61_by_1504_by_1504():
    config, *_ = paper_model()
    assert sparse.sparse_shape(config.data.point_range, config.data.voxel_size) == (61, 1504, 1504)
    assert (config.data.max_points_per_voxel, config.data.max_voxels) == (5, 150_000)


def test_stem_channels_kernels_and_strides():
    _, params, inter, _ = paper_model()
    assert kernel(params, "conv_input", "conv") == (3, 3, 3, 5, 32)
    for stage, channels in (("conv1", 32), ("conv2", 64)):
        blocks = stage_blocks(params[stage])
        assert [kind for kind, _ in blocks] == ["res", "res"]
        for _, block in blocks:
            for conv in ("conv1", "conv2"):
                assert kernel(block, conv, "conv") == (3, 3, 3, channels, channels)
    assert kernel(params, "conv2", "down") == (5, 5, 5, 32, 64)
    assert inter["conv1"]["output"][0].spatial_shape == (61, 1504, 1504)
    assert inter["conv2"]["output"][0].spatial_shape == (31, 752, 752)


@pytest.mark.parametrize("stage, down, c_in, c_out, blocks, grid", [
    ("conv3", 5, 64, 128, ["ssk", "ssk"], (16, 376, 376)),
    ("conv4", 3, 128, 256, ["ssk", "ssk"], (8, 188, 188)),
    ("conv5", 3, 256, 256, ["ssk", "box", "ssk", "box"], (4, 94, 94)),
    ("conv6", 3, 256, 256, ["ssk", "box", "ssk", "box"], (2, 47, 47)),
])
def test_stage(stage, down, c_in, c_out, blocks, grid):
    _, params, inter, _ = paper_model()
    p = params[stage]
    assert kernel(p, "down") == (down,) * 3 + (c_in, c_out)
    assert [kind for kind, _ in stage_blocks(p)] == blocks
    assert inter[stage]["output"][0].spatial_shape == grid
    assert inter[stage]["output"][0].features.shape[1] == c_out
    for kind, block in stage_blocks(p):
        if kind == "ssk":
            assert kernel(block, "sk", "branch3", "conv") == (3, 3, 3, c_out, c_out)
            assert kernel(block, "sk", "branch5", "conv") == (5, 5, 5, c_out, c_out)
            assert kernel(block, "sk", "squeeze") == (c_out, c_out // 4)     # Z = 25 % of C
            assert kernel(block, "sk", "expand3") == (c_out // 4, c_out)
            assert "bias" not in block["sk"]["squeeze"]
        else:
            attention = block["attention"]
            for proj in ("query", "key", "value", "out"):
                assert attention[proj]["kernel"].shape == (c_out, c_out)
                assert attention[proj]["bias"].shape == (c_out,)
            assert kernel(block, "mlp1") == kernel(block, "mlp2") == (c_out, c_out)
    for i in range(3):
        assert kernel(p, "mlp_branch", f"linear{i}") == (c_out, c_out)


def test_attention_has_four_heads_of_64_at_256_channels():
    config, *_ = paper_model()
    model = build_model(config.model, batch_size=1)
    assert model.attention_heads == 4 and 256 // model.attention_heads == 64
    assert tuple(model.box_size) == (6, 6, 6)


def test_bev_height_encoding_neck_and_heads():
    _, params, _, predictions = paper_model()
    for r, depth in enumerate((8, 4, 2)):
        assert kernel(params, "bev", f"height{r}", "conv") == (depth, 1, 1, 256, 384)
        assert "bias" not in params["bev"][f"height{r}"]["conv"]
    assert kernel(params, "neck", "conv") == (3, 3, 384, 384)
    assert "bias" not in params["neck"]["conv"]
    assert kernel(params, "neck", "subm") == (3, 3, 384, 384)
    assert params["neck"]["subm"]["bias"].shape == (384,)
    assert predictions.spatial_shape == (188, 188)             # output stride 8 of 1504
    # The eight heads' 3x3 convs are one fused conv, 384 output channels per head.
    assert kernel(params, "heads", "conv") == (3, 3, 384, 384 * len(HEAD_WIDTHS))
    assert params["heads"]["conv"]["bias"].shape == (384 * len(HEAD_WIDTHS),)
    for name, width in HEAD_WIDTHS.items():
        assert kernel(params, "heads", name) == (384, width)
        assert predictions.heads[name].shape[1] == width
    assert {k: v for k, v in HEAD_WIDTHS.items()} == {
        "hm": 1, "dim": 3, "rot": 2, "iou": 1, "loc_x": 15, "loc_y": 15, "loc_z": 15, "vis": 14}
    assert predictions.coords.shape[1] == 3
    assert predictions.mask.shape == predictions.coords.shape[:1]
    assert set(predictions.overflow) == {"conv2", "conv3", "conv4", "conv5", "conv6", "bev", "neck"}


def test_without_channel_compensation_height_encoding_neck_and_heads_all_run_at_256():
    config = voxelkp_waymo.get_config()
    config.model.channel_compensation = False
    model = build_model(config.model, batch_size=1)
    params = jax.eval_shape(model.init, jax.random.key(0), input_voxels(config))["params"]
    for r, depth in enumerate((8, 4, 2)):
        assert kernel(params, "bev", f"height{r}", "conv") == (depth, 1, 1, 256, 256)
    assert kernel(params, "neck", "conv") == kernel(params, "neck", "subm") == (3, 3, 256, 256)
    assert kernel(params, "heads", "conv") == (3, 3, 256, 256 * len(HEAD_WIDTHS))
    for name, width in HEAD_WIDTHS.items():
        assert kernel(params, "heads", name) == (256, width)


def test_the_sk_large_branch_settings_reach_every_stage():
    """`model.ssk_large_kernel` / `ssk_large_dilation` from the config to each stage's table and
    kernel (tests/nn/test_stage.py checks what a stage computes with them)."""
    config = synthetic_demo.get_config()
    config.model.ssk_large_kernel, config.model.ssk_large_dilation = 3, 2
    capacity = config.data.max_voxels
    voxels = sparse.SparseVoxels(
        jax.ShapeDtypeStruct((capacity, 5), np.float32),
        jax.ShapeDtypeStruct((capacity, 4), np.int32), jax.ShapeDtypeStruct((capacity,), bool),
        sparse.sparse_shape(config.data.point_range, config.data.voxel_size), 1)
    seen = {}

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, Stage) and context.method_name == "__call__":
            seen[context.module.name] = (context.module.ssk_large_kernel,
                                         context.module.ssk_large_dilation)
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        params = jax.eval_shape(build_model(config.model, batch_size=1).init,
                                jax.random.key(0), voxels)["params"]
    for stage in ("conv3", "conv4", "conv5", "conv6"):
        assert seen[stage] == (3, 2), stage
        channels = config.model.stage_channels[int(stage[-1]) - 3]
        assert kernel(params, stage, "blocks", "block0_ssk", "sk", "branch5", "conv") == (
            1, 3, 3, 3, channels, channels), stage
