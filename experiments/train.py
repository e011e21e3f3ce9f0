"""Trains VoxelKP, resumably, and scores it on the held-out split.

    python -m experiments.train --config=experiments/configs/synthetic_demo.py --workdir=DIR \
        [--config.train.num_steps=2000] [--config.train.driver=pmap]

Rerunning the same command on the same DIR resumes from its latest checkpoint (bit for bit on CPU);
a different config is refused with the keys that differ, and so is a second trainer while one runs
(DIR/.train.lock names it; eval and predict may read DIR meanwhile). Every setting is checked
before anything is written (experiments/config_checks.py), and config.json only once the data and
the model are ready, so a start that fails leaves no config to refuse the corrected command with.
`--config=DIR/config.json` is the run's own config, as every command takes it
(experiments/run_config.py). DIR receives:

    config.json          the resolved config: enough to rebuild the run (voxelkp_jax.train.restore)
    checkpoints/<step>/  orbax checkpoints: the last train.keep_checkpoints and the best by MPJPE
    metrics.jsonl        every train.log_every steps and every validation, one JSON object a line
    tensorboard/         the same as TensorBoard events (`tensorboard --logdir DIR`)
    eval/scores.json     the final scores of the model ("model") and of the mean-pose baseline
                         ("baseline", voxelkp_jax.evaluation.baseline) on the same frames; scores.md
    eval/predictions/    the model's final predictions, one prediction file per validation frame

Several processes (one per host) train together when given --coordinator_address,
--num_processes and --process_id (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID);
each reads its own share of the training frames (docs/design.md, Training).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time

import jax
import numpy as np
from absl import flags, logging
from jax.experimental import multihost_utils
from tqdm import tqdm

from experiments import cli, run_config
from voxelkp_jax import build, inputs
from voxelkp_jax.evaluation import validation
from voxelkp_jax.evaluation.baseline import fit_mean_pose
from voxelkp_jax.evaluation.scoring import write_scores
from voxelkp_jax.train import run_dir
from voxelkp_jax.train.checkpoint import Checkpoints
from voxelkp_jax.train.drops import DropWatch
from voxelkp_jax.train.metric_log import MetricLog
from voxelkp_jax.train.state import create_train_state


def define_flags(flag_values) -> None:
    flags.DEFINE_string("workdir", None, "the run's folder (created, or resumed)", required=True,
                        flag_values=flag_values)
    flags.DEFINE_string("coordinator_address", os.environ.get("JAX_COORDINATOR_ADDRESS"),
                        "host:port of process 0, to train with several processes",
                        flag_values=flag_values)
    flags.DEFINE_integer("num_processes", int(os.environ.get("JAX_NUM_PROCESSES", "1")),
                         "processes training together", lower_bound=1, flag_values=flag_values)
    flags.DEFINE_integer("process_id", int(os.environ.get("JAX_PROCESS_ID", "0")),
                         "this process's index, 0 to num_processes - 1", lower_bound=0,
                         flag_values=flag_values)


def initialize_distributed(coordinator_address: str | None, num_processes: int,
                           process_id: int) -> None:
    """Joins the other processes when a coordinator is given; on CPU the collectives go over
    gloo."""
    if not coordinator_address:
        return
    if jax.config.jax_platforms in (None, "", "cpu"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address, num_processes, process_id)


def open_data(config):
    """The train and validation splits; process 0 makes missing procedural splits first."""
    if jax.process_index() == 0:
        splits = inputs.open_splits(config.input)
    multihost_utils.sync_global_devices("data splits ready")
    return splits if jax.process_index() == 0 else inputs.open_splits(config.input,
                                                                       make_missing=False)


def resume(checkpoints, driver, example_batch, config, train_batches):
    """(state placed for the driver, first step): the latest checkpoint's, or a fresh state."""
    rng = jax.random.key(config.train.seed)
    start = checkpoints.latest_step()
    if start is None:
        return driver.init_state(example_batch, rng), 0
    first_frame = jax.tree.map(lambda x: x[:1], example_batch)
    local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=local),
                          jax.eval_shape(functools.partial(create_train_state, driver.model,
                                                           driver.optimizer), first_frame, rng))
    state, position = checkpoints.restore(start, target)
    train_batches.restore(position)
    return driver.place_state(state), start


def step_warnings(step: int, metrics: dict[str, float], watch: DropWatch) -> list[str]:
    """What the user must hear about a step: capacities overflowing on most batches (once), a
    step skipped because its loss or gradient was not finite."""
    warnings = [watch.update(metrics)]
    if metrics["skipped"]:
        terms = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if k.startswith("loss"))
        warnings.append(f"step {step} skipped, its loss or gradient is not finite ({terms}, "
                        f"gradient norm {metrics['grad_norm']:.4g}); the state is unchanged")
    return [w for w in warnings if w]


