"""Sparse-operator benchmark on ray-cast Waymo-like frames, one easy and one dense.

    python -m experiments.bench.sparse [--quick] [--json PATH] [--seed 4] [--repeats 5]
        [--max-voxels N]

Frames (voxelized at 0.1 m on the Waymo range, so neighbour counts come from scanned surfaces, not
from uniform random voxels):
- "scan": one procedural LiDAR sweep (`voxelkp_jax.synthetic.generate_frame`: 64
  beams, ground, buildings, vehicles, people; about 140k points, 82k voxels, 4.5 active pairs per
  3x3x3 site).
- "dense street": the same built-up street (walls, trees, parked cars) swept from `DENSE_SWEEPS`
  sensor positions 1 m apart along the road, as a car at 10 m/s accumulates four 10 Hz sweeps; the
  union's `DENSE_VOXELS` voxels nearest the first position are kept. Surfaces are then scanned
  about four times as densely: 7.9 active pairs per 3x3x3 site at seed 4. The generator places
  people relative to the sensor, so they move with it (each appears four times, 1 m apart): a
  small share of the voxels.

Reported per op: active pairs per output site, compile time, median run time over `--repeats` runs
(wall clock) and the process CPU time of that run (steadier on a shared machine), voxels per
second, GFLOP/s counting only active (output, input, tap) pairs (forward+backward counts three
times the forward), and the useful-work bound: those FLOP at the measured dense f32 matmul rate
(`experiments.bench.matmul_peak`), with its fraction of the measured time. The scaling rows use
the scan's `n` voxels nearest the sensor (25k, 50k) and two frames' union capped at 150k.
`--quick` measures the 3x3x3 64-channel ops on both frames (a few minutes); `--max-voxels` keeps
only each frame's nearest N voxels (a smoke test).
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from experiments import cli, outputs
from experiments.bench.matmul_peak import matmul_peak_flops
from experiments.bench.reporting import Timing, timed
from voxelkp_jax import sparse
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.waymo_grid import WAYMO_POINT_RANGE, WAYMO_VOXEL_SIZE
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.sparse.neighbors import kernel_map, output_shape, strided_output_sites
from voxelkp_jax.synthetic import generate_frame, lidar_config, synthetic_config

WAYMO = dict(point_range=WAYMO_POINT_RANGE, voxel_size=WAYMO_VOXEL_SIZE, max_points_per_voxel=5)
MAX_VOXELS = 150_000
CHANNELS = (32, 64, 128)
STRIDED = {"k3 s2 p1": (3, 2, 1), "k5 s2 p2": (5, 2, 2)}
DENSE_SWEEPS, DENSE_STEP_M, DENSE_VOXELS = 4, 1.0, 85_000


def _voxels_of(points: np.ndarray, capacity: int) -> tuple[sparse.SparseVoxels, dict]:
    voxelize = jax.jit(lambda p, m: sparse.voxelize(p, m, **WAYMO, capacity=capacity))
    voxels, stats = voxelize(points, np.ones(len(points), bool))
    return voxels, {"points": len(points), **{k: int(v) for k, v in vars(stats).items()}}


def scan_voxels(seeds: tuple[int, ...], capacity: int) -> tuple[sparse.SparseVoxels, dict]:
    """Voxels of the union of the frames' points, at most `capacity` of them."""
    return _voxels_of(np.concatenate([generate_frame(s).points for s in seeds]), capacity)


def dense_street_voxels(seed: int) -> tuple[sparse.SparseVoxels, dict]:
    """The street of `seed` swept from `DENSE_SWEEPS` positions `DENSE_STEP_M` apart along x (the
    street stays put, its people move with the sensor), its `DENSE_VOXELS` voxels nearest the
    first position."""
    sensor = np.array(lidar_config().position)
    sweeps = [generate_frame(seed, synthetic_config(lidar=dict(
        position=tuple(float(v) for v in sensor + (i * DENSE_STEP_M, 0.0, 0.0))))).points
        for i in range(DENSE_SWEEPS)]
    voxels, stats = _voxels_of(np.concatenate(sweeps), 2 * MAX_VOXELS)
    return nearest_voxels(voxels, DENSE_VOXELS), stats


def nearest_voxels(x: sparse.SparseVoxels, n: int) -> sparse.SparseVoxels:
    """The n valid voxels nearest the sensor (grid centre in x, y), in sorted order, capacity n (or
    all of them where there are fewer)."""
    coords = np.asarray(x.coords)[np.asarray(x.mask)]
    n = min(n, len(coords))
    centre = np.array(x.spatial_shape[1:]) / 2
    keep = np.sort(np.argsort(np.linalg.norm(coords[:, 2:] - centre, axis=1), kind="stable")[:n])
    features = np.asarray(x.features)[np.asarray(x.mask)]
    return sparse.SparseVoxels.from_coords(coords[keep], features[keep],
                                           spatial_shape=x.spatial_shape, batch_size=1, capacity=n)


