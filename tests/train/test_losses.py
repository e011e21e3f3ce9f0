import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs.default import loss_config
from support.objective_cases import (
    GRID,
    predictions_from_targets,
    random_humans,
    random_predictions,
    with_garbage_objects,
    with_garbage_padding,
    without_shared_positives,
)
from voxelkp_jax.boxes import distance_iou
from voxelkp_jax.keypoints import BONES
from voxelkp_jax.metrics import iou_3d_matrix
from voxelkp_jax.train.losses import total_loss
from voxelkp_jax.train.targets import assign_targets

assign = jax.jit(assign_targets, static_argnums=5)


def config(**changes):
    c = loss_config()
    c.update(changes)
    return c


def jitted_loss(c):
    return jax.jit(lambda p, t: total_loss(p, t, GRID, c))


def case(seed, noise=0.3):
    """Predictions near their targets (so that IoUs are neither all 0 nor all 1), the targets, the
    objects and the rng."""
    rng = np.random.default_rng(seed)
    predictions = random_predictions(rng, valid=40)
    humans = random_humans(rng)
    targets = assign(*humans, predictions, GRID)
    predictions = predictions_from_targets(predictions, targets, rng, noise=noise, logit=0.5)
    return predictions, targets, humans, rng


def numpy_decode(row, column):
    """One head row at (b, y, x) -> box [7], keypoints [14, 3] (docs/design.md, Heads)."""
    (x0, y0), (cx, cy) = GRID.origin, GRID.cell_size
    x = x0 + (column[2] + row["loc_x"]) * cx
    y = y0 + (column[1] + row["loc_y"]) * cy
    heading = np.arctan2(row["rot"][1], row["rot"][0])
    box = np.array([x[0], y[0], row["loc_z"][0], *np.exp(row["dim"]), heading])
    return box, np.stack([x[1:], y[1:], row["loc_z"][1:]], axis=-1)


def bones(keypoints):
    return np.array([np.linalg.norm(keypoints[j] - keypoints[i]) for i, j in BONES])


def axis_aligned_diou(a, b):
    """The released DIoU: both boxes as axis-aligned boxes (the heading is not read)."""
    lo_a, hi_a, lo_b, hi_b = a[:3] - a[3:6] / 2, a[:3] + a[3:6] / 2, b[:3] - b[3:6] / 2, b[:3] + \
        b[3:6] / 2
    overlap = np.prod(np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None))
    iou = overlap / (np.prod(a[3:6]) + np.prod(b[3:6]) - overlap)
    diagonal = np.maximum(hi_a, hi_b) - np.minimum(lo_a, lo_b)
    return iou - np.sum((a[:3] - b[:3]) ** 2) / np.sum(diagonal ** 2)


