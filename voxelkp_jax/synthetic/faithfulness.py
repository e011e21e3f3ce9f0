"""How Waymo-like the procedural frames are: the statistics the faithfulness test and report check.

Waymo reference figures (Waymo Open Dataset keypoint labels, top LiDAR): about 384 points per
labelled human at a mean distance of 14.5 m; points on a person fall off about as 1/d^2 beyond 8 m;
the legs of a person closer than about 7 m are below the lowest beam (-17.6 degrees from 2.2 m);
about 150k points per full-range frame, and on the ray-cast frame of docs/design.md (Voxelization)
about 91k non-empty 0.1 m voxels with 7.6 active 3x3x3 neighbours each.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from voxelkp_jax.data.frame import HUMAN
from voxelkp_jax.data.waymo_grid import WAYMO_POINT_RANGE, WAYMO_VOXEL_SIZE
from voxelkp_jax.keypoints import PART_GROUPS, VIS_VISIBLE
from voxelkp_jax.synthetic.generate import SyntheticFrame

WAYMO = {
    "points_per_human": 384.0,
    "mean_human_distance_m": 14.5,
    "falloff_exponent": -2.0,
    "points_per_frame": 150_000.0,
    "voxels_per_frame": 91_000.0,
    "active_neighbours": 7.6,
}
DISTANCE_BINS = (3.0, 5.0, 8.0, 12.0, 17.0, 25.0, 35.0, 50.0)
ANKLES = PART_GROUPS["ANKLES"]


@dataclasses.dataclass(frozen=True)
class HumanRows:
    """One entry per labelled human (a box with keypoints) over a set of frames.

    distance: [H] horizontal distance from the sensor (m); points: [H] returns in the box;
    lowest_return: [H] height of the lowest own return above the surface (m);
    visible_fraction: [H] share of labelled keypoints marked visible; ankles_visible: [H] whether
    either ankle is marked visible; kind: [H] pose kind.
    """

    distance: np.ndarray
    points: np.ndarray
    lowest_return: np.ndarray
    visible_fraction: np.ndarray
    ankles_visible: np.ndarray
    kind: np.ndarray


def human_rows(frames: list[SyntheticFrame], sensor_xy) -> HumanRows:
    cols: dict[str, list] = {k: [] for k in ("distance", "points", "lowest_return",
                                             "visible_fraction",
                                         "ankles_visible", "kind")}
    for f in frames:
        r = f.record
        sel = (r.box_class == HUMAN) & r.has_keypoints
        cols["distance"].append(np.hypot(*(r.boxes[sel, :2] - np.asarray(sensor_xy)).T))
        cols["points"].append(f.points_in_box[sel])
        cols["lowest_return"].append(f.lowest_return[sel])
        vis = r.visibility[sel]
        labelled = np.maximum((vis > 0).sum(1), 1)
        cols["visible_fraction"].append((vis == VIS_VISIBLE).sum(1) / labelled)
        cols["ankles_visible"].append((vis[:, list(ANKLES)] == VIS_VISIBLE).any(axis=1))
        cols["kind"].append(f.pose_kind[sel])
    return HumanRows(**{k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()})


def distance_table(rows: HumanRows, bins=DISTANCE_BINS) -> list[dict]:
    """Per distance bin: humans, mean and median points, mean distance, lowest own return (m above
    the surface), share of labelled keypoints that are visible."""
    table = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        sel = (rows.distance >= lo) & (rows.distance < hi)
        n = int(sel.sum())
        table.append({
            "distance_m": f"{lo:g}-{hi:g}", "humans": n,
            "mean_points": float(rows.points[sel].mean()) if n else float("nan"),
            "median_points": float(np.median(rows.points[sel])) if n else float("nan"),
            "mean_distance_m": float(rows.distance[sel].mean()) if n else float("nan"),
            "min_lowest_return_m": float(rows.lowest_return[sel].min()) if n else float("nan"),
            "visible_keypoints": float(rows.visible_fraction[sel].mean()) if n else float("nan"),
            "ankles_visible": float(rows.ankles_visible[sel].mean()) if n else float("nan"),
        })
    return table


def falloff_exponent(rows: HumanRows, min_distance: float = 8.0) -> float:
    """Least-squares slope of log(points) against log(distance) for humans beyond `min_distance`."""
    sel = (rows.distance >= min_distance) & (rows.points > 0)
    if sel.sum() < 3:
        raise ValueError(f"need at least 3 labelled humans beyond {min_distance} m "
                         "to fit the fall-off")
    return float(np.polyfit(np.log(rows.distance[sel]), np.log(rows.points[sel]), 1)[0])


def voxel_stats(points: np.ndarray, point_range: Sequence[float] = WAYMO_POINT_RANGE,
                voxel_size: Sequence[float] = WAYMO_VOXEL_SIZE) -> tuple[int, float]:
    """(non-empty voxels, mean active sites in a voxel's 3x3x3 neighbourhood, itself included)."""
    lo, hi = np.asarray(point_range[:3]), np.asarray(point_range[3:])
    shape = np.round((hi - lo) / voxel_size).astype(np.int64)
    idx = np.floor((points[:, :3] - lo) / voxel_size).astype(np.int64)
    idx = idx[np.all((idx >= 0) & (idx < shape), axis=1)]
    span = shape + 2
    sites = np.unique(idx, axis=0)
    keys = np.sort(_voxel_key(sites, span))
    active = np.zeros(len(sites), np.int64)
    for offset in np.stack(np.meshgrid(*[(-1, 0, 1)] * 3, indexing="ij"), -1).reshape(-1, 3):
        probe = _voxel_key(sites + offset, span)
        pos = np.minimum(np.searchsorted(keys, probe), len(keys) - 1)
        active += keys[pos] == probe
    return int(len(sites)), float(active.mean()) if len(sites) else 0.0


def _voxel_key(v: np.ndarray, span: np.ndarray) -> np.ndarray:
    """Linear keys of [K, 3] (x, y, z) cells, one spare cell per side so offsets never alias."""
    return ((v[:, 2] + 1) * span[1] + v[:, 1] + 1) * span[0] + v[:, 0] + 1
