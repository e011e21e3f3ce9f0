"""Sparse-operator benchmark on a ray-cast Waymo-like frame.

    python -m experiments.bench_sparse [--quick] [--json PATH] [--seed 4] [--repeats 5]

The frame is a procedural LiDAR scan (`voxelkp_jax.data.sources.synthetic.generate_frame`: 64 beams,
ground, buildings, vehicles, people; about 140k points) voxelized at 0.1 m on the Waymo range, so
neighbour counts come from scanned surfaces, not from uniform random voxels. Reported per op:
compile time, median run time over `--repeats` runs (wall clock), voxels per second, and GFLOP/s
counting only active (output, input, tap) pairs (forward+backward counts three times the forward).
The scaling rows use the frame's `n` voxels nearest the sensor (25k, 50k) and two frames' union
capped at 150k.
`--quick` measures the 3x3x3 64-channel ops on the one frame (about a minute).
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from experiments.reporting import Timing, timed
from voxelkp_jax import sparse
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.sources.synthetic import generate_frame
from voxelkp_jax.data.waymo_grid import WAYMO_POINT_RANGE, WAYMO_VOXEL_SIZE
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.sparse.neighbors import kernel_map, output_shape, strided_output_sites

WAYMO = dict(point_range=WAYMO_POINT_RANGE, voxel_size=WAYMO_VOXEL_SIZE, max_points_per_voxel=5)
MAX_VOXELS = 150_000
CHANNELS = (32, 64, 128)
STRIDED = {"k3 s2 p1": (3, 2, 1), "k5 s2 p2": (5, 2, 2)}


def scan_voxels(seeds: tuple[int, ...], capacity: int) -> tuple[sparse.SparseVoxels, dict]:
    """Voxels of the union of the frames' points, at most `capacity` of them."""
    points = np.concatenate([generate_frame(s).points for s in seeds])
    voxelize = jax.jit(lambda p, m: sparse.voxelize(p, m, **WAYMO, capacity=capacity))
    voxels, stats = voxelize(points, np.ones(len(points), bool))
    return voxels, {"points": len(points), **{k: int(v) for k, v in vars(stats).items()}}


def nearest_voxels(x: sparse.SparseVoxels, n: int) -> sparse.SparseVoxels:
    """The n valid voxels nearest the sensor (grid centre in x, y), in sorted order, capacity n."""
    coords = np.asarray(x.coords)[np.asarray(x.mask)]
    centre = np.array(x.spatial_shape[1:]) / 2
    keep = np.sort(np.argsort(np.linalg.norm(coords[:, 2:] - centre, axis=1), kind="stable")[:n])
    features = np.asarray(x.features)[np.asarray(x.mask)]
    return sparse.SparseVoxels.from_coords(coords[keep], features[keep],
                                           spatial_shape=x.spatial_shape, batch_size=1, capacity=n)


def _row(op, x, c_in, c_out, pairs, flops, timing: Timing):
    voxels, run_s = int(x.mask.sum()), timing.run_s
    return dict(op=op, voxels=voxels, channels=f"{c_in}->{c_out}" if c_in else "",
                pairs_per_site=round(pairs / max(voxels, 1), 2),
                compile_s=round(timing.compile_s, 2),
                time_s=round(run_s, 4), mvoxels_per_s=round(voxels / run_s / 1e6, 3),
                gflops=round(flops / run_s / 1e9, 1) if flops else None)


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


