"""Serialises a trained model, voxelization to decoded humans, into one file that runs without
this project: the way to deploy it.

    python -m experiments.export --workdir=DIR --out FILE [--step N] [--platforms=cpu,cuda] \
        [--config.input.point_capacity=P] [--config.decode.max_humans=K] ...

FILE holds `jax.export`'s serialisation of the predictor (`voxelkp_jax.evaluation.predictor`)
with the checkpoint's variables inside, compiled for the run's fixed capacities. To run it, only
JAX (and `flatbuffers`) is needed:

    import jax, numpy as np
    predict = jax.export.deserialize(bytearray(open(FILE, "rb").read()))
    out = predict.call(points, mask)   # points [P, 5] float32, mask [P] bool, P = point_capacity
    humans = out["mask"]               # out["boxes"][humans], out["keypoints"][humans], ...

Points are x, y, z (vehicle frame, metres), intensity, elongation; pad to P rows with mask False.
Masked NaN or infinite points are dropped and counted (out["voxelize/points_nonfinite"]); the output
keys are listed in `voxelkp_jax.evaluation.predictor`'s docstring. FILE.json beside it records the
run, step, point capacity, platforms and output keys. `--config.KEY=VALUE` changes the run's
settings that leave the trained network as it is (`experiments.run_config.trained_config`):
decoding, capacities.

FILE and FILE.json are checked before the checkpoint is restored (`experiments.outputs`): an
existing one is replaced only with `--overwrite`, and neither may land on the run's own files
(`--out DIR/config` would replace DIR/config.json), even with it.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
from absl import flags

from experiments import cli, outputs, run_config
from voxelkp_jax import trained
from voxelkp_jax.atomic import atomic_path, write_text_atomic
from voxelkp_jax.evaluation.predictor import DETECTION_KEYS

PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
RECORD_SUFFIX = ".json"


def define_flags(flag_values) -> None:
    flags.DEFINE_string("workdir", None, "the training run's folder", required=True,
                        flag_values=flag_values)
    cli.define(flag_values, "out", cli.output_file, None, "file to write", required=True)
    cli.define(flag_values, "step", cli.non_negative_int, None,
               "checkpoint to export (default: the latest)")
    cli.define(flag_values, "platforms", cli.comma_list(cli.choice(*PLATFORMS)), None,
               "platforms the file runs on, comma-separated (default: this machine's, "
               f"{jax.default_backend()})")
    outputs.define_overwrite_flag(flag_values, "FILE and FILE.json")


def main(argv=None) -> dict:
    overrides, argv = run_config.split_argv(argv)
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    record_path = f"{args.out}{RECORD_SUFFIX}"
    for path in (args.out, record_path):
        outputs.check_output_file(path, args.overwrite)
    run = trained.load(args.workdir, args.step,
                      run_config.trained_config(args.workdir, overrides))
    platforms = tuple(args.platforms) if args.platforms else None
    exported = run.predictor.export(run.variables, platforms)
    data = bytes(exported.serialize())
    with atomic_path(args.out) as tmp:
        Path(tmp).write_bytes(data)
    record = {"workdir": str(Path(args.workdir).resolve()), "step": run.step,
              "point_capacity": run.predictor.point_capacity,
              "platforms": list(exported.platforms), "bytes": len(data),
              "detection_keys": list(DETECTION_KEYS),
              "output_keys": list(exported.out_tree.unflatten(
                  range(exported.out_tree.num_leaves)))}
    write_text_atomic(record_path, json.dumps(record, indent=1))
    print(f"wrote {args.out} ({len(data)} bytes): step {run.step}, point capacity "
          f"{run.predictor.point_capacity}, platforms {', '.join(exported.platforms)}")
    return record


if __name__ == "__main__":
    cli.run(main)
