"""`python -m experiments.train` end to end in subprocesses on the tiny config: a run, a run killed
with SIGKILL after a checkpoint and resumed by rerunning its command (bit-for-bit the same final
state), its logs and scores; and the one-line refusals that need no compile."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from voxelkp_jax.train.checkpoint import Checkpoints
from voxelkp_jax.train.metric_log import read_metrics

ROOT = Path(__file__).resolve().parents[2]
CONFIG = "tests/configs/tiny_train.py"
NUM_STEPS, CHECKPOINT_EVERY = 6, 2  # as tests/configs/tiny_train.py sets them



def has_table(text: str) -> bool:
    """Whether `text` holds the per-part table's ALL row (cells are padded)."""
    return re.search(r"^\| ALL +\|", text, re.M) is not None

def _env() -> dict:
    cache = os.environ.get("VOXELKP_JAX_CACHE", str(ROOT / ".jax_cache"))
    return {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu",
            "JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}


def _command(workdir, data_dir, *overrides) -> list[str]:
    return [sys.executable, "-m", "experiments.train", f"--config={CONFIG}",
            f"--workdir={workdir}", f"--config.input.data_dir={data_dir}", *overrides]


def _run(args, timeout=900) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=timeout)


def _final_state(workdir):
    with Checkpoints(workdir) as checkpoints:
        assert checkpoints.latest_step() == NUM_STEPS
        state, _ = checkpoints.restore(NUM_STEPS)
    return state


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_same_final_state(tmp_path):
    data = tmp_path / "data"
    full = _run(_command(tmp_path / "full", data))
    assert full.returncode == 0, full.stderr[-3000:]

    killed_dir = tmp_path / "killed"
    process = subprocess.Popen(_command(killed_dir, data), cwd=ROOT, env=_env(),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first_checkpoint = killed_dir / "checkpoints" / str(CHECKPOINT_EVERY)
    deadline = time.monotonic() + 900
    while not first_checkpoint.is_dir() and process.poll() is None:
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, "the run ended before it could be killed"
    with Checkpoints(killed_dir) as checkpoints:
        assert CHECKPOINT_EVERY <= checkpoints.latest_step() < NUM_STEPS

    resumed = _run(_command(killed_dir, data))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    expected, actual = _final_state(tmp_path / "full"), _final_state(killed_dir)
    assert jax.tree.structure(expected) == jax.tree.structure(actual)
    for path, a, b in zip(jax.tree_util.tree_flatten_with_path(expected)[0],
                          jax.tree.leaves(expected), jax.tree.leaves(actual), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(path[0]))

    records = read_metrics(killed_dir)
    assert [r["step"] for r in records if r["split"] == "train"] == list(range(1, NUM_STEPS + 1))
    assert records[0].keys() >= {"loss", "learning_rate", "grad_norm", "steps_per_second",
                                 "dropped/voxels", "overflow/conv2"}
    assert [r["step"] for r in records if r["split"] == "val"] == [NUM_STEPS]
    scores = json.loads((killed_dir / "eval" / "scores.json").read_text())["model"]
    assert scores["step"] == NUM_STEPS and scores["table"][-1]["part"] == "ALL"
    assert has_table((killed_dir / "eval" / "scores.md").read_text())
    assert has_table(resumed.stdout)
    assert list((killed_dir / "tensorboard").glob("events.out.tfevents.*"))

    # The same command on a finished run, given the run's config.json, scores it again and logs
    # nothing new; another config is refused.
    again = _run([sys.executable, "-m", "experiments.train",
                  f"--config={killed_dir / 'config.json'}", f"--workdir={killed_dir}"])
    assert again.returncode == 0, again.stderr[-3000:]
    assert read_metrics(killed_dir) == records and has_table(again.stdout)
    refused = _run(_command(killed_dir, data, "--config.train.num_steps=7"))
    assert refused.returncode == 2
    assert "train.num_steps (6 stored, 7 given)" in refused.stderr
    assert "Traceback" not in refused.stderr


@pytest.mark.slow
def test_two_processes_train_together(tmp_path):
    with socket.socket() as probe:  # a free port for the coordinator
        probe.bind(("localhost", 0))
        port = probe.getsockname()[1]
    # Output goes to files: a full pipe would stall one process and the other with it.
    logs = [(tmp_path / f"out{i}", tmp_path / f"err{i}") for i in (0, 1)]
    processes = []
    for i, (out, err) in enumerate(logs):
        with out.open("w") as stdout, err.open("w") as stderr:
            processes.append(subprocess.Popen(
                _command(tmp_path / "run", tmp_path / "data",
                         f"--coordinator_address=localhost:{port}", "--num_processes=2",
                         f"--process_id={i}"),
                cwd=ROOT, env=_env(), stdout=stdout, stderr=stderr))
    for process, (_, err) in zip(processes, logs, strict=True):
        assert process.wait(timeout=900) == 0, err.read_text()[-3000:]
    reports = [out.read_text() for out, _ in logs]
    assert has_table(reports[0]) and not has_table(reports[1])  # process 0 reports
    with Checkpoints(tmp_path / "run") as checkpoints:
        assert checkpoints.all_steps() == list(range(CHECKPOINT_EVERY, NUM_STEPS + 1,
                                                     CHECKPOINT_EVERY))
    records = read_metrics(tmp_path / "run")
    assert [r["step"] for r in records if r["split"] == "train"] == list(range(1, NUM_STEPS + 1))


def test_bad_workdirs_and_keys_fail_in_one_line(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    as_file = _run(_command(tmp_path / "file", tmp_path / "data"), timeout=120)
    assert as_file.returncode == 2
    assert as_file.stderr.strip().endswith("is a file; give a folder (new or of an earlier run)")
    assert len(as_file.stderr.strip().splitlines()) == 1
    misspelt = _run(_command(tmp_path / "run", tmp_path / "data", "--config.model.atention=box"),
                    timeout=120)
    assert misspelt.returncode != 0 and "atention" in misspelt.stderr
    assert "Traceback" not in misspelt.stderr
    assert not (tmp_path / "run").exists()
