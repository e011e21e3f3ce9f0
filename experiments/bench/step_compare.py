"""Train steps of config variants compared in one process, their steps alternated: the way to
tell a 10 % difference on a machine whose speed drifts by more than that between runs
(docs/performance.md).

    python -m experiments.bench.step_compare --config=experiments/configs/synthetic_long.py \
        --variant="model.ssk_large_kernel=3 model.ssk_large_dilation=2" \
        [--variant="..."] [--steps 6] [--rounds 8] [--json PATH]

The first variant is the config itself; each `--variant` adds one, its `KEY=VALUE` settings
(split as a shell splits words, so quote a value with spaces) applied to the config as
`--config.KEY=VALUE` would be. Every variant steps through the same `--steps` batches of
procedural frames (the config's generator), each voxelized and batched by its own variant's
pipeline, from its own `train.seed`'s initial state; so variants may not change what the frames
are (`input.synthetic`, `input.train_seed`) or how many a step takes (`train.batch_size`,
`train.driver`). Every variant's step is compiled first; then `--rounds` rounds each run `--steps`
steps of every variant in turn, so a drift of the machine's speed reaches all of them alike. The
table gives each variant's median step (the first round left out), its ratio to the first
variant's, and what the last round's batches lost to the capacities (voxels over
`data.max_voxels`, rows over `model.capacities`): a variant with smaller capacities must not look
faster by dropping rows.
"""

from __future__ import annotations

import json
import os
import shlex
import tempfile
import time

import jax
import ml_collections
import numpy as np
from absl import flags

from experiments import cli, outputs, run_config
from voxelkp_jax import build, inputs
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import Dataset

FIXED = ("input.synthetic", "input.train_seed", "train.batch_size", "train.driver")


def variant_configs(config: ml_collections.ConfigDict, variants: list[str]
                    ) -> list[ml_collections.ConfigDict]:
    """`config`, then `config` with each variant's space-separated KEY=VALUE settings; a setting
    the config lacks or a value out of range raises ValueError naming it."""
    configs = [config]
    with tempfile.TemporaryDirectory() as folder:
        base = os.path.join(folder, "config.json")
        with open(base, "w") as f:
            f.write(config.to_json())
        for variant in variants:
            try:
                settings = shlex.split(variant)
            except ValueError as e:
                raise ValueError(f"--variant={variant!r}: {e}") from None
            if not settings or any("=" not in s for s in settings):
                raise ValueError(f"--variant={variant!r}: give space-separated KEY=VALUE "
                                 "settings, e.g. --variant=\"model.ssk_large_kernel=3\"")
            keys = [s.removeprefix("config.") for s in settings]
            fixed = [k for k in keys if k.startswith(FIXED)]
            if fixed:
                raise ValueError(f"--variant={variant!r}: {fixed[0].split('=')[0]} would change "
                                 "the frames or the frames a step, which every variant shares")
            configs.append(run_config.load_config(base, [f"--config.{k}" for k in keys]))
    return configs


# what a step lost to its capacities: voxels over data.max_voxels, rows over model.capacities
LOST = {"dropped_voxels": "dropped/voxels", "overflow_rows": "overflow/"}


def compare(configs: list[ml_collections.ConfigDict], steps: int, rounds: int) -> list[dict]:
    """Per config: compile seconds, median and fastest step seconds over rounds 2 to `rounds`
    (all rounds if only one), each round running `steps` steps of every config in turn, and
    what its last round's batches lost to the capacities (LOST, summed over the batches)."""
    drivers = [build.train_driver(c) for c in configs]
    placed, states, results = [], [], []
    with tempfile.TemporaryDirectory() as folder:
        inputs.make_dataset(folder, drivers[0].frames_per_step * steps,
                            configs[0].input.train_seed, configs[0].input.synthetic,
                            workers=configs[0].input.generator_workers)
        for config, driver in zip(configs, drivers, strict=True):
            with inputs.train_iterator(config, Dataset(folder), build.batcher(config),
                                       batch_size=driver.frames_per_step, process_index=0,
                                       process_count=1) as batches:
                host = [next(batches) for _ in range(steps)]
            state = driver.init_state(host[0], jax.random.key(config.train.seed))
            start = time.perf_counter()
            driver.compile(state, driver.place_batch(host[0]))
            results.append({"compile_s": time.perf_counter() - start, "times": []})
            placed.append([driver.place_batch(b) for b in host])
            states.append(state)
    for last in [False] * (rounds - 1) + [True]:
        for i, driver in enumerate(drivers):
            lost = dict.fromkeys(LOST, 0)
            for batch in placed[i]:
                start = time.perf_counter()
                states[i], metrics = driver.step(states[i], batch)
                jax.block_until_ready(metrics)
                results[i]["times"].append(time.perf_counter() - start)
                if last:
                    for kind, prefix in LOST.items():
                        lost[kind] += sum(int(v) for k, v in jax.device_get(metrics).items()
                                          if k.startswith(prefix))
            results[i].update(lost)
    for result in results:
        timed = result["times"][steps:] if rounds > 1 else result["times"]
        result.update(step_s=float(np.median(timed)), fastest_step_s=float(np.min(timed)))
    return results


def define_flags(flag_values) -> None:
    flags.DEFINE_multi_string("variant", [], "a variant to compare: space-separated KEY=VALUE "
                              "settings applied to the config (repeat the flag for more)",
                              flag_values=flag_values)
    flags.DEFINE_integer("steps", 6, "train steps of each variant a round (and frames' batches)",
                         lower_bound=1, flag_values=flag_values)
    flags.DEFINE_integer("rounds", 8, "rounds; the first is left out of the medians unless it is "
                         "the only one", lower_bound=1, flag_values=flag_values)
    outputs.define_json_flags(flag_values)


def main(argv=None):
    args = cli.parse_flags(define_flags, argv, doc=__doc__,
                           config=run_config.CONFIGS / "synthetic_demo.py")
    outputs.check_json_flag(args)
    if not args.variant:
        cli.fail("give at least one --variant=\"KEY=VALUE ...\" to compare with the config")
    try:
        configs = variant_configs(args.config, args.variant)
        results = compare(configs, args.steps, args.rounds)
    except ValueError as e:  # a setting out of range, or one a train driver refuses
        cli.fail(str(e))
    names = ["(the config)", *args.variant]
    base = results[0]["step_s"]
    device = jax.devices()[0].device_kind
    print(f"device {device}, {args.rounds} rounds of {args.steps} steps each, variants "
          "alternated\n\n| variant | compile | step (median) | fastest | x the config | "
          "voxels dropped / rows overflowed, last round |\n|---|---:|---:|---:|---:|---:|\n"
          + "".join(f"| {name} | {r['compile_s']:.1f} s | {r['step_s']:.3f} s | "
                    f"{r['fastest_step_s']:.3f} s | {r['step_s'] / base:.2f} | "
                    f"{r['dropped_voxels']} / {r['overflow_rows']} |\n"
                    for name, r in zip(names, results, strict=True)))
    if args.json:
        write_text_atomic(args.json, json.dumps(
            {"device": device, "steps": args.steps, "rounds": args.rounds,
             "variants": [{"variant": name, **r}
                          for name, r in zip(names, results, strict=True)]}, indent=1))


if __name__ == "__main__":
    cli.run(main)
