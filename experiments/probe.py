"""Where a trained network loses the heading: probes of its features at every stage.

    python -m experiments.probe --workdir=DIR [--train-frames 200] [--val-frames 50] \
        [--steps 1500] [--out DIR/probe.json]

For each ground-truth human of `--train-frames` training frames and `--val-frames` validation
frames (as validation sees them: no augmentation), the features of every tensor of the network
(the input voxels, each stage's output conv1..conv6, the fused BEV and the neck's output, which the
heads read) are
averaged over the rows whose voxel centre lies in the human's box (grown by half a cell; the row
nearest the box centre where none does). Beside them, the human's own points as three-view
histograms (12.5 cm bins, centred on the points' centroid, in the vehicle frame: what a small
network can be shown to learn the front from). On each, a small MLP (one hidden layer of 64) is
fitted to the heading's (cos, sin) with the heads' L1 on the training humans and scored on the
validation humans: the share of headings whose front is right (within 90 degrees of the truth) and
within 30 degrees of the truth. A second MLP regresses (cos, sin) of twice the heading, the body's
axis without its front (which the first cannot express where the front is unknown): the share of
axes within 30 degrees. A share that falls from one tensor to the next is where the cue is lost.

Prints the table and writes it as JSON (default `DIR/probe.json`, written atomically).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import flags
from tqdm import tqdm

from experiments import cli, outputs, run_config
from voxelkp_jax import inputs, trained
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.boxes import world_to_box
from voxelkp_jax.data.batch import voxelize_points
from voxelkp_jax.data.frame import HUMAN, FrameRecord
from voxelkp_jax.data.transforms import filters
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.metrics.accumulator import HEADING_TOLERANCE, heading_error

# Voxel strides of the probed tensors relative to the input voxels (docs/design.md, Network).
STRIDES = {"input": 1, "conv1": 1, "conv2": 2, "conv3": 4, "conv4": 8, "conv5": 16, "conv6": 32,
           "bev": 8, "neck": 8}
HISTOGRAM_BIN = 0.125          # metres
HISTOGRAM_HALF_WIDTH = 0.75    # metres around the centroid, in x and y
HISTOGRAM_HEIGHT = 2.0         # metres above the lowest point
HIDDEN = 64


def define_flags(flag_values) -> None:
    flags.DEFINE_string("workdir", None, "the training run's folder", required=True,
                        flag_values=flag_values)
    cli.define(flag_values, "step", cli.non_negative_int, None,
               "checkpoint to probe (default: the latest)")
    cli.define(flag_values, "train-frames", cli.positive_int, 200,
               "training frames whose humans fit the probes")
    cli.define(flag_values, "val-frames", cli.positive_int, 50,
               "validation frames whose humans score them")
    cli.define(flag_values, "steps", cli.positive_int, 1500, "full-batch Adam steps of each probe")
    cli.define(flag_values, "out", cli.output_file, None,
               "JSON file to write (default: DIR/probe.json)")
    outputs.define_overwrite_flag(flag_values, "the JSON file")


def point_histogram(points: np.ndarray) -> np.ndarray:
    """Three views (x-z, y-z, x-y) of one human's points [n, 3] around their centroid, each bin the
    share of the points in it: [len] float32."""
    centred = points - [*np.mean(points[:, :2], axis=0), np.min(points[:, 2])]
    edges = np.arange(-HISTOGRAM_HALF_WIDTH, HISTOGRAM_HALF_WIDTH + 1e-6, HISTOGRAM_BIN)
    heights = np.arange(0.0, HISTOGRAM_HEIGHT + 1e-6, HISTOGRAM_BIN)
    views = [np.histogram2d(centred[:, 0], centred[:, 2], (edges, heights))[0],
             np.histogram2d(centred[:, 1], centred[:, 2], (edges, heights))[0],
             np.histogram2d(centred[:, 0], centred[:, 1], (edges, edges))[0]]
    return (np.concatenate([v.ravel() for v in views]) / max(len(points), 1)).astype(np.float32)


def row_centres(coords: np.ndarray, stride: int, point_range, voxel_size) -> np.ndarray:
    """Metric (x, y, z) [n, 3] of rows (b, z, y, x) [n, 4], or (x, y, nan) of BEV rows (b, y, x)."""
    origin, size = np.asarray(point_range[:3]), np.asarray(voxel_size)
    xyz = np.full((len(coords), 3), np.nan)
    spatial = coords[:, :0:-1]                                   # (x, y[, z])
    xyz[:, :spatial.shape[1]] = origin[:spatial.shape[1]] + (spatial * stride + 0.5) * size[
        :spatial.shape[1]]
    return xyz


def pooled_features(features: np.ndarray, centres: np.ndarray, box: np.ndarray,
                    cell: np.ndarray) -> np.ndarray:
    """Mean of one frame's rows [n, C] whose centres [n, 3] lie in `box` grown by half a `cell`
    (metres, x y z) in each direction; the row nearest the box centre when none does."""
    local = world_to_box(np.nan_to_num(centres, nan=box[2]), box)
    inside = np.all(np.abs(local) <= box[3:6] / 2 + cell / 2, axis=1)
    if not inside.any():
        inside = np.arange(len(centres)) == np.argmin(
            np.sum((centres[:, :2] - box[:2]) ** 2, axis=1))
    return features[inside].mean(axis=0)


class FeatureTable:
    """Per human, the pooled features of every probed tensor, its histogram and its heading."""

    def __init__(self):
        self.features: dict[str, list[np.ndarray]] = {}
        self.headings: list[float] = []

    def add(self, name: str, value: np.ndarray) -> None:
        self.features.setdefault(name, []).append(value)

    def arrays(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        return ({name: np.stack(values) for name, values in self.features.items()},
                np.asarray(self.headings, np.float32))


def intermediates_fn(run: trained.TrainedRun):
    """Jitted points [P, 5], mask [P] -> {tensor name: (features, coords, mask)} of one frame."""
    model, batch_config = run.predictor.model, run.predictor.batch_config

    @jax.jit
    def tensors(variables, points, mask):
        voxels, _ = voxelize_points(points[None], mask[None], batch_config)
        _, state = model.apply(variables, voxels, mutable=("intermediates",))
        found = {"input": voxels}
        for name, values in state["intermediates"].items():
            found[name] = values["output"][0]
        return {name: (x.features, x.coords, x.mask) for name, x in found.items()
                if name in STRIDES}

    return tensors


def collect(run: trained.TrainedRun, frames: list[FrameRecord], desc: str) -> FeatureTable:
    """The FeatureTable of every labelled human (with points) of `frames`."""
    tensors = intermediates_fn(run)
    config = run.predictor.batch_config
    table = FeatureTable()
    for frame in tqdm(frames, unit="frame", desc=desc, file=sys.stderr):
        frame = filters.remove_points_in_unlabelled_boxes(frame)
        cloud = run.predictor.prepare(frame.points)
        found = jax.device_get(tensors(run.variables, cloud.points, cloud.mask))
        points = cloud.points[cloud.mask, :3]
        for box in frame.boxes[frame.box_class == HUMAN]:
            local = world_to_box(points, box)
            own = np.all(np.abs(local) <= box[3:6] / 2 + 0.05, axis=1)
            if own.sum() < 3:
                continue
            table.add("points histogram", point_histogram(points[own]))
            for name, (features, coords, mask) in found.items():
                stride = STRIDES[name]
                cell = np.asarray(config.voxel_size) * stride
                centres = row_centres(coords[mask], stride, config.point_range, config.voxel_size)
                table.add(name, pooled_features(features[mask], centres, box, cell))
            table.headings.append(float(box[6]))
    return table


def fit_heading_probe(train_x: np.ndarray, train_heading: np.ndarray, steps: int,
                      seed: int = 0, turns: int = 1):
    """A one-hidden-layer MLP from standardised features to (cos, sin) of `turns` times the
    heading, L1, full-batch Adam; returns features [n, C] -> predicted heading [n] radians (with
    `turns=2`, the body's axis: the heading modulo pi, whatever its front)."""
    mean, std = train_x.mean(axis=0), train_x.std(axis=0) + 1e-6
    x = jnp.asarray((train_x - mean) / std)
    angle = turns * jnp.asarray(train_heading)
    y = jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
    k1, k2 = jax.random.split(jax.random.key(seed))
    params = {"w1": jax.random.normal(k1, (x.shape[1], HIDDEN)) / np.sqrt(x.shape[1]),
              "b1": jnp.zeros(HIDDEN), "w2": jax.random.normal(k2, (HIDDEN, 2)) / np.sqrt(HIDDEN),
              "b2": jnp.zeros(2)}

    def forward(params, x):
        return jax.nn.relu(x @ params["w1"] + params["b1"]) @ params["w2"] + params["b2"]

    optimizer = optax.adamw(1e-3, weight_decay=1e-3)

    @jax.jit
    def train(params):
        def step(carry, _):
            params, state = carry
            grads = jax.grad(lambda p: jnp.mean(jnp.abs(forward(p, x) - y)))(params)
            updates, state = optimizer.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), None
        return jax.lax.scan(step, (params, optimizer.init(params)), length=steps)[0][0]

    params = train(params)

    def predict(features):
        out = np.asarray(forward(params, jnp.asarray((features - mean) / std)))
        return np.arctan2(out[:, 1], out[:, 0]) / turns

    return predict


