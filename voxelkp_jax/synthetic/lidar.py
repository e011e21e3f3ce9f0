"""A spinning multi-beam LiDAR like Waymo's top sensor, ray cast against a primitive scene.

Rays form a range image: rows are beams (inclination, highest first), columns are azimuth steps, in
Waymo's column order (azimuth falls from +pi). Culling makes a full scan cheap: conservative bounds
on the directions that can meet a primitive (from its bounding sphere and its bounding box) cover a
rectangle of rows and columns, and only those (ray, primitive) pairs are solved.
"""

from __future__ import annotations

import dataclasses

import ml_collections
import numpy as np

from voxelkp_jax import settings
from voxelkp_jax.synthetic.primitives import BACKGROUND, Primitives
from voxelkp_jax.synthetic.raycast import (
    GROUND,
    Ground,
    Hits,
    nearest_hits,
    surface_normals,
)


def lidar_config(**overrides) -> ml_collections.ConfigDict:
    """The sensor's settings (defaults: Waymo TOP-like), `overrides` applied and checked.

    `beam_spacing_ratio` is the bottom beam gap over the top beam gap: beams are denser near the
    horizon. Range noise is Gaussian along the ray; a return is dropped with probability
    `drop_base + drop_far * (range / max_range)^2`. Returns from porous primitives (foliage) come
    from an exponentially distributed depth (mean `foliage_depth`) inside the surface.
    """
    config = settings.section(dict(
        num_beams=64,
        num_azimuths=2650,
        max_inclination_deg=2.4,
        min_inclination_deg=-17.6,
        beam_spacing_ratio=3.0,
        max_range=75.0,
        position=(1.43, 0.0, 2.184),
        range_noise=0.02,
        drop_base=0.02,
        drop_far=0.08,
        foliage_depth=0.3,
    ), overrides, "lidar")
    check_lidar_config(config)
    return config


