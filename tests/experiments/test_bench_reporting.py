"""The experiments commands' shared table and timing helpers."""

import jax.numpy as jnp
import pytest

from experiments.bench.reporting import timed
from voxelkp_jax.markdown import markdown_table


def test_markdown_table_pads_and_aligns_columns():
    table = markdown_table(["part", "MPJPE"], [("head", 0.1), ("all", None)], align="lr")
    assert table.splitlines() == [
        "| part | MPJPE |",
        "|------|------:|",
        "| head |   0.1 |",
        "| all  |       |",
    ]


def test_markdown_table_rejects_ragged_rows_and_bad_alignment():
    with pytest.raises(ValueError, match="every row needs 2 cells"):
        markdown_table(["a", "b"], [(1,)])
    with pytest.raises(ValueError, match="one 'l' or 'r' per column"):
        markdown_table(["a", "b"], [(1, 2)], align="lx")


def test_timed_returns_the_result_and_positive_times():
    timing = timed(lambda x: x * 2, jnp.arange(3.0), repeats=2)
    assert timing.result.tolist() == [0.0, 2.0, 4.0]
    assert timing.compile_s > 0 and timing.compile_cpu_s >= 0 and timing.run_s > 0
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        timed(lambda x: x, jnp.zeros(1), repeats=0)
