"""Checkpoints (voxelkp_jax.train.checkpoint) and run folders (voxelkp_jax.train.run_dir)."""

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from voxelkp_jax.train import restore, run_dir
from voxelkp_jax.train.checkpoint import CheckpointError, Checkpoints

ROOT = Path(__file__).resolve().parents[2]


def _state(value: float, size: int = 4):
    return {"params": {"w": jnp.full((size,), value)}, "batch_stats": {"mean": jnp.zeros(2)},
            "opt_state": (jnp.full((size,), 2 * value),), "step": jnp.int32(value),
            "rng": jax.random.key_data(jax.random.key(int(value)))}


def _config(lr=0.1):
    config = ml_collections.ConfigDict({"train": {"lr": lr, "steps": 3},
                                        "data": {"point_range": (0.0, 1.0)}})
    config.lock()
    return config


def test_round_trip_keeps_latest_and_best(tmp_path):
    scores = {1: None, 2: 0.5, 3: None, 4: 0.7, 5: None}
    with Checkpoints(tmp_path, keep=2) as checkpoints:
        for step, mpjpe in scores.items():
            checkpoints.save(step, _state(step), {"epoch": 0, "index": step}, mpjpe)
        checkpoints.wait()
        assert checkpoints.all_steps() == [2, 4, 5]
    # The best survives a restart and later saves (orbax reads its metrics back from disk).
    with Checkpoints(tmp_path, keep=2) as checkpoints:
        assert checkpoints.best_step() == 2
        checkpoints.save(6, _state(6), {"epoch": 1, "index": 0}, 0.9)
        checkpoints.save(7, _state(7), {"epoch": 1, "index": 1})
        checkpoints.wait()
        assert checkpoints.all_steps() == [2, 6, 7]
        state, position = checkpoints.restore(7, jax.eval_shape(lambda: _state(0)))
    jax.tree.map(np.testing.assert_array_equal, state, _state(7))
    assert position == {"epoch": 1, "index": 1}
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["2", "6", "7"]


def test_a_kill_during_a_save_leaves_the_previous_checkpoint(tmp_path):
    # A large second state keeps the asynchronous write busy when the process is killed.
    child = textwrap.dedent(f"""
        import os, signal, jax.numpy as jnp
        from voxelkp_jax.train.checkpoint import Checkpoints
        checkpoints = Checkpoints({str(tmp_path)!r}, keep=3)
        checkpoints.save(1, {{"w": jnp.ones(4)}}, {{"epoch": 0, "index": 1}})
        checkpoints.wait()
        checkpoints.save(2, {{"w": jnp.ones(60_000_000)}}, {{"epoch": 0, "index": 2}})
        print(sorted(os.listdir({str(tmp_path / "checkpoints")!r})), flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    run = subprocess.run([sys.executable, "-c", child], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"},
                         timeout=120)
    assert run.returncode == -signal.SIGKILL, run.stderr
    assert "tmp" in run.stdout, run.stdout  # the kill did interrupt the second save
    with Checkpoints(tmp_path, keep=3) as checkpoints:
        assert checkpoints.latest_step() == 1
        state, position = checkpoints.restore(1, {"w": jnp.zeros(4)})
    np.testing.assert_array_equal(state["w"], np.ones(4))
    assert position == {"epoch": 0, "index": 1}
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["1"]  # the partial save is cleaned


def test_a_corrupt_checkpoint_gives_a_clear_error(tmp_path):
    with Checkpoints(tmp_path, asynchronous=False) as checkpoints:
        checkpoints.save(3, _state(3), {"epoch": 0, "index": 0})
    for path in (tmp_path / "checkpoints" / "3" / "state").rglob("*"):
        if path.is_file():
            path.write_bytes(b"garbage")
    with Checkpoints(tmp_path) as checkpoints:
        with pytest.raises(CheckpointError, match=r"checkpoint .*/checkpoints/3 cannot be read: "
                                                  r"it is corrupt .*; delete that folder") as error:
            checkpoints.restore(3, _state(0))
        with pytest.raises(CheckpointError, match="no checkpoint of step 9"):
            checkpoints.restore(9)
    assert "\n" not in str(error.value) and " object at 0x" not in str(error.value)


def test_restore_returns_the_config_and_variables(tmp_path):
    run_dir.prepare(tmp_path, _config())
    with Checkpoints(tmp_path, asynchronous=False) as checkpoints:
        checkpoints.save(2, _state(2), {"epoch": 0, "index": 0})
        checkpoints.save(4, _state(4), {"epoch": 0, "index": 1})
    config, variables = restore(tmp_path)
    assert config.train.lr == 0.1 and list(config.data.point_range) == [0.0, 1.0]
    assert sorted(variables) == ["batch_stats", "params"]
    np.testing.assert_array_equal(variables["params"]["w"], np.full(4, 4.0))
    _, variables = restore(tmp_path, step=2)
    np.testing.assert_array_equal(variables["params"]["w"], np.full(4, 2.0))
    with pytest.raises(AttributeError):
        config.train.misspelt = 1  # the restored config is locked


def test_run_dir_stores_the_config_and_refuses_another(tmp_path):
    root = run_dir.prepare(tmp_path / "run", _config())
    assert run_dir.prepare(tmp_path / "run", _config()) == root
    assert run_dir.config_values(run_dir.load_config(root)) == run_dir.with_settings_added(
        run_dir.config_values(_config()))
    with pytest.raises(run_dir.RunDirError, match=r"different config: train\.lr \(0\.1 stored, "
                                                  r"0\.2 given\)"):
        run_dir.prepare(root, _config(lr=0.2))


def test_run_dir_rejects_a_file_and_an_unwritable_folder(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(run_dir.RunDirError, match="is a file"):
        run_dir.prepare(tmp_path / "file", _config())
    with pytest.raises(run_dir.RunDirError, match="cannot be created"):
        run_dir.prepare("/proc/voxelkp_run", _config())
    with pytest.raises(run_dir.RunDirError, match="not a run folder"):
        run_dir.load_config(tmp_path)


def test_differing_keys_names_added_removed_and_changed_settings():
    assert run_dir.differing_keys({"a": {"b": 1, "c": 2}, "d": 3},
                                  {"a": {"b": 1, "c": 5}, "e": 3}) == ["a.c", "d", "e"]
