"""The released-layout model (experiments/configs/voxelkp_released.py, 111M parameters) filled
through `released_weights.convert` from a state dict with the released checkpoint's keys and
random values runs on a tiny Waymo-grid frame: every head has its width, every value is finite,
no capacity overflows. Needs no torch (the state dict is NumPy)."""

import jax
import numpy as np
import pytest

from experiments.configs import voxelkp_released
from support.released_model import model_shapes, random_state_dict
from support.tiny_scenes import make_scene
from voxelkp_jax import sparse
from voxelkp_jax.model import HEAD_WIDTHS, build_model, released_weights

pytestmark = pytest.mark.slow  # the full-width forward: 53 s CPU, 3 GB, 7.5 min at load 8

# Rows per stage for a frame of a few hundred points (the Waymo defaults hold 150k-voxel frames).
CAPACITIES = dict(conv2=4096, conv3=4096, conv4=2048, conv5=1024, conv6=512, bev=2048, neck=4096)
VOXELS = 1024


def test_converted_released_model_runs_on_a_tiny_frame():
    config = voxelkp_released.get_config()
    config.model.capacities.update(CAPACITIES)
    scene = make_scene(seed=0)                                    # 220 points, 3 humans
    assert 100 < len(scene.points) < 1000
    voxels, _ = sparse.voxelize(scene.points, np.ones(len(scene.points), bool),
                                point_range=config.data.point_range,
                                voxel_size=config.data.voxel_size,
                                max_points_per_voxel=config.data.max_points_per_voxel,
                                capacity=VOXELS, point_features=config.data.point_features)
    assert 50 < int(voxels.mask.sum()) <= len(scene.points)
    variables = released_weights.convert(random_state_dict(), model_shapes(config))
    model = build_model(config.model, batch_size=1)
    predictions = jax.jit(lambda v, x: model.apply(v, x, train=False))(variables, voxels)
    assert {k: int(v) for k, v in predictions.overflow.items()} == dict.fromkeys(
        predictions.overflow, 0)
    mask = np.asarray(predictions.mask)
    assert mask.sum() > 0 and predictions.spatial_shape == (188, 188)
    for name, width in HEAD_WIDTHS.items():
        out = np.asarray(predictions.heads[name])
        assert out.shape == (CAPACITIES["neck"], width), name
        assert np.all(np.isfinite(out)), name
        assert np.any(out[mask] != 0), name