def check_lidar_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first sensor setting that cannot scan."""
    if config.num_beams < 2 or config.num_azimuths < 1:
        raise ValueError("lidar needs num_beams >= 2 and num_azimuths >= 1, got "
                         f"{config.num_beams} and {config.num_azimuths}")
    if not config.min_inclination_deg < config.max_inclination_deg:
        raise ValueError("lidar.min_inclination_deg must be below max_inclination_deg")
    if config.beam_spacing_ratio <= 0 or config.max_range <= 0:
        raise ValueError("lidar.beam_spacing_ratio and lidar.max_range must be positive")


def inclinations(config: ml_collections.ConfigDict) -> np.ndarray:
    """[num_beams] beam inclinations in radians, highest first; gaps grow linearly downwards."""
    u = np.linspace(0.0, 1.0, config.num_beams)
    a = 2.0 / (1.0 + config.beam_spacing_ratio)  # gap(u) proportional to a + 2 (1 - a) u
    frac = a * u + (1.0 - a) * u ** 2
    span = config.max_inclination_deg - config.min_inclination_deg
    return np.deg2rad(config.max_inclination_deg - span * frac)


def azimuths(config: ml_collections.ConfigDict) -> np.ndarray:
    """[num_azimuths] column azimuths in radians, Waymo order: `(1 - (2w + 1) / W) pi`."""
    w = np.arange(config.num_azimuths)
    return np.pi * (1.0 - (2.0 * w + 1.0) / config.num_azimuths)


def directions(config: ml_collections.ConfigDict) -> np.ndarray:
    """[num_beams * num_azimuths, 3] unit ray directions, row-major (beam, azimuth)."""
    inc, az = inclinations(config)[:, None], azimuths(config)[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(inc) * np.cos(az), np.cos(inc) * np.sin(az),
                                     np.sin(inc)),
                 axis=-1)
    return d.reshape(-1, 3)


def _column_of(azimuth, num_azimuths):
    """Fractional column of an azimuth, the inverse of `azimuths` (not wrapped)."""
    return num_azimuths * (np.pi - azimuth) / (2 * np.pi) - 0.5


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def direction_bounds(origin: np.ndarray, prims: Primitives):
    """Per primitive, (elevation low, elevation high, azimuth centre, azimuth half width) in
    radians.

    Two conservative bounds are combined: the bounding sphere (its cone: elevation centre +-
    asin(rho / D), azimuth centre +- asin(rho / D_horizontal)) and the axis-aligned bounding box
    (azimuth span of its footprint corners; elevation from its z range over its nearest and farthest
    horizontal distance), which is far tighter for long flat things such as sidewalks and walls.
    """
    centre, rho = prims.bounding_spheres()
    rel = centre - origin
    dh = np.hypot(rel[:, 0], rel[:, 1])
    dist = np.linalg.norm(rel, axis=-1)
    elev = np.arctan2(rel[:, 2], dh)
    half_el = np.where(rho >= dist, np.pi, np.arcsin(np.minimum(rho / np.maximum(dist, 1e-9), 1.0)))
    az_c = np.arctan2(rel[:, 1], rel[:, 0])
    half_az = np.where(rho >= dh, np.pi, np.arcsin(np.minimum(rho / np.maximum(dh, 1e-9), 1.0)))

    half = prims.half_extents_along(np.eye(3))
    lo, hi = centre - half - origin, centre + half - origin
    corners = np.stack([np.stack([lo[:, 0], lo[:, 1]], -1), np.stack([lo[:, 0], hi[:, 1]], -1),
                        np.stack([hi[:, 0], lo[:, 1]], -1), np.stack([hi[:, 0], hi[:, 1]], -1)],
                        axis=1)
    contains = (lo[:, 0] <= 0) & (hi[:, 0] >= 0) & (lo[:, 1] <= 0) & (hi[:, 1] >= 0)
    offsets = _wrap(np.arctan2(corners[..., 1], corners[..., 0]) - az_c[:, None])
    box_c = az_c + 0.5 * (offsets.max(axis=1) + offsets.min(axis=1))
    box_half = np.where(contains, np.pi, 0.5 * (offsets.max(axis=1) - offsets.min(axis=1)))
    h_near = np.hypot(np.maximum(np.maximum(lo[:, 0], -hi[:, 0]), 0.0),
                      np.maximum(np.maximum(lo[:, 1], -hi[:, 1]), 0.0))
    h_far = np.linalg.norm(corners, axis=-1).max(axis=1)
    el_lo = np.arctan2(lo[:, 2], np.where(lo[:, 2] < 0, h_near, h_far))
    el_hi = np.arctan2(hi[:, 2], np.where(hi[:, 2] > 0, h_near, h_far))

    use_box = box_half < half_az
    return (np.maximum(elev - half_el, el_lo), np.minimum(elev + half_el, el_hi),
            np.where(use_box, box_c, az_c), np.where(use_box, box_half, half_az))


def culled_pairs(config: ml_collections.ConfigDict, prims: Primitives
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(ray [K], primitive [K]) pairs: every beam/column direction inside a primitive's direction
    bounds.

    The bounds (`direction_bounds`) are conservative, so no ray that can hit a primitive is left
    out.
    """
    el_lo, el_hi, az, half_az = direction_bounds(np.asarray(config.position, float), prims)
    inc_ascending = inclinations(config)[::-1]
    nb, nw = config.num_beams, config.num_azimuths
    lo = np.searchsorted(inc_ascending, el_lo, side="left")
    hi = np.searchsorted(inc_ascending, el_hi, side="right")
    row_start, num_rows = nb - hi, np.maximum(hi - lo, 0)  # back to highest-first rows

    col_start = np.ceil(_column_of(az + half_az, nw)).astype(np.int64)
    num_cols = np.floor(_column_of(az - half_az, nw)).astype(np.int64) - col_start + 1
    full = half_az >= np.pi
    col_start, num_cols = np.where(full, 0, col_start), np.where(full, nw, np.clip(num_cols, 0, nw))

    area = num_rows * num_cols
    prim = np.repeat(np.arange(len(prims)), area)
    local = np.arange(prim.size) - np.repeat(np.cumsum(area) - area, area)
    cols = num_cols[prim]
    row = row_start[prim] + local // np.maximum(cols, 1)
    col = (col_start[prim] + local % np.maximum(cols, 1)) % nw
    return row * nw + col, prim


