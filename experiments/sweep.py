"""Reproducible ablation sweeps: one trainer run per row of a paper table, then the table.

    python -m experiments.sweep --sweep=experiments/sweeps/cpu_components.py \\
        --workdir=runs/cpu_ablations [--dry-run]

Every run of the sweep file (experiments/sweep_file.py) is resolved and checked against its base
config first, so a misspelt key or a folder holding another config fails before anything trains.
Then each run trains in its own process and folder, `python -m experiments.train --config=BASE
--workdir=DIR/NAME --config.KEY=VALUE ... --config.train.seed=SEED`, one after the other:

- a finished run (the same config, a checkpoint at train.num_steps and DIR/NAME/eval/scores.json
  of that step) is skipped, so a rerun of the command only trains what is missing; an unfinished
  one (a killed sweep, even if `eval` scored an earlier checkpoint meanwhile) resumes from its
  last checkpoint, which the trainer restores bit for bit;
- a run that fails is reported (name, exit status, its last stderr line) and the sweep goes on;
  the command exits with status 1 at the end if any did;
- sweeps sharing a DIR share runs of the same name and config (the three paper tables all hold the
  full model, trained once).

At the end DIR/<sweep name>.md and .json hold the table (experiments/sweep_table.py), also
printed. Each run's folder keeps its trainer's logs and launch record (experiments/sweep_runs.py).
"""

from __future__ import annotations

import json
import shlex
import signal
import sys
from pathlib import Path

from absl import flags

from experiments import cli, sweep_runs
from experiments.code_version import code_version
from experiments.sweep_file import TRAIN_MODULE, Run, load_sweep
from experiments.sweep_runs import FINISHED
from experiments.sweep_table import baseline_rows, result_row, switch_keys, write_tables
from voxelkp_jax.train.run_dir import CONFIG_FILE, read_config_values

EXIT_RUNS_FAILED = 1


def define_flags(flag_values) -> None:
    flags.DEFINE_string("sweep", None, "the sweep file (get_sweep())", required=True,
                        flag_values=flag_values)
    cli.define(flag_values, "workdir", cli.output_folder, None,
               "the sweep's folder: one subfolder per run, and the tables", required=True)
    flags.DEFINE_boolean("dry-run", False, "check the sweep and print each run's state and "
                         "command; train nothing", flag_values=flag_values)


def _outcome(workdir: Path, status: str, exit_code: int | None = None,
             error: str | None = None) -> dict:
    """What the table needs of a run's folder after its turn (sweep_table.result_row)."""
    scores_path = workdir / sweep_runs.SCORES_FILE
    if status == FINISHED and not scores_path.is_file():
        status = f"failed: the trainer wrote no {sweep_runs.SCORES_FILE}"
    launches = sweep_runs.read_record(workdir)["launches"] if workdir.is_dir() else []
    return {"status": status,
            "scores": json.loads(scores_path.read_text()) if status == FINISHED else None,
            "config": read_config_values(workdir) if (workdir / CONFIG_FILE).is_file() else None,
            "code_versions": list(dict.fromkeys(launch["code_version"] for launch in launches)),
            "exit_code": exit_code, "error": error}


def _train(run: Run, base: str, workdir: Path, version: str) -> dict:
    try:
        exit_code, error = sweep_runs.train(run, base, workdir, version)
    except sweep_runs.SweepRunError as e:
        return _outcome(workdir, f"failed: {e}")
    if exit_code != 0:
        how = (f"killed by {signal.Signals(-exit_code).name}" if exit_code < 0
               else f"exit {exit_code}")
        return _outcome(workdir, f"failed ({how}): {error}", exit_code, error)
    try:  # the trainer stored the config this sweep resolved (the same parser), or it is an error
        state = sweep_runs.run_state(workdir, run)
    except sweep_runs.SweepRunError as e:
        return _outcome(workdir, f"failed: {e}")
    if state != FINISHED:
        return _outcome(workdir, "failed: the trainer exited without a checkpoint at "
                                 f"train.num_steps and its {sweep_runs.SCORES_FILE}")
    return _outcome(workdir, FINISHED)


def main(argv: list[str]) -> None:
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    sweep = load_sweep(args.sweep)
    root = Path(args.workdir)
    for run in sweep.runs:  # a folder holding another config stops the sweep before it trains
        sweep_runs.run_state(root / run.name, run)
    version = code_version()
    print(f"sweep {sweep.name}: {len(sweep.runs)} runs in {root} (code {version})", flush=True)
    outcomes = {}
    for number, run in enumerate(sweep.runs, 1):
        # Read at the run's turn: a sweep sharing DIR may have finished it meanwhile.
        workdir = root / run.name
        state = sweep_runs.run_state(workdir, run)
        resume = sweep_runs.latest_checkpoint(workdir) if state == sweep_runs.UNFINISHED else None
        action = {FINISHED: "finished, skipped", sweep_runs.NEW: "training",
                  sweep_runs.UNFINISHED: f"resuming from checkpoint {resume}"
                  if resume else "restarting (no checkpoint yet)"}[state]
        print(f"[{number}/{len(sweep.runs)}] {run.name}: {action}", flush=True)
        if args.dry_run:
            print("  " + shlex.join(["python", "-m", TRAIN_MODULE,
                                     *run.train_args(sweep.base, workdir)]))
            continue
        if state == FINISHED:
            outcomes[run.name] = _outcome(workdir, FINISHED)
        else:
            outcomes[run.name] = _train(run, sweep.base, workdir, version)
            print(f"  {run.name}: {outcomes[run.name]['status']} (logs in {workdir})", flush=True)
    if args.dry_run:
        return
    keys = switch_keys(sweep)
    rows = [result_row(run, keys, outcomes[run.name]) for run in sweep.runs]
    path = write_tables(root, sweep, keys, rows, baseline_rows(outcomes))
    print(path.read_text(), end="")
    failed = [row["run"] for row in rows if row["status"] != FINISHED]
    if failed:
        print(f"sweep: {len(failed)} of {len(rows)} runs failed ({', '.join(failed)}); see the "
              f"lines above and {root}/<run>/stderr.log", file=sys.stderr)
        sys.exit(EXIT_RUNS_FAILED)


if __name__ == "__main__":
    cli.run(main)
