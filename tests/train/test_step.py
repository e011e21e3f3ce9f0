"""The train step and its drivers: every driver on 4 devices trains as one device given the whole
batch, nothing recompiles, a non-finite step changes nothing; configurations that cannot train
are refused with a message."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from support.train_cases import batch_of_scenes, tiny_config
from voxelkp_jax import build
from voxelkp_jax.train.step import DRIVERS

ROOT = Path(__file__).resolve().parents[2]


def make_driver(kind="jit", batch_size=2, devices=None, **model_overrides):
    config = tiny_config()
    config.model.update(model_overrides)
    return build.train_driver(config, kind=kind, batch_size=batch_size, devices=devices)


def run_drivers_check(tmp_path) -> dict:
    """The results of tests/support/train_drivers_check.py, run in a subprocess with 4 CPU
    devices."""
    out = tmp_path / "result.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    script = ROOT / "tests" / "support" / "train_drivers_check.py"
    done = subprocess.run([sys.executable, str(script), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(out.read_text())


# One test for the whole subprocess run: under pytest-xdist, tests sharing a fixture can land on
# different workers, and each would pay for the four compiles again.
@pytest.mark.slow  # four compiles of the train step (minutes on 2 loaded cores)
def test_drivers_train_as_one_device_without_recompiling_and_skip_non_finite(tmp_path):
    result = run_drivers_check(tmp_path)
    reference = result["reference"]
    assert reference["traces"] == 1
    memory = reference["memory"]           # of the ahead-of-time compiled reference step
    assert memory["temp"] > 0 and memory["argument"] > 0 and memory["alias"] >= 0
    assert memory["needed"] == (memory["argument"] + memory["output"] - memory["alias"]
                                + memory["temp"])
    for kind in DRIVERS:
        run = result[kind]
        assert run["steps"] == 3, kind
        assert run["traces"] == 1, f"{kind} retraced"
        assert run["losses"] == pytest.approx(reference["losses"], rel=1e-4), kind
        # The updates move a parameter by up to 3e-4 + 7e-4 + 1.65e-3 (the learning rates).
        assert run["param_difference"] < 1e-5, kind
        assert run["batch_stats_difference"] < 1e-4, kind
        assert run["opt_state_difference"] < 1e-4, kind
        for name in ("learning_rate", "grad_norm", "objects_without_positive", "dropped/voxels",
                     "overflow/conv2"):
            assert run["metrics"][name] == pytest.approx(reference["metrics"][name],
                                                         rel=1e-4), (kind, name)

    skip = result["non_finite"]
    assert skip["loss"] != skip["loss"]          # NaN
    assert skip["skipped"] == 1 and skip["skipped_steps"] == 1
    assert skip["step"] == skip["step_before"] + 1
    assert skip["unchanged"], "params, batch_stats, opt_state or rng changed on a skipped step"
    assert skip["traces"] == 1


def test_one_frame_in_all_is_refused_with_ssk_blocks():
    with pytest.raises(ValueError, match="SSK squeeze batch norm"):
        make_driver(batch_size=1, devices=[jax.devices()[0]])
    # Without SSK blocks, with a LayerNorm squeeze, or with two devices sharing the batch norms,
    # one frame each is fine.
    make_driver(batch_size=1, devices=jax.devices()[:1], ssk=False)
    make_driver(batch_size=1, devices=jax.devices()[:1], squeeze_norm="layer")
    for kind in DRIVERS:
        make_driver(kind, batch_size=1)


def test_unknown_driver_and_wrong_batch_are_refused():
    with pytest.raises(ValueError, match="train.driver must be one of"):
        make_driver("vmap")
    driver = make_driver("pmap", batch_size=1)
    with pytest.raises(ValueError, match="frames per process"):
        driver.place_batch(batch_of_scenes(range(3)))


@pytest.mark.parametrize("kind, frames, axis", [("jit", 4, None), ("pmap", 2, "data"),
                                                ("shard_map", 2, "data")])
def test_capacities_and_batch_norm_axis_follow_the_driver(kind, frames, axis):
    driver = make_driver(kind, batch_size=2)
    per_frame = dict(tiny_config().model.capacities)
    assert driver.model.capacities == {k: frames * v for k, v in per_frame.items()}
    assert driver.model.bn_axis_name == axis
    assert driver.frames_per_step == 4
