"""The benchmarks' memory attribution (`experiments.bench.memory.saved_for_backward`, and
`experiments.bench.memory.memory_by_component` on the tiny config): what the backward keeps, by
the module that made it, against hand-counted arrays; and `peak_by_component`, what is live at
a compiled step's memory peak, from XLA's dump."""

import os
import subprocess
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest

from experiments.bench.memory import (
    dump_flags,
    memory_by_component,
    peak_by_component,
    saved_for_backward,
)
from experiments.bench.train import benchmark
from experiments.run_config import from_module
from support.train_cases import batch_of_scenes, tiny_config
from voxelkp_jax.sparse.gather_matmul import default_chunk

ROWS, CHANNELS = 1000, 8
ARRAY_BYTES = ROWS * CHANNELS * 4


class _Sin(nn.Module):
    @nn.compact
    def __call__(self, x):
        return jnp.sin(x)


class _TwoParts(nn.Module):
    remat_second: bool

    @nn.compact
    def __call__(self, x):
        second = nn.remat(_Sin) if self.remat_second else _Sin
        return second(name="b")(_Sin(name="a")(x)).sum()


def test_each_kept_array_counts_under_the_module_that_made_it():
    x = jax.ShapeDtypeStruct((ROWS, CHANNELS), jnp.float32)
    # sin keeps cos of its input for the backward: cos(x) made in "a", cos(sin(x)) in "b".
    plain = _TwoParts(remat_second=False)
    assert saved_for_backward(lambda x: plain.apply({}, x), x) == {
        "_TwoParts/a": ARRAY_BYTES, "_TwoParts/b": ARRAY_BYTES}
    # Rematerialised, "b" keeps only its input, sin(x), which "a" made.
    remat = _TwoParts(remat_second=True)
    assert saved_for_backward(lambda x: remat.apply({}, x), x) == {"_TwoParts/a": 2 * ARRAY_BYTES}
    # Depth 1 gathers everything under the network.
    assert saved_for_backward(lambda x: plain.apply({}, x), x, depth=1) == {
        "_TwoParts": 2 * ARRAY_BYTES}


def test_the_train_steps_memory_by_component_and_kind():
    # One trace of the tiny step's gradient per setting; the toy model above checks what
    # rematerialising does to the counts.
    config = tiny_config()
    memory = memory_by_component(config, batch_of_scenes([0, 1]), remats=("stages",))
    saved = memory["saved"]["stages"]
    # A rematerialised stage keeps no float activation inside: the floats it made that the
    # backward keeps are its output's features, the next part's input, per row of each frame.
    # Beside them it keeps its output's coords (4 int32) and mask and its index structures
    # (pair schedules, output sites: `voxelkp_jax.sparse.saved`).
    channels = dict(zip(("conv3", "conv4", "conv5", "conv6"), config.model.stage_channels,
                        strict=True), conv2=config.model.conv2_channels)
    for stage, width in channels.items():
        rows = 2 * config.model.capacities[stage]
        assert saved[f"VoxelKP/{stage}"] == rows * 4 * width, stage
        assert saved[f"VoxelKP/{stage} (index)"] > rows * (4 * 4 + 1), stage
    # The heads loop keeps no float (its input, the neck's output, counts under the neck), and
    # its heads' shared pair schedule once, not once per head: two int32 per position of a 2D
    # 3x3 conv's 4 taps before the centre, the neck's rows rounded up to a whole chunk, and a
    # few int32 (the head indices, the taps' counts and starts).
    rows = 2 * config.model.capacities["neck"]
    neck_rows = -(-rows // default_chunk(rows)) * default_chunk(rows)
    assert "VoxelKP/heads" not in saved
    assert saved["VoxelKP/heads (index)"] <= 2 * 4 * 4 * neck_rows + 4 * 16
    assert not any(name.startswith(("VoxelKP/heads/", "VoxelKP/bev/")) for name in saved)
    # The parameters, their two Adam moments and the batch are counted apart, once.
    assert memory["optimizer_state"] >= 2 * memory["parameters"] > 0
    assert memory["batch"] > 0 and memory["batch_stats"] > 0


_PEAK_SCRIPT = """
import sys
import flax.linen as nn
import jax
import jax.numpy as jnp
from experiments.bench.memory import peak_by_component


class Wide(nn.Module):
    @nn.compact
    def __call__(self, x):  # keeps a [2048, 8192] float32 (64 MiB) for its backward
        return jnp.tanh(nn.Dense(8192, use_bias=False)(x)).sum()


class VoxelKP(nn.Module):
    @nn.compact
    def __call__(self, x):
        return Wide(name="wide")(jnp.tanh(nn.Dense(16, name="narrow")(x)))


x = jnp.ones((2048, 16))
model = VoxelKP()
params = model.init(jax.random.key(0), x)


def traced_step(params, x):
    return jax.grad(lambda p: model.apply(p, x))(params)


jax.jit(traced_step).lower(params, x).compile()
peak = peak_by_component(sys.argv[1])
print(peak["peak_bytes"], max(peak["parts"], key=peak["parts"].get))
"""


def test_the_compiled_steps_peak_is_found_in_the_part_that_holds_it(tmp_path):
    # XLA's dump flags act only when JAX starts its backend: a fresh process
    env = {**os.environ, "XLA_FLAGS": dump_flags(tmp_path)}
    done = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT, str(tmp_path)], env=env,
                          capture_output=True, text=True, check=True)
    peak_bytes, largest = done.stdout.split()
    assert largest == "wide"
    assert int(peak_bytes) >= 2048 * 8192 * 4


def test_a_missing_dump_is_one_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="XLA_FLAGS must hold dump_flags"):
        peak_by_component(tmp_path)


def test_zero_steps_compile_the_step_and_run_nothing():
    # `bench.train --steps=0`: the memory XLA assigns the step, for a config too large to run;
    # on test_train.py's config, whose step the compilation cache may already hold
    result = benchmark(from_module("tests/configs/tiny_train.py"), steps=0)
    assert result["fits"] and result["compiled_memory_bytes"]["temp"] > 0
    assert result["input_s_per_batch"] is None and "step_s" not in result
