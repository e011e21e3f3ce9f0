"""Checkpoints of a run: WORKDIR/checkpoints/<step>/ through orbax's CheckpointManager
(docs/design.md, Training).

Each step's folder holds the train state (parameters, optimizer state, batch statistics, step, RNG:
whatever pytree the trainer passes) as item "state" and the input iterator's position as item
"input", so a resumed run reads exactly the batches the uninterrupted one would have. Orbax writes a
step into a temporary folder and renames it when complete, so a kill during a save leaves the
previous checkpoint the latest usable one; the trainer, which alone writes (it holds the run's
lock, run_dir.trainer_lock), removes such half-written folders when it starts. Readers (eval,
predict, export: `restore_step`) open the folder read-only and never touch a temporary folder, so
they may run beside the trainer. Kept: the last `keep` checkpoints and the one with the lowest
validation MPJPE.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies

from voxelkp_jax.train import run_dir

CHECKPOINT_DIR = "checkpoints"
BEST_METRIC = "val_mpjpe"
VARIABLE_COLLECTIONS = ("params", "batch_stats")  # what `restore` returns of the train state
# Orbax writes a step to <step><suffix> on a local disk and renames it when complete.
TEMPORARY_SUFFIX = ".orbax-checkpoint-tmp"
# Orbax warns on every save without metrics once metrics are tracked (most steps are not
# validated, so that is the normal case here), and on every read-only opening.
_NORMAL_WARNINGS = ("did not provide metrics", "read_only=True, setting",
                    "Given directory is read only")


class _DropNormalWarnings(logging.Filter):
    """Orbax's warnings about how this module uses it on purpose."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(text in record.getMessage() for text in _NORMAL_WARNINGS)