def numpy_terms(predictions, targets, c):
    heads = {k: np.asarray(v, np.float64) for k, v in predictions.heads.items()}
    t = jax.tree.map(lambda x: np.asarray(x, np.float64), targets)
    mask, positive_rows = np.asarray(predictions.mask), np.asarray(targets.positive_rows)
    p = np.clip(1 / (1 + np.exp(-heads["hm"][:, 0])), 1e-4, 1 - 1e-4)
    focal = sum(np.log(p[i]) * (1 - p[i]) ** 2 if positive_rows[i]
                else np.log(1 - p[i]) * p[i] ** 2 * (1 - t.heatmap[i]) ** 4
                for i in range(len(mask)) if mask[i])
    sums = dict(box=0.0, keypoints=0.0, visibility=0.0, iou=0.0, diou=0.0, skeleton=0.0,
                direction=0.0)
    bone_differences, bone_masks = [], []
    objects = list(zip(*np.nonzero(np.asarray(targets.positive)), strict=True))
    weights = np.asarray(c.keypoint_weights)
    for s, o in objects:
        i = int(targets.positive_index[s, o])
        row = {k: v[i] for k, v in heads.items()}
        reg = {k: v[s, o] for k, v in t.regression.items()}
        sums["box"] += (abs(row["loc_x"][0] - reg["loc_x"][0]) + abs(row["loc_y"][0] -
                        reg["loc_y"][0]) + abs(row["loc_z"][0] - reg["loc_z"][0])
                        + np.sum(np.abs(row["dim"] - reg["dim"]))
                        + np.sum(np.abs(row["rot"] - reg["rot"])))
        labelled = (t.visibility[s, o] > 0) if c.mask_missing_keypoints else np.ones(14, bool)
        per_keypoint = sum(np.abs(row[k][1:] - reg[k][1:]) for k in ("loc_x", "loc_y", "loc_z")) / 3
        sums["keypoints"] += np.sum(weights * per_keypoint * labelled)
        sums["visibility"] += np.mean(np.abs(row["vis"] - reg["vis"]))
        if "dir" in row:
            # bin 0: heading in [pi / 4, 5 pi / 4) modulo 2 pi
            target = int(np.mod(t.boxes[s, o, 6] - np.pi / 4, 2 * np.pi) >= np.pi)
            logits = row["dir"]
            sums["direction"] += np.log(np.sum(np.exp(logits))) - logits[target]
        box, keypoints = numpy_decode(row, np.asarray(predictions.coords[i]))
        gt_box = t.boxes[s, o]
        iou = iou_3d_matrix(box[None], gt_box[None])[0, 0]
        sums["iou"] += abs(row["iou"][0] - (2 * iou - 1))
        if c.diou == "rotated":
            sums["diou"] += 1 - float(distance_iou(jnp.asarray(box, jnp.float32),
                                                   jnp.asarray(gt_box, jnp.float32)))
        else:
            sums["diou"] += 1 - axis_aligned_diou(box, gt_box)
        difference = bones(keypoints) - bones(t.keypoints[s, o])
        has_label = t.visibility[s, o] > 0  # a bone needs both ends labelled, always
        bone_mask = np.array([has_label[a] and has_label[b] for a, b in BONES])
        bone_differences.append(difference)
        bone_masks.append(bone_mask)
        huber = np.where(np.abs(difference) <= 1, 0.5 * difference ** 2, np.abs(difference) - 0.5)
        sums["skeleton"] += np.sum(huber * bone_mask)
    n = max(len(objects), 1)
    terms = {k: v / n for k, v in sums.items()}
    if c.skeleton == "batch_mean":
        d, m = np.array(bone_differences), np.array(bone_masks)
        terms["skeleton"] = np.sum(np.abs(np.sum(d * m, 0)) / np.maximum(np.sum(m, 0), 1))
    terms["heatmap"] = -focal / max(np.sum(positive_rows & mask), 1)
    terms["parts"] = 0.0  # these predictions have no part classifier (tests/train/test_parts.py)
    scale = {"heatmap": c.heatmap_weight, "box": c.regression_scale * c.box_weight,
             "keypoints": c.regression_scale * c.keypoint_weight,
             "visibility": c.visibility_weight, "iou": c.iou_weight, "diou": c.diou_weight,
             "skeleton": c.skeleton_weight, "direction": c.direction_weight,
             "parts": c.part_weight}
    return {k: scale[k] * v for k, v in terms.items()}


@pytest.mark.parametrize("seed,changes,direction", [
    (0, {}, False), (1, dict(mask_missing_keypoints=True, skeleton="batch_mean", diou="rotated"),
                     False), (3, {}, True)])
def test_each_term_matches_numpy(seed, changes, direction):
    c = config(**changes)
    predictions, targets, _, rng = case(seed)
    if direction:
        logits = rng.normal(size=(len(predictions.mask), 2)).astype(np.float32)
        predictions = dataclasses.replace(predictions, heads={**predictions.heads, "dir": logits})
    total, terms = jitted_loss(c)(predictions, targets)
    expected = numpy_terms(predictions, targets, c)
    assert set(terms) == set(expected)
    for name, value in expected.items():
        np.testing.assert_allclose(terms[name], value, rtol=2e-4, atol=1e-5, err_msg=name)
    np.testing.assert_allclose(total, sum(terms.values()), rtol=1e-6)
    assert 0 < float(terms["iou"]) and 0 < float(terms["diou"])
    assert (float(terms["direction"]) > 0) == direction


def test_padding_rows_padded_objects_and_unassigned_objects_change_no_loss_and_no_gradient():
    c = config()
    clean, targets, (boxes, box_mask, keypoints, visibility), rng = case(2)
    noisy = with_garbage_padding(clean, rng)
    noisy_boxes = with_garbage_objects(boxes, box_mask, rng)
    # A valid object far outside the grid has no positive and must count for nothing either.
    far_mask = box_mask.copy()
    far_mask[1, -1] = True
    noisy_boxes[1, -1] = (40.0, 40.0, 0.9, 0.8, 0.6, 1.7, 0.0)
    noisy_targets = assign(noisy_boxes, far_mask, keypoints, visibility, noisy, GRID)
    assert int(noisy_targets.objects_without_positive[1]) == 1
    loss = jax.jit(jax.value_and_grad(lambda h, p, t: total_loss(
        dataclasses.replace(p, heads=h), t, GRID, c)[0]))
    value_a, grad_a = loss(clean.heads, clean, targets)
    value_b, grad_b = loss(noisy.heads, noisy, noisy_targets)
    np.testing.assert_array_equal(value_a, value_b)
    chex.assert_trees_all_equal(grad_a, grad_b)
    for g in jax.tree.leaves(grad_b):
        assert np.all(np.asarray(g)[~clean.mask] == 0)