def host_scalars(metrics) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


def train(config, workdir: str) -> dict:
    """Trains to `config.train.num_steps` (resuming `workdir`), validating every `eval.every`
    steps and at the end; returns the final validation result. Process 0 holds the workdir's
    trainer lock throughout."""
    root = run_dir.check(workdir, config)
    with run_dir.trainer_lock(root) if jax.process_index() == 0 else contextlib.nullcontext():
        return _train(config, root)


def _train(config, root) -> dict:
    main_process = jax.process_index() == 0
    splits = open_data(config)
    driver = build.train_driver(config)
    batcher = build.batcher(config)
    train_batches = inputs.train_iterator(
        config, splits["train"], batcher,
        batch_size=driver.frames_per_step // jax.process_count(),
        process_index=jax.process_index(), process_count=jax.process_count())
    validator = validation.Validator(config, build.head_grid(config), splits["val"], batcher)
    run_dir.store_config(root, config)  # the run starts: nothing cheap is left to fail
    checkpoints = Checkpoints(root, keep=config.train.keep_checkpoints)
    state, start = resume(checkpoints, driver, train_batches.make_batch(0, 0), config,
                          train_batches)
    log = MetricLog(root, resume_step=start) if main_process else None
    watch = DropWatch({f"overflow/{k}": v for k, v in config.model.capacities.items()})
    num_steps, log_every = config.train.num_steps, config.train.log_every

    def validate(step, state, logged=True):
        if compiling is not None:
            compiling.join()
        final = step == num_steps
        prediction_dir = root / "eval" / "predictions" if final else None
        result = validator(driver.host_state(state), prediction_dir) if main_process else None
        mpjpe = float(multihost_utils.broadcast_one_to_all(
            np.float32(result["metrics"]["MPJPE/ALL"] if main_process else 0.0)))
        if main_process and logged:
            log.write(step, "val", validation.logged_values(result["metrics"]))
        # Without a matched keypoint there is no MPJPE, and no ranking for keeping the best.
        return result, mpjpe if np.isfinite(mpjpe) else None

    # XLA compiles one program on one core: the validation program compiles on the other while
    # the first step compiles the training program.
    compiling = (validator.compile_in_background(driver.host_state(state))
                 if main_process and start < num_steps else None)
    bar = tqdm(total=num_steps, initial=start, unit="step", desc="training", file=sys.stderr,
               disable=not main_process, dynamic_ncols=True)
    window_start, window_steps, result = time.perf_counter(), 0, None
    with train_batches, bar:
        for step in range(start + 1, num_steps + 1):
            state, metrics = driver.step(state, driver.place_batch(next(train_batches)))
            metrics = host_scalars(metrics)
            window_steps += 1
            for warning in step_warnings(step, metrics, watch) if main_process else ():
                tqdm.write(f"warning: {warning}", file=sys.stderr)
            bar.update(1)
            if step % log_every == 0 or step == num_steps:
                steps_per_second = window_steps / (time.perf_counter() - window_start)
                window_start, window_steps = time.perf_counter(), 0
                bar.set_postfix(loss=f"{metrics['loss']:.3f}",
                                lr=f"{metrics['learning_rate']:.2e}",
                                steps_s=f"{steps_per_second:.2f}")
                if main_process:
                    log.write(step, "train", {**metrics, "steps_per_second": steps_per_second})
            mpjpe = None
            every = config.eval.every
            if step == num_steps or (every and step % every == 0):
                result, mpjpe = validate(step, state)
                window_start, window_steps = time.perf_counter(), 0  # steps/s: training only
            if step == num_steps or step % config.train.checkpoint_every == 0:
                checkpoints.save(step, driver.host_state(state), train_batches.state(), mpjpe)
    checkpoints.close()
    if start == num_steps:  # resumed after the last step: score what is saved, already logged
        result, _ = validate(num_steps, state, logged=False)
    if main_process:
        log.close()
        baseline = validator.baseline(fit_mean_pose(splits["train"]))
        print(write_scores(root / "eval", {"model": result, "baseline": baseline}, num_steps),
              end="")
    return result


def main(argv=None) -> dict:
    args = cli.parse_flags(define_flags, argv, doc=__doc__, config=run_config.REQUIRED)
    logging.set_verbosity(logging.WARNING)  # orbax reports every file it writes at INFO
    initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
    return train(args.config, args.workdir)


if __name__ == "__main__":
    cli.run(main)
