"""Checkpoints of a run: WORKDIR/checkpoints/<step>/ through orbax's CheckpointManager
(docs/design.md, Training).

Each step's folder holds the train state (parameters, optimizer state, batch statistics, step, RNG:
whatever pytree the trainer passes) as item "state" and the input iterator's position as item
"input", so a resumed run reads exactly the batches the uninterrupted one would have. Orbax writes a
step into a temporary folder and renames it when complete, so a kill during a save leaves the
previous checkpoint the latest usable one (the half-written folder is removed on the next start).
Kept: the last `keep` checkpoints and the one with the lowest validation MPJPE.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import ml_collections
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies

from voxelkp_jax.train import run_dir

CHECKPOINT_DIR = "checkpoints"
BEST_METRIC = "val_mpjpe"
VARIABLE_COLLECTIONS = ("params", "batch_stats")  # what `restore` returns of the train state
_UNSCORED_WARNING = "did not provide metrics"


class _DropUnscoredWarning(logging.Filter):
    """Orbax warns on every save without metrics once metrics are tracked; most steps are not
    validated, so that is the normal case here."""

    def filter(self, record: logging.LogRecord) -> bool:
        return _UNSCORED_WARNING not in record.getMessage()


logging.getLogger("absl").addFilter(_DropUnscoredWarning())


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not fit the run (a user error: commands report
    it in one line)."""


def checkpoint_dir(workdir: str | os.PathLike) -> Path:
    return Path(workdir).resolve() / CHECKPOINT_DIR


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"


class Checkpoints:
    """The run's checkpoint folder.

    Args:
      workdir: the run's folder; checkpoints go to `workdir/checkpoints/<step>/`.
      keep: how many of the latest checkpoints to keep (the best by validation MPJPE is kept too).
      asynchronous: write in a background thread while training goes on (`wait()` or `close()`
        blocks until it is on disk).
    """

    def __init__(self, workdir: str | os.PathLike, keep: int = 3, asynchronous: bool = True):
        if keep < 1:
            raise ValueError(f"keep must be at least 1 checkpoint, got {keep}")
        preservation = policies.AnyPreservationPolicy([
            policies.LatestN(n=keep),
            policies.BestN(get_metric_fn=lambda metrics: metrics[BEST_METRIC], reverse=True, n=1,
                           keep_checkpoints_without_metrics=False),
        ])
        options = ocp.CheckpointManagerOptions(
            preservation_policy=preservation, cleanup_tmp_directories=True,
            # best_fn only makes orbax write each step's metrics, which the policy reads back on
            # resume; which steps stay is the preservation policy's decision.
            best_fn=lambda metrics: metrics[BEST_METRIC], best_mode="min",
            enable_async_checkpointing=asynchronous)
        self.directory = checkpoint_dir(workdir)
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
            raise CheckpointError(f"checkpoint {path} is corrupt or does not fit this run "
                                  f"({_one_line(e)}); delete that folder to resume from an "
                                  "earlier checkpoint") from e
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


def restore(workdir: str | os.PathLike, step: int | None = None
            ) -> tuple[ml_collections.ConfigDict, dict[str, Any]]:
    """A trained model of a run folder, without its optimizer state.

        config, variables = voxelkp_jax.train.restore(workdir)
        model = build_model(config.model)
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
    checkpoints = Checkpoints(workdir, asynchronous=False)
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