def test_gradients_finite_for_coincident_boxes_and_zero_size_bones():
    rng = np.random.default_rng(4)
    predictions = random_predictions(rng, valid=40)
    boxes, box_mask, keypoints, visibility = random_humans(rng)
    keypoints[:] = boxes[:, :, None, :3]  # every bone has zero length
    targets = assign(boxes, box_mask, keypoints, visibility, predictions, GRID)
    box_mask = without_shared_positives(box_mask, targets)
    targets = assign(boxes, box_mask, keypoints, visibility, predictions, GRID)
    perfect = predictions_from_targets(predictions, targets)  # decoded boxes coincide with gt
    for kind in ("huber", "batch_mean"):
        c = config(skeleton=kind)
        loss = jax.jit(jax.value_and_grad(lambda h, c=c: total_loss(
            dataclasses.replace(perfect, heads=h), targets, GRID, c), has_aux=True))
        (_, terms), grads = loss(perfect.heads)
        for g in jax.tree.leaves(grads):
            assert np.all(np.isfinite(g))
        for name in ("box", "keypoints", "visibility", "iou", "skeleton"):
            np.testing.assert_allclose(terms[name], 0.0, atol=1e-4, err_msg=f"{kind} {name}")


def test_released_reductions_and_no_heading_gradient_from_diou():
    """The keypoint term is the mean of its x, y and z errors and the visibility term the mean over
    the 14 keypoints (the released head's reductions); the released DIoU sends the heading nothing,
    the rotated one does."""
    c = config()
    predictions, targets, _, _ = case(11, noise=0.0)
    exact = predictions_from_targets(predictions, targets)
    _, base = jitted_loss(c)(exact, targets)
    objects = int(np.sum(targets.positive))
    rows = np.asarray(targets.positive_index)[np.asarray(targets.positive)]
    row = next(r for r in rows if np.sum(rows == r) == 1)    # the positive of one object alone
    heads = {name: np.array(value) for name, value in exact.heads.items()}
    heads["loc_x"][row, 1] += 0.6                            # nose x off by 0.6 cells (weight 1)
    heads["vis"][row, 3] += 0.7                              # one visibility off by 0.7
    _, terms = jitted_loss(c)(dataclasses.replace(exact, heads=heads), targets)
    np.testing.assert_allclose(terms["keypoints"] - base["keypoints"],
                               c.regression_scale * c.keypoint_weight * 0.6 / 3 / objects,
                               rtol=1e-4)
    np.testing.assert_allclose(terms["visibility"] - base["visibility"],
                               c.visibility_weight * 0.7 / 14 / objects, rtol=1e-4)

    noisy = case(11)[0]
    for kind, moves_heading in (("axis_aligned", False), ("rotated", True)):
        diou_grad = jax.jit(jax.grad(lambda h, kind=kind: total_loss(
            dataclasses.replace(noisy, heads=h), targets, GRID, config(diou=kind))[1]["diou"]))
        rot = np.asarray(diou_grad(noisy.heads)["rot"])
        assert np.any(rot != 0) == moves_heading, kind


def test_replica_shares_add_up_to_the_single_device_loss():
    """Two one-sample replicas under vmap with an axis name against one two-sample device; the
    batch-mean skeleton is the one term that is not a plain sum over objects."""
    c = config(skeleton="batch_mean", mask_missing_keypoints=True)
    predictions, targets, _, _ = case(5)
    rows = [np.asarray(predictions.coords[:, 0] == d) & np.asarray(predictions.mask)
            for d in (0, 1)]
    cap = max(int(np.sum(r)) for r in rows)

    def replica(d):
        order = np.concatenate([np.nonzero(rows[d])[0], np.nonzero(~rows[d])[0]])[:cap]
        part = dataclasses.replace(
            predictions, heads={k: v[order] for k, v in predictions.heads.items()},
            coords=np.asarray(predictions.coords[order]) * np.array([0, 1, 1], np.int32),
            mask=np.arange(cap) < np.sum(rows[d]), batch_size=1)
        humans = [x[d:d + 1] for x in (targets.boxes, targets.positive, targets.keypoints,
                                        targets.visibility)]
        return part, assign(*humans, part, GRID)

    parts = [replica(d) for d in (0, 1)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *parts)

    def share(p, t):
        return total_loss(p, t, GRID, c, axis_name="devices")

    totals, terms = jax.jit(jax.vmap(share, axis_name="devices"))(*stacked)
    expected_total, expected_terms = jitted_loss(c)(predictions, targets)
    np.testing.assert_allclose(jnp.sum(totals), expected_total, rtol=1e-5)
    for name, value in expected_terms.items():
        np.testing.assert_allclose(jnp.sum(terms[name]), value, rtol=1e-5, atol=1e-6,
                                   err_msg=name)

    def replica_total(heads, p, t):
        return jnp.sum(jax.vmap(share, axis_name="devices")(
            dataclasses.replace(p, heads=heads), t)[0])

    grads = jax.jit(jax.grad(replica_total))(stacked[0].heads, *stacked)
    expected_grads = jax.jit(jax.grad(lambda h: total_loss(
        dataclasses.replace(predictions, heads=h), targets, GRID, c)[0]))(predictions.heads)
    for d, (part, _) in enumerate(parts):
        order = np.concatenate([np.nonzero(rows[d])[0], np.nonzero(~rows[d])[0]])[:cap]
        valid = np.asarray(part.mask)
        for name in expected_grads:
            np.testing.assert_allclose(np.asarray(grads[name][d])[valid],
                                       np.asarray(expected_grads[name])[order][valid],
                                       rtol=1e-4, atol=1e-7, err_msg=name)


