"""One run of a sweep on disk: its folder's state, its launch record, and one trainer process.

DIR/NAME is an ordinary `experiments.train` workdir (config.json, checkpoints/, eval/scores.json)
plus what the sweep adds:

    sweep_run.json   the trainer's command and, per launch, its start time, code version, the
                     checkpoint it resumed from and its exit status
    stdout.log       the trainer's output, appended launch after launch
    stderr.log       its progress bars, warnings and errors, likewise
    .sweep.lock      held while a sweep trains the run

and DIR/.jax_cache/ holds the trainers' compiled programs (unless JAX_COMPILATION_CACHE_DIR is set).
"""

from __future__ import annotations

import ctypes
import datetime
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from experiments.code_version import CHECKOUT
from experiments.sweep_file import TRAIN_MODULE, Run
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.train.checkpoint import CHECKPOINT_DIR
from voxelkp_jax.train.run_dir import (
    CONFIG_FILE,
    config_values,
    differing_keys,
    exclusive_lock,
    read_config_values,
    with_settings_added,
)

SCORES_FILE = Path("eval") / "scores.json"
RECORD_FILE = "sweep_run.json"
LOCK_FILE = ".sweep.lock"
NEW, UNFINISHED, FINISHED = "new", "unfinished", "finished"
COMPILATION_CACHE_VARIABLE, COMPILATION_CACHE_DIR = "JAX_COMPILATION_CACHE_DIR", ".jax_cache"
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


class SweepRunError(ValueError):
    """A run's folder holds something the sweep must not train over (reported in one line)."""


def run_state(workdir: Path, run: Run) -> str:
    """NEW (no config.json yet), UNFINISHED (the same config, not trained to the end) or FINISHED
    (the same config, a checkpoint at train.num_steps and eval/scores.json of that step: an
    `eval` of an earlier checkpoint leaves scores too, of a run not finished). A folder holding
    another config is an error: the trainer would refuse it too, and after the other runs had
    trained."""
    if not (workdir / CONFIG_FILE).is_file():
        return NEW
    differing = differing_keys(with_settings_added(read_config_values(workdir)),
                               with_settings_added(config_values(run.config)))
    if differing:
        shown = ", ".join(differing[:5]) + (f" and {len(differing) - 5} more"
                                            if len(differing) > 5 else "")
        raise SweepRunError(f"run {run.name}: {workdir} holds a run of another config ({shown} "
                            "differ); remove that folder or give the sweep another --workdir")
    last = run.config.train.num_steps
    finished = latest_checkpoint(workdir) == last and scored_step(workdir) == last
    return FINISHED if finished else UNFINISHED


def scored_step(workdir: Path) -> int | None:
    """The step of the model eval/scores.json scores; None without a readable one."""
    try:
        return json.loads((workdir / SCORES_FILE).read_text())["model"]["step"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def latest_checkpoint(workdir: Path) -> int | None:
    """The step of the newest complete checkpoint (orbax names finished ones by their step),
    for telling the user where a resume starts; the trainer itself decides what to restore."""
    folder = workdir / CHECKPOINT_DIR
    steps = [int(p.name) for p in folder.iterdir() if p.name.isdigit()] if folder.is_dir() else []
    return max(steps, default=None)


def read_record(workdir: Path) -> dict:
    """The run's sweep_run.json ({"command", "seed", "launches": [...]}); no launches if
    absent."""
    path = workdir / RECORD_FILE
    if not path.is_file():
        return {"command": None, "launches": []}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SweepRunError(f"{path} is not JSON ({e}); delete it (only the launch history is "
                            "lost)") from e


def _write_record(workdir: Path, record: dict) -> None:
    write_text_atomic(workdir / RECORD_FILE, json.dumps(record, indent=1) + "\n")


def _die_with_parent() -> None:
    """In the trainer, before it starts (Linux): SIGTERM when the sweep dies, so a killed sweep
    leaves no trainer behind to race a rerun's trainer in the same folder."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


_COMMAND_ERROR = re.compile(r"[\w.]+: error: .*")        # how cli reports a user error
_EXCEPTION = re.compile(r"[\w.]*(Error|Exception|Interrupt|Exit)\b.*")  # a traceback's end
_PROGRESS_BAR = re.compile(r"\d+/\d+ \[")


def error_line(text: str) -> str:
    """The line of a trainer's stderr that says why it stopped: its one-line error, else a
    traceback's last line, else the last line that is not a progress bar (bars redraw with
    carriage returns, and a bar closing at exit can follow the error)."""
    segments = [s.strip() for s in text.replace("\r", "\n").splitlines() if s.strip()]
    for segment in reversed(segments):
        match = _COMMAND_ERROR.search(segment)
        if match:
            return match.group(0)
    for segment in reversed(segments):
        if _EXCEPTION.match(segment):
            return segment
    plain = [s for s in segments if not _PROGRESS_BAR.search(s)]
    return (plain or segments or [""])[-1]


def trainer_env(sweep_dir: Path, environ: Mapping[str, str]) -> dict[str, str]:
    """The trainer's environment: this checkout first on the import path, and a persistent
    compilation cache in the sweep's folder unless one is set, so a resumed run does not compile
    its model again."""
    python_path = os.pathsep.join(filter(None, [str(CHECKOUT), environ.get("PYTHONPATH")]))
    env = {**environ, "PYTHONPATH": python_path}
    env.setdefault(COMPILATION_CACHE_VARIABLE, str(sweep_dir.resolve() / COMPILATION_CACHE_DIR))
    return env


def train(run: Run, base: str, workdir: Path, code_version: str) -> tuple[int, str]:
    """Runs (or resumes) the trainer for `run` in `workdir` and waits for it; returns its exit
    status and the line of what it wrote on stderr this time that says why it stopped
    (`error_line`). Raises SweepRunError if another sweep is training the run."""
    workdir.mkdir(parents=True, exist_ok=True)
    # DIR/NAME/.sweep.lock: two sweeps sharing DIR never train one run at once (the trainer takes
    # its own lock besides, which the sweep's holder line would not explain).
    with exclusive_lock(workdir / LOCK_FILE, f"run {run.name}: another sweep is training it in "
                        f"{workdir}; rerun this sweep when that one is done", SweepRunError):
        return _launch(run, base, workdir, code_version)


def _launch(run: Run, base: str, workdir: Path, code_version: str) -> tuple[int, str]:
    command = [sys.executable, "-m", TRAIN_MODULE, *run.train_args(base, workdir)]
    record = read_record(workdir)
    launch = {"started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
              "code_version": code_version, "resumed_from": latest_checkpoint(workdir),
              "exit_code": None, "seconds": None}
    record.update(command=shlex.join(["python", *command[1:]]), seed=run.seed)
    record["launches"].append(launch)
    _write_record(workdir, record)
    start = time.perf_counter()
    with (workdir / "stdout.log").open("ab") as out, (workdir / "stderr.log").open("ab") as err:
        offset = err.tell()
        status = subprocess.run(command, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                env=trainer_env(workdir.parent, os.environ),
                                preexec_fn=_die_with_parent).returncode
    launch.update(exit_code=status, seconds=round(time.perf_counter() - start, 1))
    _write_record(workdir, record)
    with (workdir / "stderr.log").open("rb") as err:
        err.seek(offset)
        return status, error_line(err.read().decode(errors="replace"))