@dataclasses.dataclass(frozen=True)
class Frame:
    """A benchmark input: its name, voxels, and the measured matmul rate rows are bounded by."""

    name: str
    voxels: sparse.SparseVoxels
    peak_flops: float
    repeats: int


def _row(op, frame: Frame, c_in, c_out, pairs, flops, timing: Timing):
    voxels, run_s = int(frame.voxels.mask.sum()), timing.run_s
    bound_s = flops / frame.peak_flops if flops else None
    return dict(op=op, frame=frame.name, voxels=voxels,
                channels=f"{c_in}->{c_out}" if c_in else "",
                pairs_per_site=round(pairs / max(voxels, 1), 2),
                compile_s=round(timing.compile_s, 2), time_s=round(run_s, 4),
                cpu_s=round(timing.run_cpu_s, 4),
                mvoxels_per_s=round(voxels / run_s / 1e6, 3),
                gflops=round(flops / run_s / 1e9, 1) if flops else None,
                bound_s=None if bound_s is None else round(bound_s, 4),
                of_bound=None if bound_s is None else round(bound_s / run_s, 3))


def _with_features(x: sparse.SparseVoxels, channels: int) -> sparse.SparseVoxels:
    features = jax.random.normal(jax.random.key(channels), (x.capacity, channels))
    return x.replace(features=jnp.where(x.mask[:, None], features, 0))


def _weight(kernel, c_in, c_out):
    return jax.random.normal(jax.random.key(kernel[0] * 1000 + c_in), (*kernel, c_in, c_out)) * 0.05


def _summed_output(forward):
    """`(features, weight, voxels, *rest) -> sum of forward's output`: its gradient in (features,
    weight) is the backward pass under an all-ones cotangent."""
    def loss(features, weight, voxels, *rest):
        return jnp.sum(forward(voxels.replace(features=features), weight, *rest))
    return loss


def subm_pairs(x: sparse.SparseVoxels, kernel: int) -> int:
    """Active (site, neighbour) pairs of a SubM kernel, the centre included."""
    return int((sparse.neighbor_table(x, kernel) < x.capacity).sum())


def subm_rows(frame: Frame, kernel: int, channels, with_index: bool, backward: bool) -> list[dict]:
    """neighbor_table, then subm_conv forward (table given / built inside) and forward+backward."""
    x, repeats = frame.voxels, frame.repeats
    name = f"{kernel}x{kernel}x{kernel}"
    table = sparse.neighbor_table(x, kernel)
    pairs = int((table < x.capacity).sum())
    rows = [_row(f"neighbor_table {name}", frame, 0, 0, pairs, 0,
                 timed(lambda v: sparse.neighbor_table(v, kernel), x, repeats=repeats))]
    for c in channels:
        v, w = _with_features(x, c), _weight((kernel,) * 3, c, c)
        flops = 2 * pairs * c * c
        forward = lambda v, w, t: sparse.subm_conv(v, w, neighbors=t).features
        rows.append(_row(f"subm_conv {name} fwd", frame, c, c, pairs, flops,
                         timed(forward, v, w, table, repeats=repeats)))
        if with_index:
            with_table = lambda v, w: sparse.subm_conv(v, w).features
            rows.append(_row(f"subm_conv {name} fwd + neighbor_table", frame, c, c, pairs, flops,
                             timed(with_table, v, w, repeats=repeats)))
        if backward:
            grad = jax.grad(_summed_output(forward), argnums=(0, 1))
            rows.append(_row(f"subm_conv {name} fwd+bwd", frame, c, c, pairs, 3 * flops,
                             timed(grad, v.features, w, v, table, repeats=repeats)))
    return rows


def strided_rows(frame: Frame, name: str, c_in: int, c_out: int, backward: bool) -> list[dict]:
    """sparse_conv (output sites, kernel map and product) forward and forward+backward."""
    x, repeats = frame.voxels, frame.repeats
    k, s, p = STRIDED[name]
    geometry = dict(kernel_size=(k,) * 3, stride=(s,) * 3, padding=(p,) * 3, dilation=(1,) * 3)
    out_capacity = x.capacity
    sites, mask, _ = strided_output_sites(x, **geometry, out_shape=output_shape(
        x.spatial_shape, **geometry), out_capacity=out_capacity)
    pairs = int((kernel_map(x, sites, mask, **geometry) < x.capacity).sum())
    v, w = _with_features(x, c_in), _weight((k,) * 3, c_in, c_out)
    flops = 2 * pairs * c_in * c_out
    forward = lambda v, w: sparse.sparse_conv(v, w, stride=s, padding=p,
                                              out_capacity=out_capacity)[0].features
    rows = [_row(f"sparse_conv {name} fwd", frame, c_in, c_out, pairs, flops,
                 timed(forward, v, w, repeats=repeats))]
    if backward:
        grad = jax.grad(_summed_output(forward), argnums=(0, 1))
        rows.append(_row(f"sparse_conv {name} fwd+bwd", frame, c_in, c_out, pairs, 3 * flops,
                         timed(grad, v.features, w, v, repeats=repeats)))
    return rows


