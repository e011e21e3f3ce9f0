"""The reduced task of the heading diagnosis: the network alone, trained on one human at a time.

    python -m experiments.crop_task --config=experiments/configs/synthetic_demo.py \
        [--task=front_back|heading] [--steps 1000] [--crops 16] [--every 250] [--out FILE.json]

Every human of the config's training split becomes a crop: the points within 2 m (x, y) of its
box centre, moved so that the centre is the origin and turned so that its heading is 0. The
config's network (stem, stages, BEV fusion, neck and heads, at capacities sized for a crop) sees
`--crops` crops a step, each voxelized on a 4 m x 4 m grid whose centre head cell holds the human;
the output of the heads at that cell is trained:

- `front_back`: the crop is turned by 0 or 180 degrees at random and the first `rot` output is the
  logit of which (binary cross-entropy): the body's axis is given, only its front is asked;
- `heading`: the crop is turned by a random angle and `rot` regresses (cos, sin) of the heading
  with the heads' L1, as in full training.

Crops are mirrored across the heading's axis at random (the front stays the front) and, with
`--shift`, moved by up to that many metres in x and y. Adam, constant
learning rate. Every `--every` steps the validation split's humans are scored: the share whose
front is right (`front_back`: the logit's sign; `heading`: within 90 degrees) and, for `heading`,
within 30 degrees. If the network learns here what it does not learn in full training, the block
is in the heads, targets or recipe of full training, not in what the network can represent
(docs/results/learning.md).
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import flags

from experiments import cli, outputs, run_config
from voxelkp_jax import inputs, sparse
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.boxes import rotate_z, world_to_box
from voxelkp_jax.data.frame import HUMAN, Dataset
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.metrics.accumulator import HEADING_TOLERANCE, heading_error
from voxelkp_jax.model.voxelkp import build_model

TASKS = ("front_back", "heading")
HALF_EXTENT = 2.0                   # metres: the crop grid spans [-2, 2] in x and y
CENTRE_CELL = 2                     # head cell (x and y) holding the origin: 4 m / 0.8 m = 5 cells
CROP_POINTS = 1500                  # point capacity of a crop
CROP_VOXELS = 800                   # voxel capacity of a crop
# Rows per crop after each strided conv: a crop holds one to three people.
CROP_CAPACITIES = dict(conv2=600, conv3=300, conv4=100, conv5=40, conv6=16, bev=40, neck=40)


def define_flags(flag_values) -> None:
    flags.DEFINE_enum("task", "front_back", TASKS,
                      "the crop task: front against back, or the heading", flag_values=flag_values)
    cli.define(flag_values, "steps", cli.positive_int, 1000, "training steps")
    cli.define(flag_values, "crops", cli.positive_int, 16, "crops a step")
    cli.define(flag_values, "learning-rate", cli.positive_float, 1e-3, "Adam's learning rate")
    cli.define(flag_values, "every", cli.positive_int, 250, "steps between validations")
    cli.define(flag_values, "train-frames", cli.positive_int, 300,
               "training frames whose humans are cropped")
    cli.define(flag_values, "shift", cli.non_negative_float, 0.0,
               "crops move by up to this many metres in x and y (the human then stands anywhere "
               "in its head cell, as in full frames, for --shift 0.4 with 0.8 m cells)")
    cli.define(flag_values, "seed", cli.non_negative_int, 0, "seed of the crops and weights")
    cli.define(flag_values, "out", cli.output_file, None, "JSON file to write")
    outputs.define_overwrite_flag(flag_values, "the --out file")


def human_crops(dataset: Dataset, frames: int) -> list[np.ndarray]:
    """Points [n, 5] near each human of the first `frames` frames, in its box frame (x forward)."""
    crops = []
    for i in range(min(frames, len(dataset))):
        frame = dataset[i]
        for box in frame.boxes[frame.box_class == HUMAN]:
            near = np.all(np.abs(frame.points[:, :2] - box[:2]) < 1.5 * HALF_EXTENT, axis=1)
            if near.sum() < 5:
                continue
            points = frame.points[near].copy()
            flat_box = np.concatenate([box[:2], [0.0], box[3:]])  # keep absolute heights
            points[:, :3] = world_to_box(points[:, :3], flat_box)
            crops.append(points)
    return crops


def crop_batch(crops: list[np.ndarray], indices: np.ndarray, task: str,
               rng: np.random.Generator, point_range, shift: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points [N, CROP_POINTS, 5], mask [N, CROP_POINTS], targets [N]): the label (0 / 1) for
    front_back, the heading (radians) for heading."""
    points = np.zeros((len(indices), CROP_POINTS, 5), np.float32)
    mask = np.zeros((len(indices), CROP_POINTS), bool)
    targets = np.zeros(len(indices), np.float32)
    for row, index in enumerate(indices):
        crop = crops[index].copy()
        if rng.random() < 0.5:
            crop[:, 1] *= -1
        if task == "front_back":
            targets[row] = rng.integers(0, 2)
            angle = np.pi * targets[row]
        else:
            angle = targets[row] = rng.uniform(-np.pi, np.pi)
        crop[:, :3] = rotate_z(crop[:, :3], angle)
        crop[:, :2] += rng.uniform(-shift, shift, 2)
        inside = np.all((crop[:, :3] >= point_range[:3]) & (crop[:, :3] < point_range[3:]), 1)
        crop = crop[inside][:CROP_POINTS]
        points[row, :len(crop)] = crop
        mask[row, :len(crop)] = True
    return points, mask, targets


