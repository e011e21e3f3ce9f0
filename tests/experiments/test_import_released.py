"""experiments.import_released end to end without the real file: a .pth holding the released
state dict's keys (tests/fixtures/released_state_dict.json) with random values becomes a run
folder that voxelkp_jax.trained loads like a trained run, with every value where the mapping
puts it; a file that is not such a checkpoint, and a used workdir, get one line."""

import numpy as np
import pytest

from experiments import import_released
from support.released_model import random_state_dict
from voxelkp_jax import trained

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.slow  # builds and saves the 111M-parameter model (about a minute)


def run_command(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        import_released.cli.run(import_released.main, argv)
    return exit_info.value.code, capsys.readouterr().err.strip()


def test_a_checkpoint_becomes_a_run_that_loads_like_a_trained_one(tmp_path):
    state = random_state_dict()
    path = tmp_path / "voxelkp_checkpoint.pth"
    torch.save({"epoch": 12, "model_state": {k: torch.from_numpy(v) for k, v in state.items()}},
               path)
    import_released.main(["--checkpoint", str(path), "--workdir", str(tmp_path / "run")])
    run = trained.load(tmp_path / "run")
    assert run.step == import_released.STEP
    assert run.config.model.squeeze_ratio == 1 / 8
    params, stats = run.variables["params"], run.variables["batch_stats"]
    weight = state["backbone_3d.conv5.1.voxel_conv.3.attn.attn.q.weight"]   # second attention
    np.testing.assert_array_equal(params["conv5"]["blocks"]["block1_box"]["attention"]["query"]
                                  ["kernel"][1], weight.T)
    conv = state["backbone_3d.conv_input.0.weight"]                          # [32, 3, 3, 3, 5]
    np.testing.assert_array_equal(params["conv_input"]["conv"]["kernel"],
                                  conv.transpose(1, 2, 3, 4, 0))
    np.testing.assert_array_equal(stats["neck"]["subm_bn"]["BatchNorm_0"]["var"],
                                  state["backbone_3d.shared_conv.1.running_var"])
    out = state["dense_head.heads_list.0.kp_vis.1.weight"]                    # [14, 1, 1, 384]
    np.testing.assert_array_equal(params["heads"]["vis"]["kernel"], out.reshape(384, 14))


def test_a_file_that_is_no_checkpoint_gets_one_line(tmp_path, capsys):
    path = tmp_path / "notes.pth"
    path.write_text("not a checkpoint")
    code, err = run_command(["--checkpoint", str(path), "--workdir", str(tmp_path / "run")],
                            capsys)
    assert code == 2 and "not a PyTorch checkpoint" in err and "\n" not in err
    assert not (tmp_path / "run" / "config.json").exists()


def test_a_state_dict_with_a_foreign_key_is_refused_naming_it(tmp_path, capsys):
    path = tmp_path / "other.pth"
    torch.save({"model_state": {"backbone_3d.extra.weight": torch.zeros(3)}}, path)
    code, err = run_command(["--checkpoint", str(path), "--workdir", str(tmp_path / "run")],
                            capsys)
    assert code == 2 and "backbone_3d.extra.weight" in err


def test_a_used_workdir_is_refused(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text("{}")
    code, err = run_command(["--checkpoint", "x.pth", "--workdir", str(tmp_path / "run")], capsys)
    assert code == 2 and "not empty" in err
