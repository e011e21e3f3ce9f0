"""The backbone's part classifier (`model.part_stage`, `voxelkp_jax.train.parts`): labels against a
brute-force search, the loss against NumPy's cross-entropy, padding that counts for nothing, the
model's rows and their places, and the config's refusal of a weight without a stage."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import config_checks
from experiments.configs.default import loss_config
from support.objective_cases import random_humans
from support.train_cases import batch_of_scenes, tiny_config
from voxelkp_jax import build
from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.model import build_model
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.predictions import PART_CLASSES
from voxelkp_jax.train.losses import total_loss
from voxelkp_jax.train.parts import BACKGROUND, part_labels, part_loss
from voxelkp_jax.train.targets import targets_for_batch

GRID = HeadGrid.from_voxelization((-4.8, -4.8, 0.0, 4.8, 4.8, 3.2), (0.1, 0.1, 0.1), stride=8)


def random_parts(rng, keypoints, rows=300, valid=260):
    """Rows of `keypoints`' B frames, half of them near a keypoint of their frame, half anywhere
    over the humans' 9.6 m x 9.6 m x 2 m; random logits; padding rows hold garbage."""
    frame = rng.integers(0, keypoints.shape[0], rows).astype(np.int32)
    near = keypoints.reshape(keypoints.shape[0], -1, 3)[
        frame, rng.integers(0, keypoints.shape[1] * NUM_KEYPOINTS, rows)]
    centres = np.where(np.arange(rows)[:, None] % 2 == 0,
                       near + rng.normal(0.0, 0.2, (rows, 3)),
                       rng.uniform((-4.8, -4.8, 0.0), (4.8, 4.8, 2.0), (rows, 3)))
    cells = (centres - np.asarray(GRID.voxel_origin)) / np.asarray(GRID.voxel_size)
    mask = np.arange(rows) < valid
    rng.shuffle(mask)
    return {"logits": rng.normal(size=(rows, PART_CLASSES)).astype(np.float32),
            "cells": cells.astype(np.float32), "batch": frame, "mask": mask}


def brute_force_labels(parts, keypoints, visibility, box_mask, radius):
    centres = np.asarray(GRID.voxel_origin) + parts["cells"] * np.asarray(GRID.voxel_size)
    labels = np.full(len(centres), BACKGROUND)
    for i, (centre, frame) in enumerate(zip(centres, parts["batch"], strict=True)):
        best = np.inf
        for o in range(box_mask.shape[1]):
            for k in range(NUM_KEYPOINTS):
                if box_mask[frame, o] and visibility[frame, o, k] > 0:
                    d = np.linalg.norm(keypoints[frame, o, k] - centre)
                    if d < best:
                        best, labels[i] = d, (k if d <= radius else BACKGROUND)
    return labels


@pytest.mark.parametrize("radius", [0.15, 0.5])
def test_labels_are_the_nearest_labelled_keypoint_of_the_rows_own_frame(radius):
    rng = np.random.default_rng(0)
    _, box_mask, keypoints, visibility = random_humans(rng)
    parts = random_parts(rng, keypoints)
    labels = np.asarray(jax.jit(part_labels, static_argnames="radius", static_argnums=4)(
        parts, keypoints, visibility, box_mask, GRID, radius=radius))
    expected = brute_force_labels(parts, keypoints, visibility, box_mask, radius)
    np.testing.assert_array_equal(labels, expected)
    # both kinds occur, so the comparison says something
    assert 0 < np.sum(labels != BACKGROUND) < len(labels)


def test_a_grid_without_the_voxels_geometry_is_refused():
    rng = np.random.default_rng(1)
    _, box_mask, keypoints, visibility = random_humans(rng)
    with pytest.raises(ValueError, match="from_voxelization"):
        part_labels(random_parts(rng, keypoints), keypoints, visibility, box_mask,
                    HeadGrid(origin=(0.0, 0.0), cell_size=(0.8, 0.8)), radius=0.5)


