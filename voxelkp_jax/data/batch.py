"""Frames -> a fixed-shape training `Batch`, voxelized on the host CPU.

Every array has the frame as its leading axis and a static size after it (point, voxel and object
capacities come from `BatchConfig`), so the training step compiles once, and splitting B frames
across D devices is a reshape of the leading axis (`Batch.split_for_devices`) or a sharding of it.
Voxelization runs under jit on the CPU device, so the input pipeline never occupies the accelerator.
Points outside `point_range` are cropped before the `point_capacity` subset is drawn, so they
never take the slots of points the voxelizer would keep. Nothing is dropped silently: points out of
range, points over the point capacity, the voxelizer's drops and objects over `max_objects` are all
counted per frame in the batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax import sparse
from voxelkp_jax.data.frame import FrameRecord
from voxelkp_jax.data.waymo_grid import WAYMO_POINT_RANGE, WAYMO_VOXEL_SIZE
from voxelkp_jax.keypoints import NUM_KEYPOINTS


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """Voxelization (docs/design.md, Voxelization) and padding sizes of a batch."""

    point_range: tuple[float, ...] = WAYMO_POINT_RANGE
    voxel_size: tuple[float, ...] = WAYMO_VOXEL_SIZE
    max_points_per_voxel: int = 5
    max_voxels: int = 150_000
    point_capacity: int = 200_000
    max_objects: int = 32
    voxelize_seed: int = 0
    point_features: str = "absolute"      # sparse.POINT_FEATURES

    def __post_init__(self):
        for name in ("max_points_per_voxel", "max_voxels", "point_capacity", "max_objects"):
            if getattr(self, name) < 1:
                raise ValueError(f"BatchConfig.{name} must be at least 1, "
                                 f"got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class Batch:
    """B frames padded to fixed capacities (a pytree; `spatial_shape` is static).

    Attributes:
      voxel_features: [B, cap, 5] float32, MeanVFE features; zero on padding rows.
      voxel_coords: [B, cap, 3] int32, (z, y, x) without the batch index.
      voxel_mask: [B, cap] bool.
      boxes: [B, M, 7] float32, the frame's first M boxes; zero on padding rows.
      box_mask: [B, M] bool.
      keypoints: [B, M, 14, 3] float32.
      visibility: [B, M, 14] int8, 0 on padding rows.
      voxelize_stats: `sparse.VoxelizeStats` of [B] int32 counts.
      points_out_of_range: [B] int32, points outside `point_range`, cropped before sampling.
      points_over_capacity: [B] int32, in-range points left out by the `point_capacity` subset.
      objects_over_capacity: [B] int32, boxes left out (over `max_objects`).
      frame_index: [B] int32, each frame's position in its source.
      spatial_shape: static (z, y, x) of the voxel grid.
    """

    voxel_features: jax.Array
    voxel_coords: jax.Array
    voxel_mask: jax.Array
    boxes: jax.Array
    box_mask: jax.Array
    keypoints: jax.Array
    visibility: jax.Array
    voxelize_stats: sparse.VoxelizeStats
    points_out_of_range: jax.Array
    points_over_capacity: jax.Array
    objects_over_capacity: jax.Array
    frame_index: jax.Array
    spatial_shape: tuple[int, int, int]

    @property
    def batch_size(self) -> int:
        return self.voxel_mask.shape[0]

    def sparse_voxels(self) -> sparse.SparseVoxels:
        """The frames' voxels as one `SparseVoxels`: batch index = position, frame b in rows
        [b * cap, (b + 1) * cap). Works inside jit (and on a device's slice of a batch)."""
        b, cap = self.voxel_mask.shape
        batch_index = jnp.broadcast_to(jnp.arange(b, dtype=jnp.int32)[:, None, None], (b, cap, 1))
        coords = jnp.concatenate([batch_index, jnp.asarray(self.voxel_coords, jnp.int32)], axis=-1)
        return sparse.SparseVoxels(
            features=jnp.reshape(self.voxel_features, (b * cap, -1)),
            coords=coords.reshape(b * cap, 4), mask=jnp.reshape(self.voxel_mask, (b * cap,)),
            spatial_shape=self.spatial_shape, batch_size=b)

    def split_for_devices(self, num_devices: int) -> Batch:
        """Reshapes the leading axis B to [num_devices, B / num_devices] (pmap-style layouts)."""
        if self.batch_size % num_devices:
            raise ValueError(f"a batch of {self.batch_size} frames does not split over "
                             f"{num_devices} devices; make the global batch size a multiple of "
                             "the device count")
        return jax.tree.map(lambda x: np.reshape(x, (num_devices, -1, *np.shape(x)[1:])), self)


jax.tree_util.register_dataclass(
    Batch, data_fields=[f.name for f in dataclasses.fields(Batch) if f.name != "spatial_shape"],
    meta_fields=["spatial_shape"])


class Batcher:
    """Builds `Batch`es with a fixed config; the voxelizer compiles once per batch size.

    Attributes:
      traces: how many times the voxelizer was traced (1 per distinct batch size).
    """

    def __init__(self, config: BatchConfig = BatchConfig()):
        self.config = config
        self.spatial_shape = sparse.sparse_shape(config.point_range, config.voxel_size)
        self.traces = 0
        try:
            self._device = jax.local_devices(backend="cpu")[0]  # this process's, multi-host too
        except RuntimeError as e:
            raise RuntimeError("the input pipeline voxelizes on the CPU backend, which is not "
                               "enabled; add 'cpu' to JAX_PLATFORMS (e.g. JAX_PLATFORMS=cuda,cpu)"
                               ) from e
        self._voxelize = jax.jit(self._voxelize_batch)

    def _voxelize_batch(self, points, point_mask):
        self.traces += 1  # runs only while tracing
        c = self.config
        voxels, stats = voxelize_points(points, point_mask, c)
        b = points.shape[0]
        return (voxels.features.reshape(b, c.max_voxels, -1),
                voxels.coords[:, 1:].reshape(b, c.max_voxels, 3),
                voxels.mask.reshape(b, c.max_voxels), stats)

    def __call__(self, frames: Sequence[FrameRecord], rng: np.random.Generator,
                 frame_index: Sequence[int] | None = None) -> Batch:
        """Pads and voxelizes `frames`.

        Args:
          frames: B >= 1 frame records.
          rng: picks which points survive when a frame holds more than `point_capacity` points in
            range.
          frame_index: [B] positions of the frames in their source (default 0..B-1).
        """
        if not frames:
            raise ValueError("a batch needs at least one frame")
        c = self.config
        b = len(frames)
        frame_index = np.arange(b) if frame_index is None else np.asarray(frame_index)
        chex.assert_shape(frame_index, (b,))
        points = np.zeros((b, c.point_capacity, 5), np.float32)
        point_mask = np.zeros((b, c.point_capacity), bool)
        points_out = np.zeros(b, np.int32)
        points_over = np.zeros(b, np.int32)
        for i, frame in enumerate(frames):
            kept, points_out[i], points_over[i] = select_points(frame.points, rng, c)
            points[i, :len(kept)] = frame.points[kept]
            point_mask[i, :len(kept)] = True
        cpu_points, cpu_mask = jax.device_put((points, point_mask), self._device)
        voxelized = self._voxelize(cpu_points, cpu_mask)
        features, coords, mask, stats = jax.tree.map(np.asarray, voxelized)
        labels = _pad_objects(frames, c.max_objects)
        return Batch(voxel_features=features, voxel_coords=coords, voxel_mask=mask,
                     voxelize_stats=stats, points_out_of_range=points_out,
                     points_over_capacity=points_over,
                     frame_index=frame_index.astype(np.int32), spatial_shape=self.spatial_shape,
                     **labels)


def voxelize_points(points, point_mask, config: BatchConfig
                    ) -> tuple[sparse.SparseVoxels, sparse.VoxelizeStats]:
    """B frames of padded points -> their voxels, frame b in rows [b * max_voxels, (b + 1) *
    max_voxels), by `config`'s voxelization; jit-able. The one voxelization of the project: the
    `Batcher` runs it on the host CPU, `voxelkp_jax.evaluation.predictor` inside its jitted
    function.

    Args:
      points: [B, N, 5] float32 (x, y, z, intensity, elongation); point_mask: [B, N] bool.
    Returns:
      (`sparse.SparseVoxels` [B * max_voxels, 5] with batch_size B, `sparse.VoxelizeStats` of [B]
       counts).
    """
    return sparse.voxelize_batch(points, point_mask, point_range=config.point_range,
                                 voxel_size=config.voxel_size,
                                 max_points_per_voxel=config.max_points_per_voxel,
                                 capacity=config.max_voxels, seed=config.voxelize_seed,
                                 point_features=config.point_features)


def select_points(points: np.ndarray, rng: np.random.Generator, config: BatchConfig
                  ) -> tuple[np.ndarray, int, int]:
    """Which of a frame's points enter its `point_capacity` rows (host side, NumPy).

    Args:
      points: [n, >= 3] float, finite; the first three columns are x, y, z.
      rng: draws the subset when more than `point_capacity` points lie in range.
    Returns:
      ([k] sorted indices of kept points, k <= point_capacity; points outside `point_range`;
       in-range points left out over the capacity).
    """
    _, inside = sparse.voxel_index(points[:, :3], config.point_range, config.voxel_size)
    in_range = np.flatnonzero(inside)
    kept = in_range[_subset_within(rng, len(in_range), config.point_capacity)]
    return kept, len(points) - len(in_range), len(in_range) - len(kept)


def _subset_within(rng: np.random.Generator, n: int, capacity: int) -> np.ndarray:
    """All of range(n) if it fits, else a random sorted subset of `capacity` indices."""
    if n <= capacity:
        return np.arange(n)
    return np.sort(rng.choice(n, capacity, replace=False))


def _pad_objects(frames: Sequence[FrameRecord], max_objects: int) -> dict[str, np.ndarray]:
    """Each frame's first `max_objects` boxes with their keypoint rows, padded; counts the rest."""
    b = len(frames)
    out = dict(boxes=np.zeros((b, max_objects, 7), np.float32),
               box_mask=np.zeros((b, max_objects), bool),
               keypoints=np.zeros((b, max_objects, NUM_KEYPOINTS, 3), np.float32),
               visibility=np.zeros((b, max_objects, NUM_KEYPOINTS), np.int8),
               objects_over_capacity=np.zeros(b, np.int32))
    for i, frame in enumerate(frames):
        m = min(frame.num_boxes, max_objects)
        out["boxes"][i, :m] = frame.boxes[:m]
        out["box_mask"][i, :m] = True
        out["keypoints"][i, :m] = frame.keypoints[:m]
        out["visibility"][i, :m] = frame.visibility[:m]
        out["objects_over_capacity"][i] = frame.num_boxes - m
    return out

