"""A trained model as one jitted function of a point cloud: points -> voxels -> network -> decode
-> humans, at the fixed capacities of the run's config (docs/design.md, Voxelization, Network and
Decoding).

    config, variables = voxelkp_jax.train.restore(workdir)
    predictor = voxelkp_jax.build.predictor(config)   # Predictor(batch_config, model, decode)
    cloud = predictor.prepare(points)             # host: drops NaN rows, crops, pads
    output = predictor(variables, cloud.points, cloud.mask)
    prediction = predictor.to_prediction(output, frame_id)

`experiments.eval`, `experiments.predict` and `experiments.export` all run this one function;
`export` serialises it with the variables inside (`jax.export`), so the file alone runs it.
Validation (`evaluation.validation`) shares its network-and-decode half, `detect`, on the voxels
the input pipeline makes with the same `voxelize_points`.

The function's output is a flat dict of arrays (no project types, so a deserialised export needs
no project code): one frame's detections under `DETECTION_KEYS` ([max_humans, ...], rows where
"mask" is False are zero), the voxelizer's counts as "voxelize/<VoxelizeStats field>" and the
network's capacity overflow as "overflow/<capacity name>" (int32 scalars).
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from voxelkp_jax.data.batch import BatchConfig, select_points, voxelize_points
from voxelkp_jax.evaluation.scoring import detections_to_prediction
from voxelkp_jax.metrics import FramePrediction
from voxelkp_jax.model.decode import Detections, decode
from voxelkp_jax.model.grid import HeadGrid, head_grid
from voxelkp_jax.model.voxelkp import build_model
from voxelkp_jax.sparse import SparseVoxels, VoxelizeStats
from voxelkp_jax.sparse.voxelize import POINT_CHANNELS

DETECTION_KEYS = tuple(f.name for f in dataclasses.fields(Detections))
VOXELIZE_KEYS = tuple(f"voxelize/{f.name}" for f in dataclasses.fields(VoxelizeStats))


def detect(model, grid: HeadGrid, decode_config: ml_collections.ConfigDict, variables,
           voxels: SparseVoxels) -> tuple[Detections, dict[str, jax.Array]]:
    """The network in eval mode and the decoder: (Detections [B, max_humans, ...], {capacity
    name: int32 overflow}); jit-able."""
    predictions = model.apply(variables, voxels)
    return decode(predictions, grid, decode_config), predictions.overflow


@dataclasses.dataclass(frozen=True)
class PreparedCloud:
    """A point cloud padded to the predictor's point capacity, with what was left out.

    Attributes:
      points: [point_capacity, 5] float32; mask: [point_capacity] bool.
      points_given: rows of the cloud as given.
      points_nonfinite: rows with a NaN or infinite value, dropped.
      points_out_of_range: finite points outside the point range, dropped.
      points_over_capacity: in-range points left out (a seeded subset is kept) over the capacity.
    """

    points: np.ndarray
    mask: np.ndarray
    points_given: int
    points_nonfinite: int
    points_out_of_range: int
    points_over_capacity: int


class Predictor:
    """Points of one frame -> its humans, compiled once for the config's capacities.

    Args:
      batch_config: voxelization and `point_capacity` (`voxelkp_jax.build.batch_config`).
      model_config: the `model` config section; decode_config: the `decode` section.
      seed: draws which points stay when more than `point_capacity` lie in range.
    Attributes:
      traces: how many times `apply` was traced by `__call__` (1 after any number of calls).
    """

    def __init__(self, batch_config: BatchConfig, model_config: ml_collections.ConfigDict,
                 decode_config: ml_collections.ConfigDict, seed: int = 0):
        self.batch_config, self.decode_config, self.seed = batch_config, decode_config, seed
        self.model = build_model(model_config, batch_size=1)
        self.grid = head_grid(batch_config.point_range, batch_config.voxel_size, model_config)
        self.point_capacity = batch_config.point_capacity
        self.traces = 0
        self._jitted = jax.jit(self._traced_apply)

    def apply(self, variables, points: jax.Array, mask: jax.Array) -> dict[str, jax.Array]:
        """The output dict (module docstring) of points [point_capacity, 5] float32 (x, y, z,
        intensity, elongation; vehicle frame, metres) and mask [point_capacity] bool; jit-able.
        Masked points with a NaN or infinite value are dropped and counted."""
        chex.assert_shape(points, (self.point_capacity, POINT_CHANNELS))
        chex.assert_shape(mask, (self.point_capacity,))
        voxels, stats = voxelize_points(points[None], mask[None], self.batch_config)
        detections, overflow = detect(self.model, self.grid, self.decode_config, variables,
                                      voxels)
        output = {key: getattr(detections, key)[0] for key in DETECTION_KEYS}
        output.update({key: getattr(stats, key.split("/")[1])[0] for key in VOXELIZE_KEYS})
        output.update({f"overflow/{name}": count for name, count in overflow.items()})
        return output

    def _traced_apply(self, variables, points, mask):
        self.traces += 1  # runs only while tracing
        return self.apply(variables, points, mask)

    def __call__(self, variables, points, mask) -> dict[str, np.ndarray]:
        """`apply` compiled, with the output fetched to the host."""
        return jax.device_get(self._jitted(variables, points, mask))

    def prepare(self, points: np.ndarray) -> PreparedCloud:
        """Pads a cloud [n, 5] (host side) to the point capacity: rows with NaN or infinite
        values and points outside the range are dropped, and over the capacity a seeded subset
        stays (`data.batch.select_points`, as in training); each is counted."""
        points = np.asarray(points, np.float32)
        chex.assert_rank(points, 2)
        if points.shape[1] != POINT_CHANNELS:
            raise ValueError(f"a cloud must be [n, {POINT_CHANNELS}] (x, y, z, intensity, "
                             f"elongation), got {list(points.shape)}")
        finite = np.all(np.isfinite(points), axis=1)
        good = points[finite]
        kept, out_of_range, over = select_points(good, np.random.default_rng(self.seed),
                                                 self.batch_config)
        padded = np.zeros((self.point_capacity, POINT_CHANNELS), np.float32)
        padded[:len(kept)] = good[kept]
        return PreparedCloud(points=padded, mask=np.arange(self.point_capacity) < len(kept),
                             points_given=len(points), points_nonfinite=int(np.sum(~finite)),
                             points_out_of_range=int(out_of_range),
                             points_over_capacity=int(over))

    @staticmethod
    def to_prediction(output: dict[str, np.ndarray], frame_id: str) -> FramePrediction:
        """The detections of an output dict as the metrics' prediction (prediction-file format)."""
        detections = Detections(**{key: np.asarray(output[key])[None] for key in DETECTION_KEYS})
        return detections_to_prediction(detections, 0, frame_id)

    def export(self, variables, platforms: tuple[str, ...] | None = None
               ) -> jax.export.Exported:
        """`apply` with `variables` inside, exported by `jax.export` for `platforms` (default:
        this backend). `data = exported.serialize()` is all a deployment needs:
        `jax.export.deserialize(data).call(points, mask)` gives the output dict."""
        return jax.export.export(jax.jit(functools.partial(self.apply, variables)),
                                 platforms=platforms)(
            jax.ShapeDtypeStruct((self.point_capacity, POINT_CHANNELS), jnp.float32),
            jax.ShapeDtypeStruct((self.point_capacity,), jnp.bool_))