def subm_rows(x, kernel: int, channels, repeats: int, with_index: bool, backward: bool
              ) -> list[dict]:
    """neighbor_table, then subm_conv forward (table given / built inside) and forward+backward."""
    name = f"{kernel}x{kernel}x{kernel}"
    table = sparse.neighbor_table(x, kernel)
    pairs = int((table < x.capacity).sum())
    rows = [_row(f"neighbor_table {name}", x, 0, 0, pairs, 0,
                 timed(lambda v: sparse.neighbor_table(v, kernel), x, repeats=repeats))]
    for c in channels:
        v, w = _with_features(x, c), _weight((kernel,) * 3, c, c)
        flops = 2 * pairs * c * c
        forward = lambda v, w, t: sparse.subm_conv(v, w, neighbors=t).features
        rows.append(_row(f"subm_conv {name} fwd", x, c, c, pairs, flops,
                         timed(forward, v, w, table, repeats=repeats)))
        if with_index:
            with_table = lambda v, w: sparse.subm_conv(v, w).features
            rows.append(_row(f"subm_conv {name} fwd + neighbor_table", x, c, c, pairs, flops,
                             timed(with_table, v, w, repeats=repeats)))
        if backward:
            grad = jax.grad(_summed_output(forward), argnums=(0, 1))
            rows.append(_row(f"subm_conv {name} fwd+bwd", x, c, c, pairs, 3 * flops,
                             timed(grad, v.features, w, v, table, repeats=repeats)))
    return rows


def strided_rows(x, name: str, c_in: int, c_out: int, repeats: int, backward: bool) -> list[dict]:
    """sparse_conv (output sites, kernel map and product) forward and forward+backward."""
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
    rows = [_row(f"sparse_conv {name} fwd", x, c_in, c_out, pairs, flops,
                 timed(forward, v, w, repeats=repeats))]
    if backward:
        grad = jax.grad(_summed_output(forward), argnums=(0, 1))
        rows.append(_row(f"sparse_conv {name} fwd+bwd", x, c_in, c_out, pairs, 3 * flops,
                         timed(grad, v.features, w, v, repeats=repeats)))
    return rows


def run(seed: int, repeats: int, quick: bool) -> dict:
    frame, frame_stats = scan_voxels((seed,), MAX_VOXELS)
    x = nearest_voxels(frame, int(frame.mask.sum()))
    rows = subm_rows(x, 3, (64,) if quick else CHANNELS, repeats, with_index=True, backward=True)
    rows += strided_rows(x, "k3 s2 p1", 64, 64, repeats, backward=not quick)
    if not quick:
        rows += subm_rows(x, 5, CHANNELS, repeats, with_index=True, backward=True)
        rows += strided_rows(x, "k5 s2 p2", 32, 64, repeats, backward=True)
        union, _ = scan_voxels((seed, seed + 1), MAX_VOXELS)
        for scaled in (nearest_voxels(frame, 25_000), nearest_voxels(frame, 50_000),
                       nearest_voxels(union, MAX_VOXELS)):
            rows += subm_rows(scaled, 3, (64,), repeats, with_index=False, backward=True)
            rows += strided_rows(scaled, "k3 s2 p1", 64, 64, repeats, backward=False)
    return dict(frame=frame_stats, rows=rows, devices=str(jax.devices()), cpu_count=os.cpu_count(),
                load_average=os.getloadavg(), repeats=repeats, quick=quick)


def format_report(result: dict) -> str:
    columns = ["op", "voxels", "channels", "pairs_per_site", "compile_s", "time_s", "mvoxels_per_s",
               "gflops"]
    header = ["op", "voxels", "C", "pairs/site", "compile s", "time s", "Mvoxel/s", "GFLOP/s"]
    table = markdown_table(header, ([row[c] for c in columns] for row in result["rows"]),
                           align="lrlrrrrr")
    frame = result["frame"]
    load = tuple(round(a, 1) for a in result["load_average"])
    return (f"frame: {frame['points']} points -> {frame['voxels_kept']} voxels "
            f"({frame['points_over_voxel_limit']} points over the 5-per-voxel limit); "
            f"load average {load}\n" + table)


def main(argv=None) -> None:
    parser = cli.ArgumentParser(__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3x3x3 64-channel ops only (~1 min)")
    parser.add_argument("--json", type=cli.output_file,
                        help="also write the results to this JSON file")
    parser.add_argument("--seed", type=cli.non_negative_int, default=4,
                        help="procedural frame seed (4: about 82k voxels, the closest to Waymo)")
    parser.add_argument("--repeats", type=cli.positive_int, default=5, help="timed runs per op")
    args = parser.parse_args(argv)
    result = run(args.seed, args.repeats, args.quick)
    print(format_report(result))
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=2))


if __name__ == "__main__":
    cli.run(main)
