"""`model.keypoint_frame = "heading"` and "detached_heading": keypoint offsets regressed in each
row's own heading frame and turned into the vehicle frame by the row's regressed (cos, sin)."""

import jax
import numpy as np

from experiments import config_checks
from support.train_cases import batch_of_scenes, tiny_config
from voxelkp_jax.model import build_model
from voxelkp_jax.model.heads import keypoints_from_heading_frame


def _heads(rot, u, v):
    rows = len(rot)
    loc_x = np.concatenate([np.full((rows, 1), 0.25), u], axis=1).astype(np.float32)
    loc_y = np.concatenate([np.full((rows, 1), -0.5), v], axis=1).astype(np.float32)
    return {"rot": np.asarray(rot, np.float32), "loc_x": loc_x, "loc_y": loc_y,
            "loc_z": np.ones((rows, 15), np.float32), "hm": np.zeros((rows, 1), np.float32)}


def test_offsets_turn_by_the_regressed_cos_and_sin():
    u, v = np.zeros((3, 14)), np.zeros((3, 14))
    u[:, 0], v[:, 1] = 1.0, 1.0  # keypoint 0 one cell ahead, keypoint 1 one cell to the left
    # a quarter turn, a half turn, and an unnormalised (cos, sin) twice a unit one
    heads = _heads([[0.0, 1.0], [-1.0, 0.0], [2.0, 0.0]], u, v)
    out = keypoints_from_heading_frame(heads)
    np.testing.assert_allclose(out["loc_x"][:, 1:3], [[0, -1], [-1, 0], [2, 0]], atol=1e-7)
    np.testing.assert_allclose(out["loc_y"][:, 1:3], [[1, 0], [0, -1], [0, 2]], atol=1e-7)
    np.testing.assert_array_equal(out["loc_x"][:, 3:], 0.0)
    # the box centre's channel and every other head are left alone
    np.testing.assert_array_equal(out["loc_x"][:, 0], 0.25)
    np.testing.assert_array_equal(out["loc_y"][:, 0], -0.5)
    for name in ("rot", "loc_z", "hm"):
        np.testing.assert_array_equal(out[name], heads[name])


def test_the_heading_frame_model_is_the_vehicle_frame_model_turned():
    config = tiny_config()
    voxels = batch_of_scenes([0, 1]).sparse_voxels()
    vehicle = build_model(config.model, batch_size=2)
    # Jitted: run op by op, the two models' init and apply took minutes of the suite.
    variables = jax.jit(vehicle.init)(jax.random.key(0), voxels)
    config.model.keypoint_frame = "heading"
    heading = build_model(config.model, batch_size=2)
    # the same parameters: the setting adds none
    assert jax.tree.structure(jax.eval_shape(heading.init, jax.random.key(0), voxels)) == \
        jax.tree.structure(variables)
    plain = jax.jit(vehicle.apply)(variables, voxels)
    expected = keypoints_from_heading_frame(plain.heads)
    got = jax.jit(heading.apply)(variables, voxels).heads
    assert set(got) == set(expected)
    for name in got:
        np.testing.assert_allclose(got[name], expected[name], rtol=1e-6, atol=1e-6)
    rows = np.asarray(plain.mask)
    turned = np.asarray(got["loc_x"])[rows, 1:] - np.asarray(plain.heads["loc_x"])[rows, 1:]
    assert np.abs(turned).max() > 1e-3


def test_the_heading_frame_needs_square_cells():
    config = tiny_config()
    config.model.keypoint_frame = "heading"
    assert not config_checks.problems(config)
    config.data.voxel_size = (0.1, 0.2, 0.15)
    assert any("square cells" in p for p in config_checks.problems(config))
    config.model.keypoint_frame = "front"
    assert any("model.keypoint_frame" in p for p in config_checks.problems(config))


def test_the_detached_heading_turns_by_the_unit_heading_and_trains_no_heading():
    u, v = np.zeros((3, 14)), np.zeros((3, 14))
    u[:, 0] = 1.0
    # twice a quarter turn, a half turn, and (0, 0), which turns by nothing
    heads = _heads([[0.0, 2.0], [-0.5, 0.0], [0.0, 0.0]], u, v)
    out = keypoints_from_heading_frame(heads, detached=True)
    np.testing.assert_allclose(out["loc_x"][:, 1], [0, -1, 1], atol=1e-7)
    np.testing.assert_allclose(out["loc_y"][:, 1], [1, 0, 0], atol=1e-7)

    def turned_sum(rot, detached):
        turned = keypoints_from_heading_frame({**heads, "rot": rot}, detached=detached)
        return (turned["loc_x"] + turned["loc_y"]).sum()

    rot = jax.numpy.asarray(heads["rot"])
    assert np.abs(np.asarray(jax.grad(turned_sum)(rot, False))).max() > 0
    np.testing.assert_array_equal(jax.grad(turned_sum)(rot, True), 0.0)