def heading_shares(predicted: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Shares of headings [n] whose front is right and that lie within 30 degrees of the truth."""
    error = heading_error(predicted, true)
    return {"front right": float(np.mean(error < np.pi / 2)),
            "within 30 deg": float(np.mean(error <= HEADING_TOLERANCE))}


def axis_share(predicted_axis: np.ndarray, true: np.ndarray) -> float:
    """Share of axes [n] (headings modulo pi) within 30 degrees of the true heading's axis."""
    error = heading_error(2 * predicted_axis, 2 * true) / 2
    return float(np.mean(error <= HEADING_TOLERANCE))


def probe(run: trained.TrainedRun, train: list[FrameRecord], val: list[FrameRecord],
          steps: int) -> dict:
    """{"step", "train_humans", "val_humans", "rows": [{"tensor", "channels", shares...}]}."""
    (train_x, train_heading), (val_x, val_heading) = (
        collect(run, frames, desc).arrays() for frames, desc in ((train, "train"), (val, "val")))
    if len(train_heading) < 4 or len(val_heading) < 1:
        raise ValueError(f"only {len(train_heading)} training and {len(val_heading)} validation "
                         "humans with points; probe more frames (--train-frames, --val-frames)")
    rows = []
    for name in ("points histogram", *[n for n in STRIDES if n in train_x]):
        heading = fit_heading_probe(train_x[name], train_heading, steps)
        axis = fit_heading_probe(train_x[name], train_heading, steps, turns=2)
        rows.append({"tensor": name, "channels": int(train_x[name].shape[1]),
                     **heading_shares(heading(val_x[name]), val_heading),
                     "axis within 30 deg": axis_share(axis(val_x[name]), val_heading)})
    return {"step": run.step, "train_humans": len(train_heading),
            "val_humans": len(val_heading), "rows": rows}


def format_table(result: dict) -> str:
    headings = ["tensor", "channels", "front right", "within 30 deg", "axis within 30 deg"]
    body = markdown_table(headings, ([r["tensor"], r["channels"],
                                      *(f"{r[h]:.3f}" for h in headings[2:])]
                                     for r in result["rows"]), align="lrrrr")
    return (f"Heading probes of step {result['step']}: fitted on {result['train_humans']} "
            f"training humans, scored on {result['val_humans']} validation humans.\n\n{body}\n")


def main(argv=None) -> dict:
    overrides, argv = run_config.split_argv(argv)
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    out = Path(args.out) if args.out else Path(args.workdir) / "probe.json"
    outputs.check_output_file(out, args.overwrite)
    run = trained.load(args.workdir, args.step,
                      run_config.trained_config(args.workdir, overrides))
    splits = inputs.open_splits(run.config.input, make_missing=False)
    frames = {name: [splits[name][i] for i in range(min(count, len(splits[name])))]
              for name, count in (("train", args.train_frames), ("val", args.val_frames))}
    result = probe(run, frames["train"], frames["val"], args.steps)
    write_text_atomic(out, json.dumps(result, indent=1))
    print(format_table(result), end="")
    return result


if __name__ == "__main__":
    cli.run(main)