def frame_rows(frame: Frame, quick: bool, channels=CHANNELS) -> list[dict]:
    """The 3x3x3 ops (at `channels` unless quick: 64 only), then the 5x5x5 and strided ones."""
    rows = subm_rows(frame, 3, (64,) if quick else channels, with_index=True, backward=True)
    rows += strided_rows(frame, "k3 s2 p1", 64, 64, backward=not quick)
    if not quick:
        rows += subm_rows(frame, 5, channels, with_index=True, backward=True)
        rows += strided_rows(frame, "k5 s2 p2", 32, 64, backward=True)
    return rows


FRAMES = ("scan", "dense street")


def run(seed: int, repeats: int, quick: bool, max_voxels: int | None = None,
        frames: tuple[str, ...] = FRAMES, scaling: bool = True, channels=CHANNELS) -> dict:
    """The benchmark's rows on `frames` (each capped at its `max_voxels` nearest voxels; SubM
    widths `channels`), then, unless quick or capped, the scaling rows."""
    peak = matmul_peak_flops()
    cap = (lambda x: x) if max_voxels is None else (lambda x: nearest_voxels(x, max_voxels))
    scan, scan_stats = scan_voxels((seed,), MAX_VOXELS)
    inputs = {"scan": (cap(nearest_voxels(scan, int(scan.mask.sum()))), scan_stats)}
    if "dense street" in frames:
        dense, dense_stats = dense_street_voxels(seed)
        inputs["dense street"] = cap(dense), dense_stats
    summary, rows = {}, []
    for name in frames:
        voxels, stats = inputs[name]
        active = int(voxels.mask.sum())
        summary[name] = dict(voxels=active, voxelization=stats,
                             pairs_per_site_3x3x3=round(subm_pairs(voxels, 3) / active, 2))
        rows += frame_rows(Frame(name, voxels, peak, repeats), quick, channels)
    if scaling and not quick and max_voxels is None:
        union, _ = scan_voxels((seed, seed + 1), MAX_VOXELS)
        for n, scaled in ((25_000, nearest_voxels(scan, 25_000)),
                          (50_000, nearest_voxels(scan, 50_000)),
                          (MAX_VOXELS, nearest_voxels(union, MAX_VOXELS))):
            frame = Frame(f"scan nearest {n}", scaled, peak, repeats)
            rows += subm_rows(frame, 3, (64,), with_index=False, backward=True)
            rows += strided_rows(frame, "k3 s2 p1", 64, 64, backward=False)
    return dict(frames=summary, rows=rows, matmul_peak_gflops=round(peak / 1e9, 1),
                devices=str(jax.devices()), cpu_count=os.cpu_count(),
                load_average=os.getloadavg(), repeats=repeats, quick=quick)


COLUMNS = {"op": "op", "frame": "frame", "voxels": "voxels", "channels": "C",
           "pairs_per_site": "pairs/site", "compile_s": "compile s", "time_s": "time s",
           "cpu_s": "CPU s", "mvoxels_per_s": "Mvoxel/s", "gflops": "GFLOP/s",
           "bound_s": "bound s", "of_bound": "bound/time"}


def format_report(result: dict) -> str:
    table = markdown_table(list(COLUMNS.values()),
                           ([row[c] for c in COLUMNS] for row in result["rows"]),
                           align="llrlrrrrrrrr")
    load = tuple(round(a, 1) for a in result["load_average"])
    frames = "; ".join(
        f"{name}: {f['voxelization']['points']} points -> {f['voxels']} voxels, "
        f"{f['pairs_per_site_3x3x3']} active pairs per 3x3x3 site"
        for name, f in result["frames"].items())
    return (f"{frames}\ndense f32 matmul peak {result['matmul_peak_gflops']} GFLOP/s "
            f"(the bound column: useful FLOP at that rate); load average {load}\n" + table)


def define_flags(flag_values) -> None:
    flags.DEFINE_boolean("quick", False, "3x3x3 64-channel ops only, on both frames",
                         flag_values=flag_values)
    outputs.define_json_flags(flag_values)
    cli.define(flag_values, "seed", cli.non_negative_int, 4,
               "procedural frame seed (4: about 82k voxels, the closest to Waymo)")
    cli.define(flag_values, "repeats", cli.positive_int, 5, "timed runs per op")
    cli.define(flag_values, "max-voxels", cli.positive_int, None,
               "keep only each frame's N voxels nearest the sensor (smoke test)")


def main(argv=None) -> None:
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    outputs.check_json_flag(args)
    result = run(args.seed, args.repeats, args.quick, args.max_voxels)
    print(format_report(result))
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=2))


if __name__ == "__main__":
    cli.run(main)