logging.getLogger("absl").addFilter(_DropNormalWarnings())


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the run (a user error: commands report
    it in one line)."""


def checkpoint_dir(workdir: str | os.PathLike) -> Path:
    return Path(workdir).resolve() / CHECKPOINT_DIR


class Checkpoints:
    """The run's checkpoint folder.

    Args:
      workdir: the run's folder; checkpoints go to `workdir/checkpoints/<step>/`.
      keep: how many of the latest checkpoints to keep (the best by validation MPJPE is kept too).
      asynchronous: write in a background thread while training goes on (`wait()` or `close()`
        blocks until it is on disk).
      read_only: only read: no save, and the temporary folders of a save in progress (another
        process's) stay. Otherwise the caller is the run's one writer and leftover temporary
        folders of its earlier saves are removed.
    """

    def __init__(self, workdir: str | os.PathLike, keep: int = 3, asynchronous: bool = True,
                 read_only: bool = False):
        if keep < 1:
            raise ValueError(f"keep must be at least 1 checkpoint, got {keep}")
        preservation = policies.AnyPreservationPolicy([
            policies.LatestN(n=keep),
            policies.BestN(get_metric_fn=lambda metrics: metrics[BEST_METRIC], reverse=True, n=1,
                           keep_checkpoints_without_metrics=False),
        ])
        options = ocp.CheckpointManagerOptions(
            # Orbax's own clean-up of temporary folders runs in the background and nothing
            # waits for it before a save, so a caller listing the folder could still see
            # them: the writer removes them itself, before the manager opens the folder.
            preservation_policy=preservation, read_only=read_only, create=not read_only,
            cleanup_tmp_directories=False,
            # best_fn only makes orbax write each step's metrics, which the policy reads back on
            # resume; which steps stay is the preservation policy's decision.
            best_fn=lambda metrics: metrics[BEST_METRIC], best_mode="min",
            enable_async_checkpointing=asynchronous)
        self.directory = checkpoint_dir(workdir)
        if not read_only:
            remove_half_written(self.directory)
        self._manager = ocp.CheckpointManager(self.directory, options=options,
                                              item_names=("state", "input"))

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def best_step(self) -> int | None:
        """The kept step with the lowest validation MPJPE, None if none was validated."""
        scored = [(m[BEST_METRIC], s) for s in self.all_steps()
                  if (m := self._manager.metrics(s)) is not None and BEST_METRIC in m]
        return min(scored)[1] if scored else None

    def save(self, step: int, state: Any, input_state: dict[str, int],
             val_mpjpe: float | None = None) -> None:
        """Saves `state` (a pytree of arrays) and the iterator position `input_state` as `step`;
        `val_mpjpe` ranks it for keeping the best."""
        metrics = None if val_mpjpe is None else {BEST_METRIC: float(val_mpjpe)}
        self._manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), input=ocp.args.JsonSave(dict(input_state))),
            metrics=metrics, force=True)

    def restore(self, step: int, target: Any | None = None) -> tuple[Any, dict[str, int]]:
        """(state, input_state) of `step`. `target` (a pytree of arrays or
        `jax.ShapeDtypeStruct`s, e.g. from `jax.eval_shape`) gives the structure, dtypes and
        shardings; without it the state comes back as nested dicts of arrays."""
        path = self.directory / str(step)
        if step not in self._manager.all_steps():
            raise CheckpointError(f"no checkpoint of step {step} in {self.directory} (have "
                                  f"{self.all_steps() or 'none'})")
        state_args = ocp.args.StandardRestore(target)
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(
                state=state_args, input=ocp.args.JsonRestore()))
        except Exception as e:  # noqa: BLE001 - orbax and tensorstore raise many kinds
            # orbax's and tensorstore's messages run to many lines of internals (--debug shows
            # them); what the user needs is which folder, and what to do.
            raise CheckpointError(f"checkpoint {path} cannot be read: it is corrupt or was not "
                                  "written for this config; delete that folder to resume from "
                                  "an earlier checkpoint (--debug shows the reader's error)"
                                  ) from e
        return restored.state, dict(restored.input)

    def wait(self) -> None:
        """Blocks until the last save is on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> Checkpoints:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def remove_half_written(directory: Path) -> list[str]:
    """Removes the temporary folders of saves that did not finish (a killed writer's) from the
    checkpoint folder `directory`; returns their names. Only the run's one writer may call it."""
    if not directory.is_dir():
        return []
    removed = sorted(p.name for p in directory.iterdir()
                     if p.is_dir() and TEMPORARY_SUFFIX in p.name)
    for name in removed:
        shutil.rmtree(directory / name)
    if removed:
        logging.info("removed half-written checkpoints %s of %s", removed, directory)
    return removed


def restore(workdir: str | os.PathLike, step: int | None = None
            ) -> tuple[ml_collections.ConfigDict, dict[str, Any]]:
    """A trained model of a run folder, without its optimizer state.

        config, variables = voxelkp_jax.train.restore(workdir)
        model = build_model(config.model, batch_size=1)
        predictions = jax.jit(model.apply)(variables, voxels)

    Args:
      workdir: the folder a training run wrote.
      step: which checkpoint; None for the latest.
    Returns:
      The run's config (from config.json) and {"params": ..., "batch_stats": ...}.
    """
    config, variables, _ = restore_step(workdir, step)
    return config, variables


def restore_step(workdir: str | os.PathLike, step: int | None = None
                 ) -> tuple[ml_collections.ConfigDict, dict[str, Any], int]:
    """`restore`, and the step it restored (the latest when `step` is None)."""
    config = run_dir.load_config(workdir)
    checkpoints = Checkpoints(workdir, asynchronous=False, read_only=True)
    try:
        step = checkpoints.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"{checkpoints.directory} holds no checkpoint")
        state, _ = checkpoints.restore(step)
    finally:
        checkpoints.close()
    missing = [k for k in VARIABLE_COLLECTIONS if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {step} of {workdir} lacks {missing}; it was not written "
                              "by voxelkp_jax's trainer")
    return config, {k: state[k] for k in VARIABLE_COLLECTIONS}, step


def check_fits(variables: dict[str, Any], expected: dict[str, Any], where: str) -> None:
    """Raises CheckpointError naming each parameter whose shape in `variables` (restored) differs
    from `expected` (the same tree of arrays or `jax.ShapeDtypeStruct`s, as the run's config
    builds the model), or that only one of them has. `where`: the checkpoint, for the message."""
    def shapes(tree):
        flat = jax.tree_util.tree_flatten_with_path(tree)[0]
        return {"/".join(str(getattr(k, "key", k)) for k in path): tuple(np.shape(leaf))
                for path, leaf in flat}

    have, want = shapes(variables), shapes(expected)
    differing = sorted(k for k in have.keys() | want.keys() if have.get(k) != want.get(k))
    if differing:
        shown = "; ".join(f"{k} {have.get(k, 'absent')} in the checkpoint, "
                          f"{want.get(k, 'absent')} by the config" for k in differing[:6])
        more = f" and {len(differing) - 6} more" if len(differing) > 6 else ""
        raise CheckpointError(f"{where} does not fit its config.json: {shown}{more}; the "
                              "config.json was changed after training (restore the one the "
                              "run was trained with)")