def run(config, task: str, steps: int, crops_per_step: int, learning_rate: float, every: int,
        train_frames: int, seed: int, shift: float = 0.0) -> dict:
    splits = inputs.open_splits(config.input, make_missing=False)
    train, val = human_crops(splits["train"], train_frames), human_crops(splits["val"], 10 ** 9)
    if len(train) < crops_per_step or len(val) < crops_per_step:
        raise ValueError(f"{len(train)} training and {len(val)} validation crops; --crops "
                         f"{crops_per_step} needs at least that many of each")
    z0, z1 = config.data.point_range[2], config.data.point_range[5]
    point_range = np.array([-HALF_EXTENT, -HALF_EXTENT, z0, HALF_EXTENT, HALF_EXTENT, z1])
    model_config = config.model
    model_config.capacities.update(CROP_CAPACITIES)
    model = build_model(model_config, batch_size=crops_per_step)

    def voxelize(points, mask):
        return sparse.voxelize_batch(points, mask, point_range=tuple(point_range),
                                     voxel_size=tuple(config.data.voxel_size),
                                     max_points_per_voxel=config.data.max_points_per_voxel,
                                     capacity=CROP_VOXELS,
                                     point_features=config.data.point_features)[0]

    def centre_outputs(predictions):
        coords = predictions.coords
        at_centre = (predictions.mask[None] & (coords[None, :, 1] == CENTRE_CELL)
                     & (coords[None, :, 2] == CENTRE_CELL)
                     & (coords[None, :, 0] == jnp.arange(crops_per_step)[:, None]))
        return predictions.heads["rot"][jnp.argmax(at_centre, axis=1)], jnp.any(at_centre, 1)

    def loss_of(rot, found, target):
        if task == "front_back":
            per_crop = optax.sigmoid_binary_cross_entropy(rot[:, 0], target)
        else:
            per_crop = jnp.abs(rot[:, 0] - jnp.cos(target)) + jnp.abs(rot[:, 1] - jnp.sin(target))
        return jnp.sum(jnp.where(found, per_crop, 0.0)) / jnp.maximum(jnp.sum(found), 1)

    rng = np.random.default_rng(seed)
    points, mask, _ = crop_batch(train, np.arange(crops_per_step), task, rng, point_range)
    variables = jax.jit(model.init)(jax.random.key(seed), voxelize(points, mask))
    optimizer = optax.adam(learning_rate)

    @jax.jit
    def step(params, batch_stats, opt_state, points, mask, target):
        def loss_fn(params):
            predictions, updates = model.apply({"params": params, "batch_stats": batch_stats},
                                               voxelize(points, mask), train=True,
                                               mutable=["batch_stats"])
            return loss_of(*centre_outputs(predictions), target), updates["batch_stats"]
        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), batch_stats, opt_state, loss

    @jax.jit
    def outputs(params, batch_stats, points, mask):
        return centre_outputs(model.apply({"params": params, "batch_stats": batch_stats},
                                          voxelize(points, mask)))

    def validate(params, batch_stats) -> dict[str, float]:
        val_rng = np.random.default_rng(seed + 1)
        front, within = [], []
        for start in range(0, len(val) - crops_per_step + 1, crops_per_step):
            points, mask, target = crop_batch(val, np.arange(start, start + crops_per_step), task,
                                              val_rng, point_range, shift)
            rot, found = jax.device_get(outputs(params, batch_stats, points, mask))
            if task == "front_back":
                front += list(((rot[:, 0] > 0) == (target > 0.5))[found])
            else:
                error = heading_error(np.arctan2(rot[:, 1], rot[:, 0]), target)[found]
                front += list(error < np.pi / 2)
                within += list(error <= HEADING_TOLERANCE)
        return {"front right": float(np.mean(front)),
                "within 30 deg": float(np.mean(within)) if within else None}

    params, batch_stats = variables["params"], variables["batch_stats"]
    opt_state, losses, rows, start = optimizer.init(params), [], [], time.time()
    for i in range(1, steps + 1):
        points, mask, target = crop_batch(train, rng.integers(0, len(train), crops_per_step),
                                          task, rng, point_range, shift)
        params, batch_stats, opt_state, loss = step(params, batch_stats, opt_state, points, mask,
                                                    target)
        losses.append(float(loss))
        if i % every == 0 or i == steps:
            rows.append({"step": i, "loss": float(np.mean(losses[-every:])),
                         **validate(params, batch_stats), "seconds": time.time() - start})
            print(f"step {i}: {rows[-1]}", file=sys.stderr)
    return {"task": task, "crops_per_step": crops_per_step, "learning_rate": learning_rate,
            "shift": shift, "point_features": config.data.point_features,
            "train_crops": len(train), "val_crops": len(val), "rows": rows}


def format_table(result: dict) -> str:
    def number(value):
        return "n/a" if value is None else f"{value:.3f}"

    body = markdown_table(["step", "train loss", "front right", "within 30 deg"],
                          ([r["step"], number(r["loss"]), number(r["front right"]),
                            number(r["within 30 deg"])] for r in result["rows"]), align="rrrr")
    return (f"Crop task {result['task']} (point features {result['point_features']}, shift "
            f"{result['shift']} m, learning rate {result['learning_rate']}): "
            f"{result['crops_per_step']} crops a step from {result['train_crops']} training "
            f"humans, scored on {result['val_crops']} validation humans.\n\n{body}\n")


def main(argv=None) -> dict:
    args = cli.parse_flags(define_flags, argv, doc=__doc__,
                           config=run_config.CONFIGS / "synthetic_demo.py")
    if args.out:
        outputs.check_output_file(args.out, args.overwrite)
    result = run(args.config, args.task, args.steps, args.crops, args.learning_rate, args.every,
                 args.train_frames, args.seed, args.shift)
    if args.out:
        write_text_atomic(args.out, json.dumps(result, indent=1))
    print(format_table(result), end="")
    return result


if __name__ == "__main__":
    cli.run(main)
