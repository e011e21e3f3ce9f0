"""The training step (docs/design.md, Training) and the three ways to run it over devices.

`train_step` is one pure function: forward in train mode, targets, losses, gradients, the optax
update. With `axis_name` it runs as one replica of a mapped axis (pmap, shard_map): each replica's
loss is its share of the whole batch's loss (`total_loss(..., axis_name)`), the gradients and the
metrics are summed across replicas and the batch norms use every replica's rows, so every driver
computes what one device given the whole batch computes.

    driver = make_train_step(config.train.driver, model_config=config.model, optimizer=optimizer,
                             grid=grid, loss_config=config.loss, batch_size=config.train.batch_size)
    # or, all from the run config: voxelkp_jax.build.train_driver(config)
    state = driver.init_state(example_batch, jax.random.key(config.train.seed))
    state, metrics = driver.step(state, driver.place_batch(batch))    # metrics: global scalars
    checkpointable = driver.host_state(state)
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from voxelkp_jax.data.batch import Batch
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.voxelkp import VoxelKP, build_model
from voxelkp_jax.train.losses import total_loss
from voxelkp_jax.train.optim import current_hyperparams
from voxelkp_jax.train.state import TrainState, create_train_state
from voxelkp_jax.train.targets import target_options, targets_for_batch

DATA_AXIS = "data"
DRIVERS = ("jit", "pmap", "shard_map")
# train.compute_dtype: what the network computes in (docs/performance.md, Training memory)
COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
Metrics = dict[str, jax.Array]

# Counts of what the input pipeline left out, from the batch: metric name -> Batch field path.
DROPPED_COUNTS = {
    "dropped/points_over_capacity": ("points_over_capacity",),
    "dropped/points_nonfinite": ("voxelize_stats", "points_nonfinite"),
    "dropped/points_over_voxel_limit": ("voxelize_stats", "points_over_voxel_limit"),
    "dropped/points_in_dropped_voxels": ("voxelize_stats", "points_in_dropped_voxels"),
    "dropped/voxels": ("voxelize_stats", "voxels_dropped"),
    "dropped/objects": ("objects_over_capacity",),
}


def train_loss(params, batch_stats, batch: Batch, *, model: VoxelKP, grid: HeadGrid,
               loss_config: ml_collections.ConfigDict, compute_dtype: str = "float32",
               axis_name: str | None = None):
    """This replica's share of the loss of `batch` (differentiable in `params`) and (its terms,
    the updated batch statistics, the predictions, the targets).

    compute_dtype: a key of COMPUTE_DTYPES. With "bfloat16" the network runs on bfloat16 copies
    of the parameters and the voxel features (its convs, attention and MLPs compute in bfloat16;
    the sparse convs accumulate their products and the batch norms their statistics in float32),
    while the parameters, their gradients, the batch statistics, the heads' (and the part
    classifier's) outputs and the losses stay float32.
    """
    dtype = COMPUTE_DTYPES[compute_dtype]
    voxels = batch.sparse_voxels()
    params = jax.tree.map(lambda p: p.astype(dtype), params)
    voxels = voxels.replace(features=voxels.features.astype(dtype))
    predictions, updates = model.apply({"params": params, "batch_stats": batch_stats}, voxels,
                                       train=True, mutable=["batch_stats"])
    parts = predictions.parts
    if parts is not None:
        parts = {**parts, "logits": parts["logits"].astype(jnp.float32)}
    predictions = dataclasses.replace(
        predictions, heads={k: v.astype(jnp.float32) for k, v in predictions.heads.items()},
        parts=parts)
    targets = targets_for_batch(batch, predictions, grid, **target_options(loss_config))
    total, terms = total_loss(predictions, targets, grid, loss_config, axis_name=axis_name)
    return total, (terms, updates["batch_stats"], predictions, targets)


def train_step(state: TrainState, batch: Batch, *, model: VoxelKP,
               optimizer: optax.GradientTransformation, grid: HeadGrid,
               loss_config: ml_collections.ConfigDict, compute_dtype: str = "float32",
               axis_name: str | None = None) -> tuple[TrainState, Metrics]:
    """One optimizer step on `batch` (this replica's frames when `axis_name` is given).

    A non-finite loss or gradient norm skips the update: parameters, batch statistics and the
    optimizer state stay as they were, `step` and `skipped_steps` advance. compute_dtype: as in
    `train_loss`.

    Returns the new state and metrics, scalars of the whole batch (the replicas' loss shares and
    counts summed): "loss" and every weighted loss term ("loss/NAME"), "learning_rate" (of this
    update), "grad_norm" (before clipping), "skipped" (1 if this step was skipped),
    "skipped_steps", capacity overflows ("overflow/NAME", rows dropped by the model), the input's
    dropped points, voxels and objects (DROPPED_COUNTS) and "objects_without_positive".
    """
    def across_replicas(tree):
        return tree if axis_name is None else jax.lax.psum(tree, axis_name)

    loss_fn = functools.partial(train_loss, batch_stats=state.batch_stats, batch=batch,
                                model=model, grid=grid, loss_config=loss_config,
                                compute_dtype=compute_dtype, axis_name=axis_name)
    (loss, (terms, batch_stats, predictions, targets)), grads = jax.value_and_grad(
        loss_fn, has_aux=True)(state.params)
    loss, terms, grads = across_replicas((loss, terms, grads))
    grad_norm = optax.global_norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)

    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    updated = (optax.apply_updates(state.params, updates), batch_stats, opt_state)
    kept = (state.params, state.batch_stats, state.opt_state)
    params, batch_stats, opt_state = jax.tree.map(
        lambda new, old: jnp.where(finite, new, old), updated, kept)
    skipped = (~finite).astype(jnp.int32)
    new_state = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                              opt_state=opt_state, skipped_steps=state.skipped_steps + skipped)

    counts = {f"overflow/{name}": rows for name, rows in predictions.overflow.items()}
    for name, path in DROPPED_COUNTS.items():
        counts[name] = jnp.sum(functools.reduce(getattr, path, batch))
    counts["objects_without_positive"] = jnp.sum(targets.objects_without_positive)
    metrics = {"loss": loss, **{f"loss/{name}": value for name, value in terms.items()},
               "learning_rate": current_hyperparams(opt_state)["learning_rate"],
               "grad_norm": grad_norm, "skipped": skipped,
               "skipped_steps": new_state.skipped_steps, **across_replicas(counts)}
    return new_state, metrics


def _shard_map(fn: Callable, mesh: Mesh, in_specs, out_specs) -> Callable:
    """shard_map from `jax.shard_map` (JAX >= 0.7) or `jax.experimental.shard_map`, without the
    replication check: `train_step` sums the replicas' gradients itself, as under pmap, whereas
    with the check on, differentiating with respect to replicated parameters already sums them
    and the psum would count every replica's gradient once per replica."""
    if hasattr(jax, "shard_map"):
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)
    from jax.experimental.shard_map import shard_map
    return shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def check_batch_norm_groups(model: VoxelKP, frames_per_group: int) -> None:
    """Refuses a model whose SSK squeeze batch norm would see a single sample.

    The squeeze normalises the per-sample pooled features over the samples of its batch-norm
    group (docs/design.md, Network); with one sample the normalised value is the bias whatever
    the input, so the branch weights ignore the input and the squeeze gets no gradient. A
    LayerNorm squeeze (`model.squeeze_norm = "layer"`) normalises each frame alone and trains on
    one.
    """
    if frames_per_group < 2 and model.squeeze_norm == "batch" and any(
            "ssk" in blocks for blocks in model.stage_blocks):
        raise ValueError(
            "one frame per batch-norm group: the SSK squeeze batch norm would normalise a single "
            "sample, so its branch weights would ignore the input; train with at least 2 frames "
            "in all (train.batch_size >= 2, or several devices with the pmap / shard_map / jit "
            "drivers, whose batch norms span every device), or set model.squeeze_norm=layer")


