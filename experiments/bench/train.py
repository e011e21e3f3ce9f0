"""Training benchmark: steps per second and peak memory of the full train step (targets, losses,
gradients, optimizer update) and the input pipeline's seconds per batch, so a reader sees whether
training is input-bound.

    python -m experiments.bench.train --config=experiments/configs/synthetic_demo.py \
        [--steps 5] [--json PATH] [--config.train.driver=pmap]

The batches are procedural frames made with the config's generator and written to a temporary
dataset folder, then read, transformed and batched by the training iterator
(`train.batch_size` frames per device on every local device). The step time is the median over
`--steps` steps after the compiling one; the input time is the iterator's (with
`input.frame_workers` threads), measured before training so the two do not share the CPU.

The step is compiled ahead of time first, so the memory it needs is known (XLA's buffer
assignment: arguments, outputs and temporaries) before it runs. When that is more than the device
(or, on CPU, the host) has available, the steps are not run and the table says so: the compile
time and the memory needed are still measured; `--steps=0` stops there (the step compiled, not
run). `--settings` also compiles the step, without
running it, for every `train.remat` x `train.compute_dtype` and reports each one's memory and
compile time (docs/performance.md, Training memory). `--components` traces (does not compile) the
step's gradient for every `train.remat` and attributes what it keeps for the backward pass to the
network's parts (`memory_by_component`), beside the parameters, optimizer state and batch.
`--peak` has XLA dump the compiled step and says which network parts' buffers are live at its
memory peak (`peak_by_component`): where a lever has to act. `--operations` runs the timed steps
again under the profiler and counts the XLA operations a step executes, with their own time by
JAX primitive and by network part (`bench.operations`): whether a step is bound by the number of
its operations or by their work.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import tempfile
import time

import jax
import numpy as np
from absl import flags

from experiments import cli, outputs, run_config
from experiments.bench.memory import (
    available_memory,
    compiled_memory,
    dump_flags,
    memory_by_component,
    peak_by_component,
    peak_memory,
)
from experiments.bench.operations import operation_profile, profile_table
from voxelkp_jax import build, inputs
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.nn.remat import REMAT_KINDS
from voxelkp_jax.train.state import create_train_state
from voxelkp_jax.train.step import COMPUTE_DTYPES


def settings_memory(config, batch) -> list[dict]:
    """XLA's buffer assignment (`compiled_memory`) and the compile seconds of the step on
    `batch` for every REMAT_KINDS x COMPUTE_DTYPES setting, compiled for an abstract state (no
    parameters allocated) and not run."""
    rows = []
    for remat, dtype in itertools.product(REMAT_KINDS, COMPUTE_DTYPES):
        variant = config.copy_and_resolve_references()
        variant.train.remat, variant.train.compute_dtype = remat, dtype
        driver = build.train_driver(variant)
        state = jax.eval_shape(lambda d=driver: create_train_state(
            d.model, d.optimizer, jax.tree.map(lambda x: x[:1], batch), jax.random.key(0)))
        start = time.perf_counter()
        memory = compiled_memory(driver.compile(state, driver.place_batch(batch)))
        rows.append(dict(remat=remat, compute_dtype=dtype, compile_s=time.perf_counter() - start,
                         compiled_memory_bytes=memory))
    return rows


def _component_table(memory: dict) -> str:
    """Markdown: one row per component, one column per remat setting, MiB."""
    mib = 2 ** 20
    saved = memory["saved"]
    names = sorted({name for sizes in saved.values() for name in sizes},
                   key=lambda name: -max(sizes.get(name, 0) for sizes in saved.values()))
    rows = [f"| {name} | " + " | ".join(f"{saved[r].get(name, 0) / mib:.1f}" for r in saved)
            + " |" for name in names]
    rows.append("| **all saved for the backward** | "
                + " | ".join(f"**{sum(saved[r].values()) / mib:.1f}**" for r in saved) + " |")
    kinds = ", ".join(f"{kind.replace('_', ' ')} {memory[kind] / mib:.1f} MiB"
                      for kind in ("parameters", "optimizer_state", "batch_stats", "batch"))
    return ("kept for the backward pass, MiB, by component (traced, not compiled):\n\n"
            "| component | " + " | ".join(f"remat {r}" for r in saved) + " |\n"
            + "|---|" + "---:|" * len(saved) + "\n" + "\n".join(rows) + f"\n\n{kinds}\n")


def benchmark(config, steps: int, settings: bool = False, components: bool = False,
              peak_dump: str | None = None, operations: bool = False) -> dict:
    """peak_dump: the folder XLA dumps the compiled step into (`dump_flags`, set before JAX
    started): the result then says where the step's memory peaks, by network part.
    operations: after the timed steps, run them again under the profiler and say which
    operations the step executes and where their time goes (`operation_profile`)."""
    driver = build.train_driver(config)
    with tempfile.TemporaryDirectory() as folder:
        inputs.make_dataset(folder, driver.frames_per_step * (steps + 1), config.input.train_seed,
                            config.input.synthetic,
                            workers=config.input.generator_workers)
        with inputs.train_iterator(config, Dataset(folder), build.batcher(config),
                                   batch_size=driver.frames_per_step, process_index=0,
                                   process_count=1) as batches:
            host_batches = [next(batches)]  # compiles the voxelizer
            start = time.perf_counter()
            host_batches += [next(batches) for _ in range(steps)]
            input_s = (time.perf_counter() - start) / steps if steps else None
    start = time.perf_counter()
    state = jax.block_until_ready(driver.init_state(host_batches[0], jax.random.key(0)))
    init_s = time.perf_counter() - start
    placed = [driver.place_batch(batch) for batch in host_batches]
    start = time.perf_counter()
    compiled = driver.compile(state, placed[0])
    needed = compiled_memory(compiled)
    compile_s = time.perf_counter() - start
    available, available_source = available_memory()
    result = {"device": str(jax.devices()[0].device_kind), "devices": len(jax.devices()),
              "driver": config.train.driver, "frames_per_step": driver.frames_per_step,
              "init_s": init_s, "compile_s": compile_s, "compiled_memory_bytes": needed,
              "available_memory_bytes": available, "available_memory_source": available_source,
              "fits": needed["needed"] <= available, "input_s_per_batch": input_s,
              "remat": config.train.remat, "compute_dtype": config.train.compute_dtype}
    if peak_dump is not None:
        result["peak"] = peak_by_component(peak_dump)
    if settings:
        result["settings"] = settings_memory(config, host_batches[0])
    if components:
        result["components"] = memory_by_component(config, host_batches[0])
    if not result["fits"] or not steps:
        return result
    times, metrics = [], None
    for batch in placed:
        start = time.perf_counter()
        state, metrics = driver.step(state, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    step_s = float(np.median(times[1:]))
    memory, memory_source = peak_memory()
    if operations:
        steps_run = iter(placed[1:])

        def run_step():
            nonlocal state
            state, step_metrics = driver.step(state, next(steps_run))
            jax.block_until_ready(step_metrics)
        result["operations"] = operation_profile(compiled, run_step, calls=len(placed) - 1)
    return {**result, "first_step_s": times[0], "step_s": step_s,
            "steps_per_second": 1.0 / step_s, "input_bound": input_s > step_s,
            "peak_memory_bytes": memory, "peak_memory_source": memory_source,
            "overflow": {k: int(v) for k, v in jax.device_get(metrics).items()
                         if k.startswith(("overflow/", "dropped/"))}}


def define_flags(flag_values) -> None:
    flags.DEFINE_integer("steps", 5, "timed train steps (and input batches); 0: compile the step, "
                         "do not run it", lower_bound=0, flag_values=flag_values)
    outputs.define_json_flags(flag_values)
    flags.DEFINE_boolean("settings", False, "also compile (not run) the step for every "
                         "train.remat x train.compute_dtype: memory and compile time",
                         flag_values=flag_values)
    flags.DEFINE_boolean("components", False, "also trace (not compile) the step's gradient "
                         "and attribute what it keeps for the backward pass to the network's "
                         "parts, for every train.remat", flag_values=flag_values)
    flags.DEFINE_boolean("peak", False, "also say where the compiled step's memory peaks, by "
                         "network part, from XLA's buffer assignment (XLA dumps the step into "
                         "a temporary folder)", flag_values=flag_values)
    flags.DEFINE_boolean("operations", False, "also run the timed steps again under the "
                         "profiler: the XLA operations a step executes, and their time by JAX "
                         "primitive and by network part", flag_values=flag_values)


def _peak_table(peak: dict, rows: int = 15) -> str:
    mib = 2 ** 20
    parts = list(peak["parts"].items())
    shown = parts[:rows] + ([("(the rest)", sum(v for _, v in parts[rows:]))] if parts[rows:]
                            else [])
    return (f"live at the memory peak (instruction {peak['instruction']} of "
            f"{peak['instructions']}, XLA's buffer assignment): {peak['peak_bytes'] / mib:.1f} "
            "MiB\n\n| part | MiB |\n|---|---:|\n"
            + "".join(f"| {name} | {size / mib:.1f} |\n" for name, size in shown))


def main(argv=None):
    args = cli.parse_flags(define_flags, argv, doc=__doc__,
                           config=run_config.CONFIGS / "synthetic_demo.py")
    outputs.check_json_flag(args)
    if args.operations and not args.steps:
        cli.fail("--operations profiles the timed steps: give --steps=1 or more")
    with contextlib.ExitStack() as stack:
        peak_dump = None
        if args.peak:  # read when JAX starts its backend, which parsing the flags does not
            peak_dump = stack.enter_context(tempfile.TemporaryDirectory())
            os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {dump_flags(peak_dump)}"
        r = benchmark(args.config, args.steps, args.settings, args.components, peak_dump,
                      args.operations)
    gib = 2 ** 30
    rows = [("init (jitted, compile included)", f"{r['init_s']:.1f} s"),
            ("compile of the step", f"{r['compile_s']:.1f} s"),
            ("memory the step needs (XLA buffer assignment)",
             f"{r['compiled_memory_bytes']['needed'] / gib:.2f} GiB, of which temporaries "
             f"{r['compiled_memory_bytes']['temp'] / gib:.2f} GiB"),
            (f"memory available ({r['available_memory_source']})",
             f"{r['available_memory_bytes'] / gib:.2f} GiB"),
            ("input pipeline", "not timed (--steps=0)" if r["input_s_per_batch"] is None
             else f"{r['input_s_per_batch']:.3f} s / batch")]
    ran = r["fits"] and "step_s" in r
    if ran:
        rows += [("first step", f"{r['first_step_s']:.1f} s"),
                 ("train step", f"{r['step_s']:.3f} s ({r['steps_per_second']:.2f} steps/s)"),
                 (f"peak memory ({r['peak_memory_source']})",
                  f"{r['peak_memory_bytes'] / gib:.2f} GiB")]
    print(f"device {r['device']} x {r['devices']}, driver {r['driver']}, {r['frames_per_step']} "
          f"frames a step, remat {r['remat']}, {r['compute_dtype']}\n\n"
          "| measurement | value |\n|---|---|\n"
          + "".join(f"| {name} | {value} |\n" for name, value in rows))
    if "settings" in r:
        print("| remat | compute dtype | needed | temporaries | compile |\n|---|---|---|---|---|\n"
              + "".join(f"| {s['remat']} | {s['compute_dtype']} | "
                        f"{s['compiled_memory_bytes']['needed'] / gib:.2f} GiB | "
                        f"{s['compiled_memory_bytes']['temp'] / gib:.2f} GiB | "
                        f"{s['compile_s']:.1f} s |\n" for s in r["settings"]))
    if "components" in r:
        print(_component_table(r["components"]))
    if "peak" in r:
        print(_peak_table(r["peak"]))
    if "operations" in r:
        print(profile_table(r["operations"]))
    if ran:
        print("input-bound" if r["input_bound"] else "not input-bound", "; drops and overflow of "
              "the last batch:", {k: v for k, v in r["overflow"].items() if v})
    elif r["fits"]:
        print("--steps=0: the step was compiled, not run")
    else:
        print("the step needs more memory than is available, so it was not run; use a device "
              "with more memory or smaller capacities (model.capacities, data.max_voxels)")
    if args.json:
        write_text_atomic(args.json, json.dumps(r, indent=1))


if __name__ == "__main__":
    cli.run(main)