def test_the_loss_is_the_mean_cross_entropy_of_the_valid_rows_and_ignores_padding():
    rng = np.random.default_rng(2)
    parts = random_parts(rng, random_humans(rng)[2])
    labels = rng.integers(0, PART_CLASSES, len(parts["mask"])).astype(np.int32)
    logits = parts["logits"].astype(np.float64)
    log_softmax = logits - np.log(np.sum(np.exp(logits), axis=1, keepdims=True))
    expected = -np.mean(log_softmax[np.arange(len(labels)), labels][parts["mask"]])
    loss, grad = jax.value_and_grad(lambda lg: part_loss({**parts, "logits": lg}, labels))(
        jnp.asarray(parts["logits"]))
    np.testing.assert_allclose(loss, expected, rtol=1e-6)
    assert not np.any(np.asarray(grad)[~parts["mask"]])
    garbage = np.where(parts["mask"][:, None], parts["logits"], 1e3).astype(np.float32)
    np.testing.assert_allclose(part_loss({**parts, "logits": garbage}, labels), loss, rtol=1e-6)


def test_the_model_classifies_the_named_stages_rows_where_they_lie():
    config = tiny_config()
    batch = batch_of_scenes([0, 1])
    voxels = batch.sparse_voxels()
    plain = build_model(config.model, batch_size=2)
    # Shapes alone for the model without parts, and jitted for the one with them: run op by op,
    # the two inits and applies took minutes of the suite.
    variables = jax.eval_shape(plain.init, jax.random.key(0), voxels)
    assert jax.eval_shape(plain.apply, variables, voxels).parts is None
    config.model.part_stage = "conv3"
    model = build_model(config.model, batch_size=2)
    with_parts = jax.jit(model.init)(jax.random.key(0), voxels)
    # one Linear more, on conv3's channels; every other parameter as without it
    params = dict(with_parts["params"])
    part_params = params.pop("parts")
    assert part_params["kernel"].shape == (config.model.stage_channels[0], PART_CLASSES)
    assert jax.tree.structure(params) == jax.tree.structure(dict(variables["params"]))
    predictions, state = jax.jit(functools.partial(model.apply, mutable=("intermediates",)))(
        with_parts, voxels)
    conv3 = state["intermediates"]["conv3"]["output"][0]
    parts = predictions.parts
    np.testing.assert_array_equal(parts["mask"], conv3.mask)
    np.testing.assert_array_equal(parts["batch"], conv3.coords[:, 0])
    # conv2 and conv3 each halve the grid: a row's receptive field is centred on input voxel
    # 4 * its coordinate, (x, y, z) order
    np.testing.assert_array_equal(parts["cells"], conv3.coords[:, :0:-1] * 4 + 0.5)
    assert parts["logits"].shape == (conv3.mask.shape[0], PART_CLASSES)
    assert not np.any(np.asarray(parts["logits"])[~np.asarray(conv3.mask)])


def test_the_loss_adds_the_weighted_part_term():
    config = tiny_config()
    config.model.part_stage = "conv4"
    batch = batch_of_scenes([0, 1])
    voxels = batch.sparse_voxels()
    model = build_model(config.model, batch_size=2)
    variables = jax.jit(model.init)(jax.random.key(0), voxels)
    predictions = jax.jit(model.apply)(variables, voxels)
    grid = build.head_grid(config)
    c = loss_config()
    c.part_weight = 0.5

    @jax.jit  # one compile instead of op-by-op dispatch: the test's CPU 57 -> 50 s
    def losses(batch, predictions):
        targets = targets_for_batch(batch, predictions, grid)
        total, terms = total_loss(predictions, targets, grid, c)
        labels = part_labels(predictions.parts, targets.keypoints, targets.visibility,
                             targets.positive, grid, radius=c.part_radius)
        return total, terms, labels, part_loss(predictions.parts, labels)

    total, terms, labels, unweighted = losses(batch, predictions)
    np.testing.assert_allclose(terms["parts"], 0.5 * unweighted, rtol=1e-6)
    assert np.any(np.asarray(labels)[np.asarray(predictions.parts["mask"])] != BACKGROUND)
    np.testing.assert_allclose(total, sum(terms.values()), rtol=1e-6)


def test_a_part_weight_without_a_stage_is_refused():
    config = tiny_config()
    config.loss.part_weight = 1.0
    assert any("model.part_stage is empty" in p for p in config_checks.problems(config))
    config.model.part_stage = "conv5"
    assert not config_checks.problems(config)
    config.model.part_stage = "conv9"
    assert any("model.part_stage" in p for p in config_checks.problems(config))
