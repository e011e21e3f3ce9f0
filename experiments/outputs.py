"""Where a command may write, checked before any work (and before a checkpoint is restored):

- an output never lands on an input: not on a file the command reads, not inside a folder it
  reads (a dataset, a prediction folder, a folder of clouds), even with `--overwrite`;
- an output inside a run's folder (any folder holding a `config.json`) never lands on the run's
  own files (`RUN_ENTRIES`: its config, checkpoints, metrics, TensorBoard events and results, and
  its hidden entries: the trainer's lock, temporary folders), even with `--overwrite`;
- an existing file is replaced only with `--overwrite` (`define_overwrite_flag`).

Each refusal is one `OutputError` line naming the path and what to do.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from absl import flags

from experiments import cli
from voxelkp_jax.evaluation.scoring import EVAL_DIR
from voxelkp_jax.train.checkpoint import CHECKPOINT_DIR
from voxelkp_jax.train.metric_log import METRICS_FILE, TENSORBOARD_DIR
from voxelkp_jax.train.run_dir import CONFIG_FILE

RUN_ENTRIES = (CONFIG_FILE, CHECKPOINT_DIR, METRICS_FILE, TENSORBOARD_DIR, EVAL_DIR)


class OutputError(ValueError):
    """An output path would replace an input, a run's own file or, without `--overwrite`, an
    existing file."""


def define_json_flags(flag_values: flags.FlagValues) -> None:
    """`--json FILE` (also write the results there) and `--overwrite` for it, as the benchmarks
    and reports take them; `check_json_flag` checks the path before any work."""
    cli.define(flag_values, "json", cli.output_file, None,
               "also write the results to this JSON file")
    define_overwrite_flag(flag_values, "the --json file")


def check_json_flag(args) -> None:
    """Refuses `args.json` (see `define_json_flags`) where `check_output_file` would."""
    if args.json:
        check_output_file(args.json, args.overwrite)


def define_overwrite_flag(flag_values: flags.FlagValues, what: str) -> None:
    flags.DEFINE_boolean("overwrite", False, f"replace {what} if it exists (never an input or a "
                         "run's own file)", flag_values=flag_values)


def check_placement(path: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()) -> None:
    """Refuses an output at `path` that is one of `inputs` (files or folders the command reads)
    or lies inside one of them, that is a run folder, or that lies on one of a run folder's
    `RUN_ENTRIES` or hidden entries."""
    target = Path(path).resolve()
    for given in inputs:
        source = Path(given).resolve()
        if target == source or source in target.parents:
            where = "is" if target == source else "lies inside"
            raise OutputError(f"{path} {where} the input {given}; write the output outside the "
                              "command's inputs")
    for folder in (target, *target.parents):
        if (folder / CONFIG_FILE).is_file():
            parts = target.relative_to(folder).parts
            if not parts or parts[0] in RUN_ENTRIES or parts[0].startswith("."):
                owned = parts[0] if parts else "files"
                raise OutputError(f"{path} would land on the run folder {folder}'s own {owned}; "
                                  f"write it elsewhere ({', '.join(RUN_ENTRIES)} and hidden "
                                  "entries belong to the run)")


def check_output_file(path: str | os.PathLike, overwrite: bool,
                      inputs: Iterable[str | os.PathLike] = ()) -> None:
    """`check_placement`; an existing file at `path` is refused unless `overwrite`, an existing
    folder always."""
    check_placement(path, inputs)
    if Path(path).is_dir():
        raise OutputError(f"{path} is a folder; give a file path")
    if Path(path).exists() and not overwrite:
        raise OutputError(f"{path} exists; give --overwrite to replace it, or choose another "
                          "path")
