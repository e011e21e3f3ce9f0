import jax
import jax.numpy as jnp
from jax import lax

from experiments.bench.operations import hlo_operations, operation_profile, profile_table


def _program():
    def chain(x, w, steps):
        def body(i, x):
            with jax.named_scope("block"):
                return jnp.tanh(x @ w) + i
        return lax.fori_loop(0, steps, body, x)   # a trip count XLA cannot unroll
    x, w = jnp.ones((64, 32)), jnp.full((32, 32), 0.01)
    steps = jnp.int32(7)
    compiled = jax.jit(chain).lower(x, w, steps).compile()
    return compiled, (x, w, steps)


def test_each_executed_operation_is_counted_once_per_loop_step_by_primitive_and_scope():
    compiled, args = _program()
    profile = operation_profile(compiled, lambda: jax.block_until_ready(compiled(*args)),
                                calls=3)
    by_primitive = {row["name"]: row for row in profile["by_primitive"]}
    assert by_primitive["dot_general"]["executions_per_call"] == 7
    by_scope = {row["name"]: row for row in profile["by_scope"]}
    assert by_scope["while/body"]["executions_per_call"] >= 7      # the dot and what it feeds
    # the loop itself is left out: its time is its body's
    assert "while" not in by_primitive
    assert profile["executions_per_call"] == sum(
        row["executions_per_call"] for row in profile["by_primitive"])
    assert 0 < profile["operation_s_per_call"]
    assert "| dot_general | 7 |" in profile_table(profile)


def test_instructions_are_read_with_their_opcode_and_jax_name():
    compiled, _ = _program()
    operations = hlo_operations(compiled.as_text())
    opcodes = {opcode for opcode, _ in operations.values()}
    assert {"while", "parameter"} <= opcodes
    assert any(name.endswith("block/dot_general") for _, name in operations.values())