def test_compiles_once_and_rejects_bad_config():
    c = config()
    counted = jax.jit(chex.assert_max_traces(lambda p, t: total_loss(p, t, GRID, c), n=1))
    for seed in (6, 7):
        counted(*case(seed)[:2])
    predictions, targets, _, _ = case(8)
    with pytest.raises(ValueError, match="keypoint_weights"):
        total_loss(predictions, targets, GRID, config(keypoint_weights=(1.0,) * 13))
    with pytest.raises(ValueError, match="skeleton"):
        total_loss(predictions, targets, GRID, config(skeleton="l2"))
    with pytest.raises(ValueError, match="loss.diou"):
        total_loss(predictions, targets, GRID, config(diou="giou"))


def test_naive3d_rows_give_the_bev_loss():
    """The same rows as (b, z, y, x) at one z level: the same targets and the same loss."""
    c = config()
    predictions, targets, humans, _ = case(10)
    naive = dataclasses.replace(predictions, coords=np.insert(predictions.coords, 1, 0, axis=1),
                                spatial_shape=(1, *predictions.spatial_shape))
    total, _ = jitted_loss(c)(predictions, targets)
    naive_total, _ = jitted_loss(c)(naive, assign(*humans, naive, GRID))
    np.testing.assert_allclose(naive_total, total, rtol=1e-6)


def test_dense_regression_weighs_every_owned_row():
    c = config(dense_regression=True)
    predictions, targets, _, rng = case(12)
    logits = rng.normal(size=(len(predictions.mask), 2)).astype(np.float32)
    predictions = dataclasses.replace(predictions, heads={**predictions.heads, "dir": logits})
    _, terms = jitted_loss(c)(predictions, targets)
    heads = {k: np.asarray(v, np.float64) for k, v in predictions.heads.items()}
    dense = {k: np.asarray(v, np.float64) for k, v in targets.dense_regression.items()}
    weight = np.asarray(targets.dense_weight, np.float64)
    objects = int(np.sum(targets.positive))
    box = sum(np.abs(heads[k][:, 0] - dense[k][:, 0]) for k in ("loc_x", "loc_y", "loc_z")) + \
        np.sum(np.abs(heads["dim"] - dense["dim"]) + 0, axis=1) + \
        np.sum(np.abs(heads["rot"] - dense["rot"]), axis=1)
    per_keypoint = sum(np.abs(heads[k][:, 1:] - dense[k][:, 1:]) for k in ("loc_x", "loc_y",
                                                                              "loc_z")) / 3
    keypoints = np.sum(per_keypoint * np.asarray(c.keypoint_weights), axis=1)
    visibility = np.mean(np.abs(heads["vis"] - dense["vis"]), axis=1)
    heading = np.arctan2(dense["rot"][:, 1], dense["rot"][:, 0])
    label = (np.mod(heading - np.pi / 4, 2 * np.pi) >= np.pi).astype(int)
    cross_entropy = np.log(np.sum(np.exp(logits), 1)) - logits[np.arange(len(label)), label]
    expected = {"box": c.regression_scale * c.box_weight * box,
                "keypoints": c.regression_scale * c.keypoint_weight * keypoints,
                "visibility": c.visibility_weight * visibility,
                "direction": c.direction_weight * cross_entropy}
    for name, values in expected.items():
        np.testing.assert_allclose(terms[name], np.sum(weight * values) / objects, rtol=2e-4,
                                   err_msg=name)
    # the other terms stay at the positive rows
    _, sparse_terms = jitted_loss(config())(predictions, targets)
    for name in ("heatmap", "iou", "diou", "skeleton"):
        np.testing.assert_allclose(terms[name], sparse_terms[name], rtol=1e-6, err_msg=name)
