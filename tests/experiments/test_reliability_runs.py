"""Nothing a user has is lost in a run folder (issue 23, part B): readers leave the trainer's save
in progress alone, one trainer per folder, a run is finished only at train.num_steps, every setting
is checked before anything is written, a config.json that does not fit its checkpoint is refused,
and atomic writes reach the disk."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import pytest

from experiments import config_checks, run_config
from experiments.configs import default
from experiments.sweep_file import load_sweep
from experiments.sweep_runs import FINISHED, UNFINISHED, run_state
from voxelkp_jax import atomic, trained
from voxelkp_jax.train import restore_step, run_dir
from voxelkp_jax.train.checkpoint import CheckpointError, Checkpoints

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "tests" / "configs" / "tiny_train.py"


def _train(workdir: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", "experiments.train", f"--config={TINY}",
                           f"--workdir={workdir}", *overrides], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def _one_line(done: subprocess.CompletedProcess) -> str:
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1, \
        done.stderr
    return done.stderr.strip()


# Row 2: a reader never removes a writer's save in progress; the trainer removes its own leftovers.

def test_a_reader_leaves_the_trainers_save_in_progress(tmp_path):
    run_dir.prepare(tmp_path, default.get_config())
    with Checkpoints(tmp_path, asynchronous=False) as checkpoints:
        checkpoints.save(2, {"params": {"w": jnp.ones(3)}, "batch_stats": {}}, {"index": 0})
    in_progress = tmp_path / "checkpoints" / "4.orbax-checkpoint-tmp"
    (in_progress / "state").mkdir(parents=True)
    _, variables, step = restore_step(tmp_path)  # what eval, predict and export open
    assert step == 2 and variables["params"]["w"].shape == (3,)
    assert in_progress.is_dir()
    with Checkpoints(tmp_path, asynchronous=False) as checkpoints:  # the trainer, resuming
        checkpoints.save(4, {"params": {"w": jnp.ones(3)}, "batch_stats": {}}, {"index": 1})
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["2", "4"]  # its leftover is gone


# Smaller item: one trainer per folder, the refusal naming the holder.

def test_a_second_trainer_is_refused_in_one_line_naming_the_holder(tmp_path):
    workdir = tmp_path / "run"
    workdir.mkdir()
    with run_dir.trainer_lock(workdir):
        line = _one_line(_train(workdir, f"--config.input.data_dir={tmp_path / 'data'}"))
    assert line.startswith(f"train: error: {workdir} is being trained by another process;")
    assert f"(held by pid {os.getpid()} on {socket.gethostname()} since " in line
    assert sorted(p.name for p in workdir.iterdir()) == [run_dir.TRAINER_LOCK]
    assert not (tmp_path / "data").exists()  # refused before making the data


def test_the_lock_is_free_again_once_its_holder_is_gone(tmp_path):
    with run_dir.trainer_lock(tmp_path):
        with pytest.raises(run_dir.RunDirError, match=f"held by pid {os.getpid()} "):
            with run_dir.trainer_lock(tmp_path):
                pass
    with run_dir.trainer_lock(tmp_path):
        pass


# Row 4: a run killed at step 3 of 6 and then scored by eval is not finished.

def test_a_run_is_finished_only_at_its_last_step(tmp_path):
    (tmp_path / "s.py").write_text(
        f"def get_sweep():\n    return {{'base': {str(TINY)!r}, 'caption': 'c', 'runs': "
        "{'a': {}}}\n")
    run = load_sweep(tmp_path / "s.py").runs[0]
    workdir = run_dir.prepare(tmp_path / "a", run.config)
    scores = workdir / "eval" / "scores.json"
    scores.parent.mkdir()
    for step, state in ((3, UNFINISHED), (6, FINISHED)):
        (workdir / "checkpoints" / str(step)).mkdir(parents=True)
        scores.write_text(json.dumps({"model": {"step": step}}))
        assert run_state(workdir, run) == state
    scores.write_text(json.dumps({"model": {"step": 3}}))  # eval of step 3 after the end
    assert run_state(workdir, run) == UNFINISHED


# Rows 6, 7, 9: the whole config is checked before anything is written.

def test_every_setting_of_the_default_config_has_a_rule():
    flat = config_checks._flatten(default.get_config())
    assert sorted(k for k in flat if k not in config_checks.RULES
                  and k.rsplit(".", 1)[-1] not in config_checks._ANY) == []
    assert config_checks.problems(default.get_config()) == []


@pytest.mark.parametrize("override, problem", [
    ("train.num_steps=0", "train.num_steps must be an integer >= 1 (got 0)"),
    ("train.keep_checkpoints=0", "train.keep_checkpoints must be an integer >= 1 (got 0)"),
    ("train.checkpoint_every=0", "train.checkpoint_every must be an integer >= 1 (got 0)"),
    ("train.log_every=-1", "train.log_every must be an integer >= 1 (got -1)"),
    ("input.train_frames=0", "input.train_frames must be an integer >= 1 (got 0)"),
    ("input.val_frames=-1", "input.val_frames must be an integer >= 1 (got -1)"),
    ("model.capacities.conv2=0", "model.capacities.conv2 must be an integer >= 1 (got 0)"),
    ("train.driver=jitt", "train.driver must be one of ('jit', 'pmap', 'shard_map') "
                          "(got 'jitt')"),
    ("data.voxel_size=(0.1, 0.0, 0.1)", "data.voxel_size each must be a number > 0 (got 0.0)"),
    ("decode.score_threshold=1.5", "decode.score_threshold must be a number >= 0 and <= 1"),
    ("decode.max_humans=30", "decode.max_humans must be at most decode.nms_post (16) (got 30)"),
    ("input.synthetic.num_humans=(3, 1)", "input.synthetic: num_humans must be (min, max)"),
    ("model.block_layout=ssk", "model.block_layout: block_layout 'ssk' must name 4 stages"),
])
def test_a_setting_out_of_range_is_refused_by_name(override, problem):
    with pytest.raises(config_checks.ConfigError, match="^config: ") as error:
        run_config.load_config(TINY, [f"--config.{override}"])
    assert problem in str(error.value)


def test_all_problems_are_named_at_once(tmp_path):
    with pytest.raises(ValueError) as error:
        run_config.load_config(TINY, ["--config.train.num_steps=0",
                                      "--config.model.capacities.conv2=0"])
    assert str(error.value) == ("config: model.capacities.conv2 must be an integer >= 1 (got 0); "
                                "train.num_steps must be an integer >= 1 (got 0)")


def test_a_bad_start_leaves_nothing_and_the_corrected_command_runs(tmp_path):
    workdir, data = tmp_path / "run", tmp_path / "data"
    line = _one_line(_train(workdir, f"--config.input.data_dir={data}",
                            "--config.train.num_steps=0", "--config.train.checkpoint_every=0"))
    assert line == ("train: error: config: train.checkpoint_every must be an integer >= 1 (got "
                    "0); train.num_steps must be an integer >= 1 (got 0)")
    assert not workdir.exists() and not data.exists()
    # A start that fails later (no dataset where a folder dataset should be) writes no config.json
    # either, so another config is not refused afterwards.
    line = _one_line(_train(workdir, f"--config.input.data_dir={data}",
                            "--config.input.dataset=folder"))
    assert not (workdir / run_dir.CONFIG_FILE).exists(), line
    run_dir.check(workdir, run_config.load_config(TINY))  # what the rerun checks first


# Row 10: a config.json that does not fit its checkpoint, or lacks settings, is refused.

def test_an_edited_config_json_is_refused_naming_the_parameters(trained_run, tmp_path):
    workdir = tmp_path / "run"
    shutil.copytree(trained_run, workdir)
    path = workdir / run_dir.CONFIG_FILE
    values = json.loads(path.read_text())
    values["model"]["head_channels"] = 16
    path.write_text(json.dumps(values))
    with pytest.raises(CheckpointError) as error:
        trained.load(workdir, config=run_config.trained_config(workdir))  # as eval loads it
    message = str(error.value)
    assert message.startswith(f"checkpoint 2 of {workdir} does not fit its config.json: ")
    assert message.endswith("; the config.json was changed after training (restore the one the "
                            "run was trained with)")
    assert "params/heads/conv/kernel (3, 3, 8, 64) in the checkpoint, (3, 3, 8, 128) by the " \
        "config" in message and "\n" not in message
    del values["model"]["head_channels"]
    path.write_text(json.dumps(values))
    with pytest.raises(ValueError, match=r"config.json lacks the settings model.head_channels;"):
        run_config.trained_config(workdir)


# Smaller item: atomic writes are fsynced before and after the rename.

def test_atomic_writes_reach_the_disk_before_and_after_the_rename(tmp_path, monkeypatch):
    synced, replaced = [], []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        synced.append((os.readlink(f"/proc/self/fd/{fd}"), bool(replaced)))
        real_fsync(fd)

    def replace(src, dst):
        replaced.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    atomic.write_text_atomic(tmp_path / "out.txt", "whole")
    (file_path, before), (folder, after) = synced
    assert Path(file_path).parent == tmp_path and Path(file_path).name.startswith(".out.txt.")
    assert not before and (Path(folder), after) == (tmp_path, True)
    assert (tmp_path / "out.txt").read_text() == "whole"