def dropped_counts(cloud: PreparedCloud, output: dict[str, np.ndarray]) -> dict[str, int]:
    """What did not reach the network, and what the network lost, for one frame: the host drops
    of `prepare`, the voxelizer's (points over `max_points_per_voxel`, points and voxels over
    `max_voxels`) and the network's capacity overflow ("overflow/<name>"). "points_given" is
    "points_kept" plus every "points_..." drop."""
    counts = {"points_given": cloud.points_given, "points_nonfinite": cloud.points_nonfinite,
              "points_out_of_range": cloud.points_out_of_range,
              "points_over_capacity": cloud.points_over_capacity,
              "points_kept": int(output["voxelize/points_kept"]),
              "points_over_voxel_limit": int(output["voxelize/points_over_voxel_limit"]),
              "points_in_dropped_voxels": int(output["voxelize/points_in_dropped_voxels"]),
              "voxels_kept": int(output["voxelize/voxels_kept"]),
              "voxels_dropped": int(output["voxelize/voxels_dropped"])}
    counts.update({key: int(value) for key, value in output.items()
                   if key.startswith("overflow/")})
    return counts


def capacity_warnings(counts: dict[str, int], frames: int = 1) -> list[str]:
    """One line for each capacity that lost something in `dropped_counts` (summed over `frames`):
    voxels over `data.max_voxels`, rows over a `model.capacities` entry. Points out of range or
    over the point capacity are normal for a full scan and are only counted."""
    lines = []
    where = "a frame" if frames == 1 else f"{frames} frames"
    if counts.get("voxels_dropped"):
        lines.append(f"{counts['voxels_dropped']} voxels over data.max_voxels were dropped in "
                     f"{where}; raise data.max_voxels")
    for key, count in sorted(counts.items()):
        if key.startswith("overflow/") and count:
            name = key.split("/")[1]
            lines.append(f"{count} rows over model.capacities.{name} were dropped in {where}; "
                         "raise it")
    return lines
