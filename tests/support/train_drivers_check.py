"""Trains the tiny config 3 steps with every driver on 4 CPU devices (one frame per device) and with
one device given the whole 4-frame batch (compiled ahead of time, as the training benchmark does),
then feeds the one-device run a batch with a NaN feature; writes what the tests compare to the
JSON file named by argv[1].

Run by tests/train/test_step.py in a subprocess, since the test process has 2 devices.
"""

import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # experiments/ and support/, however it is run
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 4)
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("VOXELKP_JAX_CACHE", str(ROOT / ".jax_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import numpy as np  # noqa: E402

from experiments.bench.memory import compiled_memory  # noqa: E402
from support.train_cases import batch_of_scenes, tiny_config  # noqa: E402
from voxelkp_jax import build  # noqa: E402
from voxelkp_jax.train.step import DRIVERS  # noqa: E402

NUM_DEVICES = 4
NUM_STEPS = 3


def host_copy(tree):
    return jax.tree.map(np.asarray, tree)


def max_abs_difference(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def main(out_path: str) -> None:
    config = tiny_config()
    batches = [batch_of_scenes(range(NUM_DEVICES * i, NUM_DEVICES * (i + 1)))
               for i in range(NUM_STEPS)]
    devices = jax.devices()[:NUM_DEVICES]

    def driver(kind, devices, batch_size):
        return build.train_driver(config, kind=kind, batch_size=batch_size, devices=devices)

    reference = driver("jit", devices[:1], NUM_DEVICES)
    initial = host_copy(reference.host_state(reference.init_state(batches[0], jax.random.key(0))))

    def train(run):
        start = time.perf_counter()
        state, losses = run.place_state(initial), []
        for batch in batches:
            state, metrics = run.step(state, run.place_batch(batch))
            losses.append(float(metrics["loss"]))
        return host_copy(run.host_state(state)), host_copy(metrics), losses, (
            time.perf_counter() - start)

    # Compiling ahead of time only reads the arguments' shapes and layouts: nothing is donated.
    memory = compiled_memory(reference.compile(reference.place_state(initial),
                                               reference.place_batch(batches[0])))
    expected, expected_metrics, expected_losses, seconds = train(reference)
    result = {"reference": {"losses": expected_losses, "seconds": seconds, "memory": memory,
                            "traces": reference.traces,
                            "metrics": {k: float(v) for k, v in expected_metrics.items()},
                            "max_abs_param": max(float(np.max(np.abs(p)))
                                                 for p in jax.tree.leaves(expected.params))}}
    for kind in DRIVERS:
        run = driver(kind, devices, 1)
        state, metrics, losses, seconds = train(run)
        result[kind] = {
            "losses": losses, "seconds": seconds, "traces": run.traces,
            "metrics": {k: float(v) for k, v in metrics.items()},
            "param_difference": max_abs_difference(state.params, expected.params),
            "batch_stats_difference": max_abs_difference(state.batch_stats,
                                                         expected.batch_stats),
            "opt_state_difference": max_abs_difference(state.opt_state, expected.opt_state),
            "steps": int(state.step)}

    # A NaN in one valid voxel's features makes the loss and the gradients NaN.
    poisoned = jax.tree.map(np.array, batches[0])
    frame, row = np.argwhere(poisoned.voxel_mask)[0]
    poisoned.voxel_features[frame, row, 0] = np.nan
    state, metrics = reference.step(reference.place_state(expected),
                                    reference.place_batch(poisoned))
    state = host_copy(state)
    result["non_finite"] = {
        "loss": float(metrics["loss"]), "skipped": int(metrics["skipped"]),
        "skipped_steps": int(state.skipped_steps), "step": int(state.step),
        "step_before": int(expected.step), "traces": reference.traces,
        "unchanged": bool(all(np.array_equal(a, b) for a, b in zip(
            jax.tree.leaves((state.params, state.batch_stats, state.opt_state, state.rng)),
            jax.tree.leaves((expected.params, expected.batch_stats, expected.opt_state,
                             expected.rng)), strict=True)))}
    Path(out_path).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main(sys.argv[1])
