"""Benchmark of what runs around the model: target assignment, the losses, decoding and the box
IoU ops (losses' and NMS's).

    python -m experiments.bench.objectives --config=experiments/configs/voxelkp_waymo.py
    python -m experiments.bench.objectives --config=experiments/configs/synthetic_demo.py

The input is a `Predictions` of the config's head-grid size, not the model's output: per sample
`config.model.capacities["neck"]` rows (paper 30k, demo 4.5k), half of them valid, on random
cells, with random head outputs whose heatmap puts `--objects` rows per sample above the score
threshold and the rest below; the ground truth is `--objects` humans per sample centred near those
rows' cells (so each has a positive). Shapes are static, so only NMS's work depends on the input: it
computes IoU rows for the boxes it keeps (about `--objects` per sample). Times are medians over
`--repeats` runs after compilation (`experiments.bench.reporting.timed`); the model's own forward is
in `experiments.bench.model`.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from experiments import cli, outputs, run_config
from experiments.bench.reporting import timed
from voxelkp_jax import build
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.boxes import distance_iou, iou3d, iou_bev_matrix
from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.model.decode import decode
from voxelkp_jax.model.grid import HeadGrid, head_stride
from voxelkp_jax.model.predictions import HEAD_WIDTHS, Predictions
from voxelkp_jax.train.losses import total_loss
from voxelkp_jax.train.targets import assign_targets, target_options


def head_grid_shape(config) -> tuple[int, int]:
    """(H, W) of the head grid of `config.model`'s network on the voxels of `config.data`."""
    x0, y0, _, x1, y1, _ = config.data.point_range
    vx, vy, _ = config.data.voxel_size
    stride = head_stride(config.model)
    return (round((y1 - y0) / vy) // stride, round((x1 - x0) / vx) // stride)


def random_predictions(config, batch: int, objects: int, seed: int) -> Predictions:
    """Predictions with `capacities["neck"]` rows per sample, half valid, on distinct random
    cells, `objects` of them per sample with a heatmap sigmoid of 0.9."""
    rng = np.random.default_rng(seed)
    height, width = head_grid_shape(config)
    rows = config.model.capacities["neck"]
    valid = min(rows // 2, height * width)
    coords = np.zeros((batch, rows, 3), np.int32)
    for sample in range(batch):
        cells = rng.choice(height * width, valid, replace=False)
        coords[sample, :valid] = np.stack([np.full(valid, sample), cells // width, cells % width],
                                          axis=-1)
    mask = np.zeros((batch, rows), bool)
    mask[:, :valid] = True
    heads = {name: rng.normal(size=(batch * rows, w)).astype(np.float32)
             for name, w in HEAD_WIDTHS.items()}
    heads["hm"] = rng.normal(-6.0, 1.0, (batch, rows, 1)).astype(np.float32)
    heads["hm"][:, :min(objects, valid)] = 2.2
    heads["hm"] = heads["hm"].reshape(batch * rows, 1)
    heads["dim"] = np.log([0.8, 0.8, 1.7]) + 0.1 * heads["dim"]
    mask = mask.reshape(-1)
    heads = {name: jnp.asarray(np.where(mask[:, None], h, 0)) for name, h in heads.items()}
    return Predictions(heads=heads, coords=jnp.asarray(coords.reshape(-1, 3)),
                       mask=jnp.asarray(mask), overflow={}, spatial_shape=(height, width),
                       batch_size=batch)


def random_boxes(rng: np.random.Generator, shape: tuple[int, ...]) -> jax.Array:
    """Human-sized boxes near the origin, [*shape, 7]."""
    return jnp.asarray(np.concatenate([rng.uniform(-1, 1, (*shape, 3)),
                                       rng.uniform(0.4, 1.8, (*shape, 3)),
                                       rng.uniform(-np.pi, np.pi, (*shape, 1))], axis=-1),
                       jnp.float32)


def bench_decode(config, predictions: Predictions, repeats: int) -> dict:
    grid = build.head_grid(config)
    decode_config = config.decode
    timing = timed(lambda p: decode(p, grid, decode_config), predictions, repeats=repeats)
    return {"decode_compile_s": timing.compile_s, "decode_compile_cpu_s": timing.compile_cpu_s,
            "decode_s": timing.run_s, "decoded_humans": int(timing.result.mask.sum()),
            "rows": int(predictions.mask.shape[0]), "valid_rows": int(predictions.mask.sum())}


def bench_box_ops(config, batch: int, objects: int, repeats: int, seed: int) -> dict:
    """The losses' IoU and DIoU (value and gradient) on one pair per object, and the BEV IoU
    matrix of NMS's candidates."""
    rng = np.random.default_rng(seed)
    a, b = random_boxes(rng, (batch * objects,)), random_boxes(rng, (batch * objects,))

    def loss_box_terms(a, b):
        return jnp.sum(1 - distance_iou(a, b)) + jnp.sum(jax.lax.stop_gradient(iou3d(a, b)))

    timing = timed(jax.value_and_grad(loss_box_terms), a, b, repeats=repeats)
    result = {"box_loss_pairs": int(a.shape[0]), "box_loss_compile_s": timing.compile_s,
              "box_loss_s": timing.run_s}
    candidates = min(config.decode.nms_pre, config.decode.top_k)
    boxes = random_boxes(rng, (candidates,))
    timing = timed(iou_bev_matrix, boxes, boxes, repeats=repeats)
    result.update(nms_candidates=candidates, iou_matrix_compile_s=timing.compile_s,
                  iou_matrix_s=timing.run_s)
    return result


def humans_at_rows(predictions: Predictions, grid: HeadGrid, objects: int, seed: int):
    """(boxes [B, M, 7], box_mask, keypoints [B, M, 14, 3], visibility) of M = `objects` humans
    per sample, centred within half a cell of each sample's first rows (the ones above the
    decode threshold)."""
    rng = np.random.default_rng(seed)
    b = predictions.batch_size
    coords = np.asarray(predictions.coords).reshape(b, -1, 3)[:, :objects]
    cells = np.stack([coords[..., 2], coords[..., 1]], axis=-1)
    cells = cells + rng.uniform(-0.5, 0.5, cells.shape)
    centres = np.asarray(grid.origin) + cells * np.asarray(grid.cell_size)
    boxes = np.concatenate([centres, np.full((b, objects, 1), 0.9),
                            np.tile([0.8, 0.6, 1.7], (b, objects, 1)),
                            rng.uniform(-np.pi, np.pi, (b, objects, 1))], axis=-1)
    keypoints = boxes[:, :, None, :3] + rng.uniform(-0.4, 0.4, (b, objects, NUM_KEYPOINTS, 3))
    visibility = rng.integers(0, 3, (b, objects, NUM_KEYPOINTS)).astype(np.int8)
    return (jnp.asarray(boxes, jnp.float32), jnp.ones((b, objects), bool),
            jnp.asarray(keypoints, jnp.float32), jnp.asarray(visibility))


def bench_objectives(config, predictions: Predictions, objects: int, repeats: int,
                     seed: int) -> dict:
    """Target assignment, the total loss, and the loss's value and gradient in the head outputs."""
    grid = build.head_grid(config)
    humans = humans_at_rows(predictions, grid, objects, seed)
    options = target_options(config.loss)
    timing = timed(lambda h, p: assign_targets(*h, p, grid, **options), humans, predictions,
                   repeats=repeats)
    targets = timing.result
    result = {"targets_compile_s": timing.compile_s, "targets_s": timing.run_s,
              "objects": objects,
              "objects_without_positive": int(targets.objects_without_positive.sum())}

    def loss(heads, predictions, targets):
        return total_loss(dataclasses.replace(predictions, heads=heads), targets, grid,
                          config.loss)[0]

    timing = timed(loss, predictions.heads, predictions, targets, repeats=repeats)
    result.update(loss_compile_s=timing.compile_s, loss_s=timing.run_s)
    timing = timed(jax.value_and_grad(loss), predictions.heads, predictions, targets,
                   repeats=repeats)
    result.update(loss_grad_compile_s=timing.compile_s, loss_grad_s=timing.run_s)
    return result


def format_table(result: dict) -> str:
    n = result["nms_candidates"]
    rows = [(f"decode (top-K, NMS over {n} candidates per sample)",
             f"{result['decode_compile_s']:.1f} s", f"{result['decode_s'] * 1e3:.1f} ms"),
            (f"BEV IoU matrix {n} x {n}", f"{result['iou_matrix_compile_s']:.1f} s",
             f"{result['iou_matrix_s'] * 1e3:.1f} ms"),
            (f"DIoU + IoU value and gradient, {result['box_loss_pairs']} pairs",
             f"{result['box_loss_compile_s']:.1f} s", f"{result['box_loss_s'] * 1e3:.2f} ms"),
            (f"target assignment, {result['objects']} humans per sample "
             f"({result['objects_without_positive']} without a positive)",
             f"{result['targets_compile_s']:.1f} s", f"{result['targets_s'] * 1e3:.1f} ms"),
            ("total loss", f"{result['loss_compile_s']:.1f} s", f"{result['loss_s'] * 1e3:.1f} ms"),
            ("total loss value and gradient", f"{result['loss_grad_compile_s']:.1f} s",
             f"{result['loss_grad_s'] * 1e3:.1f} ms")]
    return (f"device {result['device']}, batch {result['batch']}, {result['rows']:,} head rows "
            f"({result['valid_rows']:,} valid), {result['decoded_humans']} humans decoded\n\n"
            + markdown_table(["measurement", "compile", "run"], rows, "lrr"))


def define_flags(flag_values) -> None:
    outputs.define_json_flags(flag_values)
    flags.DEFINE_integer("batch", 2, "samples per batch", lower_bound=1, flag_values=flag_values)
    flags.DEFINE_integer("objects", 32, "humans per sample: box-loss pairs and rows above the "
                         "decode threshold", lower_bound=1, flag_values=flag_values)
    flags.DEFINE_integer("repeats", 3, "timed runs per measurement", lower_bound=1,
                         flag_values=flag_values)
    flags.DEFINE_integer("seed", 0, "random input seed", lower_bound=0, flag_values=flag_values)


def main(argv=None):
    args = cli.parse_flags(define_flags, argv, doc=__doc__,
                           config=run_config.CONFIGS / "voxelkp_waymo.py")
    outputs.check_json_flag(args)
    config = args.config
    predictions = random_predictions(config, args.batch, args.objects, args.seed)
    result = {"device": str(jax.devices()[0].device_kind), "batch": args.batch,
              **bench_decode(config, predictions, args.repeats),
              **bench_box_ops(config, args.batch, args.objects, args.repeats, args.seed),
              **bench_objectives(config, predictions, args.objects, args.repeats,
                                 args.seed)}
    print(format_table(result))
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=2))


if __name__ == "__main__":
    cli.run(main)