class TrainDriver:
    """`train_step` compiled for one of DRIVERS over a 1-axis device mesh, with the matching
    placement of states and batches.

    - "jit": one program over the global batch, its frames sharded over the mesh
      (NamedSharding); the state is replicated. The model is applied to all frames at once.
    - "pmap": one replica per device, the state replicated along a leading device axis.
    - "shard_map": `jax.jit(shard_map(...))`, one replica per device, replicated global state.

    Attributes:
      kind: one of DRIVERS.
      model: the model as the step applies it: compiled capacities for the frames of one
        application (per device, or all of them under "jit"), batch norms across DATA_AXIS
        under "pmap" and "shard_map", rematerialised as `remat` says.
      mesh: the devices, axis DATA_AXIS.
      batch_size: frames per device.
      frames_per_step: frames of one step on all devices (batch_size x device count).
      traces: how many times the step was traced (1 when nothing recompiles).
    """

    def __init__(self, kind: str, *, model_config: ml_collections.ConfigDict,
                 optimizer: optax.GradientTransformation, grid: HeadGrid,
                 loss_config: ml_collections.ConfigDict, batch_size: int,
                 devices: Sequence[jax.Device] | None = None, remat: str = "none",
                 compute_dtype: str = "float32"):
        if kind not in DRIVERS:
            raise ValueError(f"train.driver must be one of {DRIVERS}, got {kind!r}")
        if batch_size < 1:
            raise ValueError(f"train.batch_size (frames per device) must be at least 1, got "
                             f"{batch_size}")
        if compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"train.compute_dtype must be one of {tuple(COMPUTE_DTYPES)}, got "
                             f"{compute_dtype!r}")
        devices = list(jax.devices() if devices is None else devices)
        self.kind, self.optimizer, self.batch_size = kind, optimizer, batch_size
        self.mesh = Mesh(np.array(devices), (DATA_AXIS,))
        self._local_devices = [d for d in devices if d.process_index == jax.process_index()]
        self.frames_per_step = batch_size * len(devices)
        self.traces = 0
        self._compiled = None
        mapped = kind != "jit"
        self.model = build_model(model_config,
                                 batch_size=batch_size if mapped else self.frames_per_step,
                                 bn_axis_name=DATA_AXIS if mapped else None, remat=remat)
        check_batch_norm_groups(self.model, self.frames_per_step)

        def traced_step(state, batch):
            self.traces += 1  # runs only while tracing
            return train_step(state, batch, model=self.model, optimizer=optimizer, grid=grid,
                              loss_config=loss_config, compute_dtype=compute_dtype,
                              axis_name=DATA_AXIS if mapped else None)

        self._replicated = NamedSharding(self.mesh, P())
        self._sharded = NamedSharding(self.mesh, P(DATA_AXIS))
        if kind == "jit":
            self._step = jax.jit(traced_step, out_shardings=self._replicated, donate_argnums=0)
        elif kind == "pmap":
            self._step = jax.pmap(traced_step, axis_name=DATA_AXIS, devices=devices,
                                  donate_argnums=0)
        else:
            self._step = jax.jit(_shard_map(traced_step, self.mesh, in_specs=(P(), P(DATA_AXIS)),
                                            out_specs=(P(), P())), donate_argnums=0)

    def step(self, state: TrainState, batch: Batch) -> tuple[TrainState, Metrics]:
        """(placed state, placed batch) -> (placed new state, metrics as global scalars). The
        input state's buffers are donated: use only the returned one."""
        state, metrics = (self._compiled or self._step)(state, batch)
        if self.kind == "pmap":
            metrics = jax.tree.map(lambda m: m[0], metrics)
        return state, metrics

    def compile(self, state: TrainState, batch: Batch) -> jax.stages.Compiled:
        """Compiles the step ahead of time for these placed arguments and returns the executable,
        whose `memory_analysis()` tells what the step needs before it runs; later `step` calls
        run it, so they must pass arguments of the same shapes and layouts."""
        self._compiled = self._step.lower(state, batch).compile()
        return self._compiled

    def place_state(self, state: TrainState) -> TrainState:
        """A single (host or one-device) state -> the layout `step` takes."""
        if self.kind == "pmap":
            copies = len(self._local_devices)
            # Laid out as pmap returns it (a NamedSharding over the mesh, along DATA_AXIS), so the
            # second step does not retrace for a different input placement.
            return jax.tree.map(lambda x: jax.make_array_from_process_local_data(
                self._sharded, np.broadcast_to(np.asarray(x), (copies, *np.shape(x)))), state)
        return jax.device_put(state, self._replicated)

    def host_state(self, state: TrainState) -> TrainState:
        """The layout `step` returns -> one copy of the state (checkpoints, evaluation)."""
        if self.kind == "pmap":
            return jax.tree.map(lambda x: x[0], state)
        return state

    def place_batch(self, batch: Batch) -> Batch:
        """This process's frames (batch_size x its local devices) -> the layout `step` takes."""
        local_frames = self.batch_size * len(self._local_devices)
        if batch.batch_size != local_frames:
            raise ValueError(f"a step takes {local_frames} frames per process (train.batch_size "
                             f"x local devices), got a batch of {batch.batch_size}")
        if self.kind == "pmap":
            return batch.split_for_devices(len(self._local_devices))
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(self._sharded, np.asarray(x)),
            batch)

    def init_state(self, example_batch: Batch, rng: jax.Array) -> TrainState:
        """A fresh state (`create_train_state` on the first frame of `example_batch`), placed."""
        first_frame = jax.tree.map(lambda x: x[:1], example_batch)
        return self.place_state(create_train_state(self.model, self.optimizer, first_frame, rng))


def make_train_step(kind: str, *, model_config: ml_collections.ConfigDict,
                    optimizer: optax.GradientTransformation, grid: HeadGrid,
                    loss_config: ml_collections.ConfigDict, batch_size: int,
                    devices: Sequence[jax.Device] | None = None, remat: str = "none",
                    compute_dtype: str = "float32") -> TrainDriver:
    """The driver `kind` ("jit", "pmap" or "shard_map", `config.train.driver`) of `train_step`.

    batch_size: frames per device (`config.train.batch_size`); devices: the mesh (default all).
    remat: what the backward pass recomputes (`config.train.remat`, `voxelkp_jax.nn.remat`);
    compute_dtype: the network's arithmetic (`config.train.compute_dtype`, `train_loss`).
    Raises ValueError for an unknown kind, or a batch whose SSK batch norms would see one frame.
    """
    return TrainDriver(kind, model_config=model_config, optimizer=optimizer, grid=grid,
                       loss_config=loss_config, batch_size=batch_size, devices=devices,
                       remat=remat, compute_dtype=compute_dtype)

