"""Model benchmark: parameters per component, compile and step times, peak memory, active voxels.

    python -m experiments.bench.model --config=experiments/configs/voxelkp_waymo.py [--json PATH]
    python -m experiments.bench.model --config=experiments/configs/synthetic_demo.py \
        --config.model.attention=stratified

The input is a procedural Waymo-like frame (`voxelkp_jax.synthetic.generate_frame`,
about 160k points at full range), voxelized with the config's `data` settings and repeated `--batch`
times. Forward is eval mode; forward+backward is the gradient of a scalar over all head outputs
in train mode (batch statistics updated). Times are medians over `--repeats` runs after compilation.

Useful FLOP (`experiments.bench.model_flops`): per component and in total, counted from the
forward's active work on this frame (sparse conv pairs, non-empty Dense rows), with its time at the
measured dense f32 matmul rate (`experiments.bench.matmul_peak`) and the fraction of that rate the
measured forward reaches.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from experiments import cli, outputs, run_config
from experiments.bench.matmul_peak import matmul_peak_flops
from experiments.bench.memory import peak_memory
from experiments.bench.model_flops import flops_by_component, useful_flops
from experiments.bench.reporting import timed
from voxelkp_jax import sparse
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.model import STAGE_NAMES, build_model
from voxelkp_jax.synthetic import generate_frame

COMPONENTS = {"stem": ("conv_input", "conv1", "conv2"), **{s: (s,) for s in STAGE_NAMES},
              "bev": ("bev",), "neck": ("neck",), "heads": ("heads",)}


def input_voxels(config, batch: int, seed: int) -> tuple[sparse.SparseVoxels, dict]:
    """A procedural frame voxelized `batch` times (one frame per sample) and its voxelization
    counts."""
    points = generate_frame(seed).points
    data = config.data
    voxels, stats = sparse.voxelize_batch(
        np.broadcast_to(points, (batch, *points.shape)), np.ones((batch, len(points)), bool),
        point_range=data.point_range, voxel_size=data.voxel_size,
        max_points_per_voxel=data.max_points_per_voxel, capacity=data.max_voxels)
    counts = {k: int(np.asarray(v)[0]) for k, v in vars(stats).items()}
    return voxels, {"points": len(points), **counts}


def parameter_counts(params) -> dict[str, int]:
    counts = {name: sum(int(np.prod(leaf.shape)) for part in parts if part in params
                        for leaf in jax.tree.leaves(params[part]))
              for name, parts in COMPONENTS.items()}
    counts["total"] = sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(params))
    return counts


def benchmark(config, *, batch: int, repeats: int, seed: int, backward: bool,
              flops: bool = True) -> dict:
    model = build_model(config.model, batch_size=batch)
    voxels, voxel_counts = input_voxels(config, batch, seed)
    variables = jax.jit(model.init)(jax.random.key(0), voxels)

    def forward(variables, voxels):
        predictions, state = model.apply(variables, voxels, mutable=["intermediates"])
        active = {name: jnp.sum(out[0].mask) for name, out in
                  ((n, state["intermediates"][n]["output"])
                   for n in ("conv1", "conv2", *STAGE_NAMES))}
        return predictions, {**active, "head_grid": jnp.sum(predictions.mask)}

    def loss(params, batch_stats, voxels):
        predictions, _ = model.apply({"params": params, "batch_stats": batch_stats}, voxels,
                                     train=True, mutable=["batch_stats"])
        return sum(jnp.mean(h) for h in predictions.heads.values())

    result = {"device": str(jax.devices()[0].device_kind), "batch": batch,
              "input": voxel_counts, "parameters": parameter_counts(variables["params"])}
    timing = timed(forward, variables, voxels, repeats=repeats)
    predictions, active = timing.result
    result.update(forward_compile_s=timing.compile_s, forward_compile_cpu_s=timing.compile_cpu_s,
                  forward_s=timing.run_s, active_voxels={k: int(v) for k, v in active.items()},
                  capacities={"input": voxels.capacity, **dict(config.model.capacities)},
                  overflow={k: int(v) for k, v in predictions.overflow.items()})
    if backward:
        timing = timed(jax.grad(loss), variables["params"], variables["batch_stats"], voxels,
                       repeats=repeats)
        result.update(train_compile_s=timing.compile_s, train_compile_cpu_s=timing.compile_cpu_s,
                      forward_backward_s=timing.run_s)
    result["peak_memory_bytes"], result["peak_memory_source"] = peak_memory()
    if flops:
        per_component = flops_by_component(useful_flops(model.apply, variables, voxels),
                                           COMPONENTS)
        peak = matmul_peak_flops()
        result.update(useful_flops=per_component, matmul_peak_flops=peak,
                      forward_of_peak=per_component["total"] / peak / result["forward_s"])
    return result


def format_report(result: dict) -> str:
    source = (f"device {result['device']}, batch {result['batch']}, input "
              f"{result['input']['voxels_kept']} voxels ({result['input']['voxels_dropped']} "
              f"dropped over capacity) from {result['input']['points']} points")
    parameters = markdown_table(["component", "parameters"],
                                ((k, f"{v:,}") for k, v in result["parameters"].items()), "lr")
    tensors = []
    for name, active in result["active_voxels"].items():
        cap_name = {"conv1": "input", "head_grid": "neck"}.get(name, name)
        tensors.append((name, f"{active:,}", result["capacities"].get(cap_name),
                        result["overflow"].get(cap_name)))
    measurements = [
        ("forward compile (wall / process CPU)",
         f"{result['forward_compile_s']:.1f} s / {result['forward_compile_cpu_s']:.1f} s"),
        ("forward", f"{result['forward_s']:.3f} s")]
    if "train_compile_s" in result:
        measurements += [
            ("forward+backward compile (wall / process CPU)",
             f"{result['train_compile_s']:.1f} s / {result['train_compile_cpu_s']:.1f} s"),
            ("forward+backward", f"{result['forward_backward_s']:.3f} s")]
    measurements.append((f"peak memory ({result['peak_memory_source']})",
                         f"{result['peak_memory_bytes'] / 2 ** 30:.2f} GiB"))
    parts = [source, parameters,
             markdown_table(["tensor", "active", "capacity", "overflow"], tensors, "lrrr"),
             markdown_table(["measurement", "value"], measurements)]
    if "useful_flops" in result:
        peak = result["matmul_peak_flops"]
        parts += [f"Useful FLOP of the forward; bound = its time at the measured dense f32 matmul "
                  f"rate, {peak / 1e9:.1f} GFLOP/s:",
                  markdown_table(["component", "useful GFLOP", "bound s"],
                                 ((name, f"{flop / 1e9:.2f}", f"{flop / peak:.4f}")
                                  for name, flop in result["useful_flops"].items()), "lrr"),
                  f"forward reaches {100 * result['forward_of_peak']:.1f} % of the matmul rate "
                  f"({result['useful_flops']['total'] / result['forward_s'] / 1e9:.1f} useful "
                  f"GFLOP/s)"]
    return "\n\n".join(parts)


def define_flags(flag_values) -> None:
    outputs.define_json_flags(flag_values)
    flags.DEFINE_integer("batch", 1, "frames per batch", lower_bound=1, flag_values=flag_values)
    flags.DEFINE_integer("repeats", 3, "timed runs per measurement", lower_bound=1,
                         flag_values=flag_values)
    flags.DEFINE_integer("seed", 0, "procedural frame seed", lower_bound=0,
                         flag_values=flag_values)
    flags.DEFINE_boolean("backward", True, "also measure forward+backward",
                         flag_values=flag_values)
    flags.DEFINE_boolean("flops", True, "count the forward's useful FLOP (one more compile)",
                         flag_values=flag_values)


def main(argv=None):
    args = cli.parse_flags(define_flags, argv, doc=__doc__,
                           config=run_config.CONFIGS / "voxelkp_waymo.py")
    outputs.check_json_flag(args)
    result = benchmark(args.config, batch=args.batch, repeats=args.repeats, seed=args.seed,
                       backward=args.backward, flops=args.flops)
    print(format_report(result))
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=2))


if __name__ == "__main__":
    cli.run(main)