def _per_hit(values: np.ndarray, index: np.ndarray, ground_value) -> np.ndarray:
    """values[index] per return; `ground_value` for ground returns (index GROUND)."""
    padded = np.append(values, np.asarray(ground_value, values.dtype))
    return padded[np.where(index == GROUND, len(values), index)]


@dataclasses.dataclass(frozen=True)
class Scan:
    """The returns of one scan.

    Attributes:
      points: [N, 5] float32, x, y, z (vehicle frame), intensity, elongation.
      owner: [N] int32, label slot of the object each return came from (BACKGROUND for the scene).
      primitive: [N] int64, primitive index of each return (GROUND for the ground).
      beam: [N] int32, beam row of each return.
      num_pairs: how many ray-primitive pairs were solved.
      num_dropped: returns within range removed by random ray drop.
    """

    points: np.ndarray
    owner: np.ndarray
    primitive: np.ndarray
    beam: np.ndarray
    num_pairs: int
    num_dropped: int


def scan(config: ml_collections.ConfigDict, prims: Primitives, ground: Ground | None,
         rng: np.random.Generator) -> Scan:
    """Casts the full range image and turns the nearest hits into noisy returns with features."""
    origin = np.asarray(config.position, float)
    dirs = directions(config)
    pair_ray, pair_prim = culled_pairs(config, prims)
    hits: Hits = nearest_hits(origin, dirs, prims, ground, pair_ray, pair_prim, rng=rng)
    in_range = hits.distance <= config.max_range
    drop_p = config.drop_base + config.drop_far * (np.minimum(hits.distance, config.max_range)
                                                   / config.max_range) ** 2
    dropped = in_range & (rng.random(dirs.shape[0]) < drop_p)
    keep = np.flatnonzero(in_range & ~dropped)
    index = hits.index[keep]
    true_xyz = origin + hits.distance[keep, None] * dirs[keep]
    cos_inc = np.abs(np.sum(surface_normals(true_xyz, index, prims, ground) * dirs[keep], axis=-1))
    measured = hits.distance[keep] + rng.normal(0.0, config.range_noise, keep.size)
    porous = _per_hit(prims.porosity, index, 0.0) > 0
    measured += np.where(porous, rng.exponential(config.foliage_depth, keep.size), 0.0)
    xyz = origin + measured[:, None] * dirs[keep]

    ground_reflectivity = ground.reflectivity if ground is not None else 0.0
    reflect = _per_hit(prims.reflectivity, index, ground_reflectivity)
    intensity = reflect * (0.25 + 0.75 * cos_inc) * rng.lognormal(0.0, 0.15, keep.size)
    # Pulses stretch on surfaces seen at a grazing angle.
    elongation = np.clip(0.04 * (1.0 / np.maximum(cos_inc, 0.05) - 1.0), 0.0, 1.5) + \
        np.abs(rng.normal(0.0, 0.01, keep.size))
    owner = _per_hit(prims.owner, index, BACKGROUND).astype(np.int32)
    features = np.stack([intensity, elongation], axis=1)
    points = np.concatenate([xyz, features], axis=1).astype(np.float32)
    return Scan(points=points, owner=owner, primitive=index,
                beam=(keep // config.num_azimuths).astype(np.int32), num_pairs=int(pair_ray.size),
                num_dropped=int(dropped.sum()))
