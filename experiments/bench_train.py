"""Training benchmark: steps per second and peak memory of the full train step (targets, losses,
gradients, optimizer update) and the input pipeline's seconds per batch, so a reader sees whether
training is input-bound.

    python -m experiments.bench_train --config=experiments/configs/synthetic_demo.py \
        [--steps 5] [--json PATH] [--config.train.driver=pmap]

The batches are procedural frames made with the config's generator and written to a temporary
dataset folder, then read, transformed and batched by the training iterator
(`train.batch_size` frames per device on every local device). The step time is the median over
`--steps` steps after the compiling one; the input time is the iterator's (with
`input.frame_workers` threads), measured before training so the two do not share the CPU.
"""

from __future__ import annotations

import json
import tempfile
import time

import jax
import numpy as np
from absl import flags

from experiments import cli, inputs, run_config
from experiments.memory import peak_memory
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.batch import Batcher
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.model.predictions import HeadGrid
from voxelkp_jax.train.optim import make_optimizer
from voxelkp_jax.train.step import make_train_step

_CONFIG = run_config.define_config_flag(run_config.CONFIGS / "synthetic_demo.py")
_STEPS = flags.DEFINE_integer("steps", 5, "timed train steps (and input batches)")
_JSON = flags.DEFINE_string("json", None, "also write the results to this JSON file")


def benchmark(config, steps: int) -> dict:
    grid = HeadGrid.from_voxelization(config.data.point_range, config.data.voxel_size)
    driver = make_train_step(config.train.driver, model_config=config.model,
                             optimizer=make_optimizer(config.train), grid=grid,
                             loss_config=config.loss, batch_size=config.train.batch_size)
    with tempfile.TemporaryDirectory() as folder:
        inputs.make_dataset(folder, driver.frames_per_step * (steps + 1), config.input.train_seed,
                            inputs.synthetic_config(config.input),
                            workers=config.input.generator_workers)
        batcher = Batcher(inputs.batch_config(config))
        with inputs.train_iterator(config, Dataset(folder), batcher,
                                   batch_size=driver.frames_per_step, process_index=0,
                                   process_count=1) as batches:
            host_batches = [next(batches)]  # compiles the voxelizer
            start = time.perf_counter()
            host_batches += [next(batches) for _ in range(steps)]
            input_s = (time.perf_counter() - start) / steps
    start = time.perf_counter()
    state = jax.block_until_ready(driver.init_state(host_batches[0], jax.random.key(0)))
    init_s = time.perf_counter() - start
    times, metrics = [], None
    for batch in host_batches:
        start = time.perf_counter()
        state, metrics = driver.step(state, driver.place_batch(batch))
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    step_s = float(np.median(times[1:]))
    memory, memory_source = peak_memory()
    return {"device": str(jax.devices()[0].device_kind), "devices": len(jax.devices()),
            "driver": config.train.driver, "frames_per_step": driver.frames_per_step,
            "init_s": init_s, "first_step_s": times[0], "step_s": step_s,
            "steps_per_second": 1.0 / step_s, "input_s_per_batch": input_s,
            "input_bound": input_s > step_s, "peak_memory_bytes": memory,
            "peak_memory_source": memory_source,
            "overflow": {k: int(v) for k, v in jax.device_get(metrics).items()
                         if k.startswith(("overflow/", "dropped/"))}}


def main(argv):
    del argv
    r = benchmark(_CONFIG.value, _STEPS.value)
    print(f"device {r['device']} x {r['devices']}, driver {r['driver']}, {r['frames_per_step']} "
          f"frames a step\n\n| measurement | value |\n|---|---|\n"
          f"| init (jitted, compile included) | {r['init_s']:.1f} s |\n"
          f"| first step (compile included) | {r['first_step_s']:.1f} s |\n"
          f"| train step | {r['step_s']:.3f} s ({r['steps_per_second']:.2f} steps/s) |\n"
          f"| input pipeline | {r['input_s_per_batch']:.3f} s / batch |\n"
          f"| peak memory ({r['peak_memory_source']}) | "
          f"{r['peak_memory_bytes'] / 2 ** 30:.2f} GiB |")
    print("input-bound" if r["input_bound"] else "not input-bound", "; drops and overflow of the "
          "last batch:", {k: v for k, v in r["overflow"].items() if v})
    if _JSON.value:
        write_text_atomic(_JSON.value, json.dumps(r, indent=1))


if __name__ == "__main__":
    cli.run_absl(main)
