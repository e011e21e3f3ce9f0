"""Points -> voxels with MeanVFE features, deterministic under per-voxel and capacity limits.

Which points and voxels survive the limits is decided by a seeded random permutation of the points
(`jax.random.permutation(jax.random.key(seed), N)`, the point's "rank"): a voxel keeps its
`max_points_per_voxel` lowest-ranked points, and when there are more voxels than `capacity` the
voxels whose lowest point rank is smallest are kept (the seeded counterpart of spconv's first-come
order). Every masked point is counted exactly once in `VoxelizeStats`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from voxelkp_jax.sparse.keys import INVALID_KEY
from voxelkp_jax.sparse.tensor import SparseVoxels

POINT_CHANNELS = 5  # x, y, z, intensity, elongation
# What a voxel's x and y channels hold: "absolute", the mean of its points (MeanVFE, as released),
# or "voxel_offsets", that mean's offset from the voxel's centre in voxel sizes (in [-0.5, 0.5],
# PointPillars' x_p, y_p): the same local shape then gives the same features wherever it stands.
POINT_FEATURES = ("absolute", "voxel_offsets")


@dataclasses.dataclass(frozen=True)
class VoxelizeStats:
    """int32 counts (scalars for one frame, [B] for a batch); the point counts add up to the masked
    points.

    Attributes:
      points_kept: points averaged into a kept voxel.
      points_out_of_range: finite points outside the point range.
      points_nonfinite: points with a NaN or infinite channel.
      points_over_voxel_limit: points beyond `max_points_per_voxel` in their voxel.
      points_in_dropped_voxels: points (within the limit) of voxels dropped over capacity.
      voxels_kept: valid rows of the result.
      voxels_dropped: non-empty voxels that did not fit the capacity.
    """

    points_kept: jax.Array
    points_out_of_range: jax.Array
    points_nonfinite: jax.Array
    points_over_voxel_limit: jax.Array
    points_in_dropped_voxels: jax.Array
    voxels_kept: jax.Array
    voxels_dropped: jax.Array


jax.tree_util.register_dataclass(VoxelizeStats, data_fields=[f.name for f in dataclasses.fields(
    VoxelizeStats)], meta_fields=[])


def grid_shape(point_range: Sequence[float], voxel_size: Sequence[float]) -> tuple[int, int, int]:
    """Voxels per axis (x, y, z) = round((max - min) / size)."""
    lo, hi, size = np.array(point_range[:3]), np.array(point_range[3:]), np.array(voxel_size)
    if np.any(hi <= lo) or np.any(size <= 0):
        raise ValueError(f"point_range {tuple(point_range)} must be (x0, y0, z0, x1, y1, z1) with "
                         f"x1 > x0 etc., and voxel_size {tuple(voxel_size)} positive")
    return tuple(int(n) for n in np.round((hi - lo) / size))


def sparse_shape(point_range: Sequence[float], voxel_size: Sequence[float]) -> tuple[int, int, int]:
    """(z, y, x) extent of the voxel tensor: the grid plus one z plane, as spconv backbones want."""
    gx, gy, gz = grid_shape(point_range, voxel_size)
    return gz + 1, gy, gx


def voxel_index(xyz, point_range: Sequence[float], voxel_size: Sequence[float]):
    """The voxel of each point and whether it lies in the grid; the one in-range rule, shared by
    the voxelizer (JAX arrays) and host-side crops (NumPy arrays), so the two always agree.

    Args:
      xyz: [N, 3] float32 point coordinates, NumPy or JAX.
    Returns:
      ([N, 3] int32 (x, y, z) index = floor((p - min) / voxel_size), [N] bool inside the grid).
    """
    xp = jnp if isinstance(xyz, jax.Array) else np
    low = xp.asarray(point_range[:3], xp.float32)
    index = xp.floor((xp.asarray(xyz, xp.float32) - low) / xp.asarray(voxel_size, xp.float32))
    index = index.astype(xp.int32)
    grid = xp.asarray(grid_shape(point_range, voxel_size))
    inside = xp.all((index >= 0) & (index < grid), axis=1)
    return index, inside


def _voxelize_frame(points, point_mask, key, *, point_range, voxel_size, max_points_per_voxel,
                    capacity, point_features="absolute"):
    """One frame -> (features [cap, 5], zyx [cap, 3], mask [cap], VoxelizeStats)."""
    n = points.shape[0]
    _, gy, _ = grid_shape(point_range, voxel_size)
    finite = jnp.all(jnp.isfinite(points), axis=1)
    xyz = jnp.where(finite[:, None], points[:, :3], 0)
    index, inside = voxel_index(xyz, point_range, voxel_size)
    valid = point_mask & finite & inside
    hi = jnp.where(valid, index[:, 2] * gy + index[:, 1], INVALID_KEY)
    lo = jnp.where(valid, index[:, 0], INVALID_KEY)
    rank = jax.random.permutation(key, n).astype(jnp.int32)
    hi, lo, rank, source = lax.sort((hi, lo, rank, jnp.arange(n, dtype=jnp.int32)), num_keys=3)

    listed = hi != INVALID_KEY
    is_new = listed & ((hi != jnp.roll(hi, 1)) | (lo != jnp.roll(lo, 1))).at[0].set(True)
    position = jnp.arange(n, dtype=jnp.int32)
    start = lax.cummax(jnp.where(is_new, position, 0))
    within_limit = listed & (position - start < max_points_per_voxel)
    num_voxels = jnp.sum(is_new, dtype=jnp.int32)

    priority = jnp.where(is_new, rank, INVALID_KEY)
    threshold = jnp.sort(priority)[min(capacity, n) - 1]
    kept_voxel = is_new & (priority <= threshold)
    slot = jnp.cumsum(kept_voxel, dtype=jnp.int32) - 1
    kept = within_limit & kept_voxel[start]
    point_slot = jnp.where(kept, slot[start], capacity)

    raw = points[source]
    channels = jnp.concatenate([raw[:, :3], jnp.tanh(raw[:, 3:4]), raw[:, 4:]], axis=1)
    channels = jnp.where(kept[:, None], channels, 0)
    total = jnp.zeros((capacity, POINT_CHANNELS), points.dtype).at[point_slot].add(
        channels, mode="drop")
    count = jnp.zeros((capacity,), points.dtype).at[point_slot].add(1, mode="drop")
    zyx = jnp.zeros((capacity, 3), jnp.int32).at[jnp.where(kept_voxel, slot, capacity)].set(
        index[source][:, ::-1], mode="drop")
    voxels_kept = jnp.sum(kept_voxel, dtype=jnp.int32)
    stats = VoxelizeStats(
        points_kept=jnp.sum(kept, dtype=jnp.int32),
        points_out_of_range=jnp.sum(point_mask & finite & ~inside, dtype=jnp.int32),
        points_nonfinite=jnp.sum(point_mask & ~finite, dtype=jnp.int32),
        points_over_voxel_limit=jnp.sum(listed & ~within_limit, dtype=jnp.int32),
        points_in_dropped_voxels=jnp.sum(within_limit & ~kept, dtype=jnp.int32),
        voxels_kept=voxels_kept,
        voxels_dropped=num_voxels - voxels_kept,
    )
    features = total / jnp.maximum(count, 1)[:, None]
    valid = jnp.arange(capacity) < voxels_kept
    if point_features == "voxel_offsets":
        size = jnp.asarray(voxel_size[:2], points.dtype)
        centre = jnp.asarray(point_range[:2], points.dtype) + (zyx[:, :0:-1] + 0.5) * size
        offsets = jnp.where(valid[:, None], (features[:, :2] - centre) / size, 0)
        features = features.at[:, :2].set(offsets)
    return features, zyx, valid, stats


def _check_point_features(point_features: str) -> None:
    if point_features not in POINT_FEATURES:
        raise ValueError(f"unknown point_features {point_features!r}; use one of "
                         f"{POINT_FEATURES}")


def _check_points(points, point_mask, batch_dims: int) -> None:
    chex.assert_rank(points, batch_dims + 2)
    if points.shape[-1] != POINT_CHANNELS:
        raise ValueError(f"points must be [..., N, 5] (x, y, z, intensity, elongation), got "
                         f"{points.shape}")
    chex.assert_shape(point_mask, points.shape[:-1])
    if points.shape[-2] == 0:
        raise ValueError("voxelize got no points; pad the frame to a fixed N with point_mask False")
    if isinstance(points, jax.core.Tracer) or isinstance(point_mask, jax.core.Tracer):
        return
    bad = np.asarray(point_mask) & ~np.all(np.isfinite(np.asarray(points)), axis=-1)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{int(bad.sum())} points have NaN or infinite values (first at index "
                         f"{first}); remove them or set their point_mask to False")


def voxelize(points, point_mask, *, point_range: Sequence[float], voxel_size: Sequence[float],
             max_points_per_voxel: int, capacity: int, seed: int = 0,
             point_features: str = "absolute") -> tuple[SparseVoxels, VoxelizeStats]:
    """Voxelizes one frame.

    Args:
      points: [N, 5] float (x, y, z, intensity, elongation); intensity goes through tanh.
      point_mask: [N] bool, False for padding points.
      point_range: (x0, y0, z0, x1, y1, z1) metres; voxel index = floor((p - min) / voxel_size).
      voxel_size: (dx, dy, dz) metres.
      max_points_per_voxel: points averaged per voxel at most.
      capacity: rows of the result.
      seed: decides which points / voxels survive the limits.
      point_features: one of POINT_FEATURES, what the x and y channels hold.
    Returns:
      (SparseVoxels with features [capacity, 5] = mean of the kept points, coords (0, z, y, x)
       sorted, spatial_shape `sparse_shape(point_range, voxel_size)`, batch_size 1;
       VoxelizeStats of scalars).
    Raises:
      ValueError: on a wrong shape, or (outside jit) a masked point with a NaN or infinite value;
      inside jit such points are dropped and counted in `points_nonfinite`.
    """
    points, point_mask = jnp.asarray(points), jnp.asarray(point_mask, bool)
    _check_points(points, point_mask, 0)
    _check_point_features(point_features)
    features, zyx, mask, stats = _voxelize_frame(
        points, point_mask, jax.random.key(seed), point_range=tuple(point_range),
        voxel_size=tuple(voxel_size), max_points_per_voxel=max_points_per_voxel, capacity=capacity,
        point_features=point_features)
    coords = jnp.concatenate([jnp.zeros((capacity, 1), jnp.int32), zyx], axis=1)
    return SparseVoxels(features, coords, mask, sparse_shape(point_range, voxel_size), 1), stats


def voxelize_batch(points, point_mask, *, point_range: Sequence[float], voxel_size: Sequence[float],
                   max_points_per_voxel: int, capacity: int, seed: int = 0,
                   point_features: str = "absolute") -> tuple[SparseVoxels, VoxelizeStats]:
    """Voxelizes B frames, `capacity` rows each, frame-major (frame b in rows [b*cap, (b+1)*cap)).

    Args:
      points: [B, N, 5]; point_mask: [B, N] bool; the rest as in `voxelize`. Frame b draws its ranks
        from `jax.random.fold_in(jax.random.key(seed), b)`.
    Returns:
      (SparseVoxels [B * capacity, 5] with batch_size B, rows sorted by (b, z, y, x);
       VoxelizeStats of [B] counts).
    """
    points, point_mask = jnp.asarray(points), jnp.asarray(point_mask, bool)
    _check_points(points, point_mask, 1)
    _check_point_features(point_features)
    frames = points.shape[0]
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.key(seed), jnp.arange(frames))
    voxelize_one = lambda p, m, k: _voxelize_frame(
        p, m, k, point_range=tuple(point_range), voxel_size=tuple(voxel_size),
        max_points_per_voxel=max_points_per_voxel, capacity=capacity,
        point_features=point_features)
    features, zyx, mask, stats = jax.vmap(voxelize_one)(points, point_mask, keys)
    batch = jnp.broadcast_to(jnp.arange(frames, dtype=jnp.int32)[:, None, None],
                             (frames, capacity, 1))
    coords = jnp.concatenate([batch, zyx], axis=-1).reshape(frames * capacity, 4)
    return SparseVoxels(features.reshape(frames * capacity, POINT_CHANNELS), coords,
                        mask.reshape(-1), sparse_shape(point_range, voxel_size), frames), stats
