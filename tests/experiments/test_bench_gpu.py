"""experiments.bench.gpu runs end to end on a CPU (--quick) before any GPU time is spent on it."""

import json

import jax.numpy as jnp
import pytest

from experiments.bench import gpu as bench_gpu
from voxelkp_jax.sparse.testing import random_voxels


def test_oracle_check_catches_a_wrong_conv(monkeypatch):
    x = random_voxels(0, spatial_shape=(9, 10, 11), batch_size=2, num_active=60, capacity=160,
                      channels=4)
    x = x.replace(features=jnp.where(x.mask[:, None], x.features, 0))
    right = bench_gpu._oracle_case(x, *bench_gpu.ORACLE_CASES[0], 4)
    assert right["passed"] and right["worst_error"] < 1e-5
    subm_conv = bench_gpu.sparse.subm_conv
    off_by_a_percent = lambda v, w, **kw: subm_conv(v.replace(features=v.features * 1.01), w, **kw)
    monkeypatch.setattr(bench_gpu.sparse, "subm_conv", off_by_a_percent)
    wrong = bench_gpu._oracle_case(x, *bench_gpu.ORACLE_CASES[0], 4)
    assert not wrong["passed"] and wrong["forward_error"] > 5e-3


@pytest.mark.slow
def test_quick_run_writes_every_part(tmp_path, capsys):
    # slow: it compiles a small model's forward twice (timed, counted), a minute or two on 2 cores
    out = tmp_path / "bench_gpu.json"
    bench_gpu.main(["--quick", "--out", str(out)])
    result = json.loads(out.read_text())
    assert result["oracle_passed"]
    assert {c["case"] for c in result["oracle"]} == {"subm 3x3x3", "sparse k3 s2 p1"}
    ops = {row["op"] for row in result["sparse"]["rows"]}
    assert "subm_conv 3x3x3 fwd + neighbor_table" in ops
    assert all(row["time_s"] > 0 for row in result["sparse"]["rows"])
    model = result["model"]
    assert model["forward_s"] > 0
    assert model["useful_flops"]["total"] > 0
    assert result["train_step"]["step_s"] > 0 and result["train_step"]["metrics_finite"]
    assert "oracle" in capsys.readouterr().out
