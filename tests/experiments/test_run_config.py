"""experiments.run_config: every command's `--config` takes a config module or a run's config.json,
with the same `--config.KEY=VALUE` overrides, locked."""

import json

import pytest

from experiments import (
    cli,
    convert_waymo,
    make_synthetic,
    run_config,
    score,
    show_frame,
    synthetic_report,
)
from experiments.configs import synthetic_demo
from support.tiny_scenes import make_scene
from voxelkp_jax.data.frame import FrameFileError, write_dataset
from voxelkp_jax.train import run_dir

DEMO = run_config.CONFIGS / "synthetic_demo.py"


@pytest.fixture
def demo_json(tmp_path):
    """A run folder's config.json holding the demo config with one change."""
    config = synthetic_demo.get_config()
    config.train.num_steps = 77
    return run_dir.prepare(tmp_path / "run", config) / run_dir.CONFIG_FILE


def test_a_runs_config_json_gives_back_the_run_config(demo_json):
    config = run_config.load_config(demo_json)
    expected = synthetic_demo.get_config()
    expected.train.num_steps = 77
    assert run_dir.config_values(config) == run_dir.config_values(expected)
    assert config.is_locked
    # The settings keep their types, and decode's range still follows the voxelization's.
    assert isinstance(config.data.point_range, tuple) and isinstance(config.model.ssk, bool)
    changed = run_config.load_config(demo_json, ["--config.data.point_range=(-1, -1, -1, 1, 1, 1)"])
    assert changed.decode.point_range == (-1, -1, -1, 1, 1, 1)


def test_a_module_and_its_overrides(tmp_path):
    config = run_config.load_config(DEMO, ["--config.train.num_steps=5",
                                           "--config.model.stage_channels=(8, 8, 8, 8)",
                                           "--noconfig.model.ssk"])
    assert config.train.num_steps == 5 and config.model.stage_channels == (8, 8, 8, 8)
    assert config.model.ssk is False
    assert config.data.max_voxels == synthetic_demo.get_config().data.max_voxels
    module = tmp_path / "arg.py"
    module.write_text("from experiments.configs import default\n\ndef get_config(steps):\n"
                      "    config = default.get_config()\n"
                      "    config.train.num_steps = int(steps)\n    return config\n")
    assert run_config.load_config(f"{module}:12").train.num_steps == 12


@pytest.mark.parametrize("contents, overrides, message", [
    ('{"train": {"num_steps": 3, "num_stpes": 4}}', [], "train.num_stpes are not settings"),
    ('{"train": {"num_steps": "many"}}', [], "wrong type"),
    ("[1, 2]", [], "holds a JSON list"),
    ("{", [], "is not JSON"),
    (None, ["--config.train.num_stpes=4"], r"unknown setting config.train.num_stpes; did you "
                                           r"mean config.train.num_steps\?"),
    (None, ["--config.train.num_steps=x"], "flag --config.train.num_steps=x"),
    (None, ["--config.zzz=1"], "^unknown setting config.zzz; see experiments/configs/default.py"),
])
def test_bad_files_and_overrides_are_one_clear_error(tmp_path, contents, overrides, message):
    path = tmp_path / "config.json"
    full = run_dir.config_values(run_config.default.get_config())
    path.write_text(json.dumps(full) if contents is None else contents)
    with pytest.raises(ValueError, match=message):
        run_config.load_config(path, overrides)


def test_missing_and_non_module_files(tmp_path):
    with pytest.raises(ValueError, match="nope.py: no such file"):
        run_config.load_config(tmp_path / "nope.py")
    (tmp_path / "empty.py").write_text("")
    with pytest.raises(ValueError, match="has no get_config"):
        run_config.load_config(tmp_path / "empty.py")


def test_a_config_json_lacking_settings_is_refused_with_their_names(tmp_path):
    path = tmp_path / "config.json"
    values = run_dir.config_values(run_config.default.get_config())
    del values["model"]["head_channels"], values["eval"]
    path.write_text(json.dumps(values))
    with pytest.raises(ValueError, match=r"config.json lacks the settings eval, "
                                         r"model.head_channels; a run is rebuilt"):
        run_config.load_config(path)


ROOT = run_config.CONFIGS.parents[1]
OLD_RUNS = sorted((ROOT / "docs" / "results" / "learning_runs").glob("*/config.json"))


@pytest.mark.parametrize("path", OLD_RUNS, ids=lambda path: path.parent.name)
def test_config_jsons_written_before_later_settings_still_load(path):
    # Written on 2026-12-18 by earlier commits: most lack some of the settings added since,
    # which are read with the values that reproduce what the run did.
    stored = json.loads(path.read_text())
    config = run_config.load_config(path)
    flat = run_dir._flatten(run_dir.config_values(config))
    missing = set(flat) - set(run_dir._flatten(stored))
    assert missing <= set(run_dir.SETTINGS_ADDED), missing - set(run_dir.SETTINGS_ADDED)
    assert all(flat[key] == run_dir.SETTINGS_ADDED[key] for key in missing)
    assert config.train.num_steps == stored["train"]["num_steps"]


def test_every_setting_added_later_says_what_older_runs_did():
    snapshot = json.loads((ROOT / "tests" / "fixtures" / "config_settings.json").read_text())
    settings = set(run_dir._flatten(run_dir.config_values(run_config.default.get_config())))
    added = settings - set(snapshot["settings"])
    assert added <= set(run_dir.SETTINGS_ADDED), (
        f"{sorted(added - set(run_dir.SETTINGS_ADDED))} are new settings: add each to "
        "voxelkp_jax.train.run_dir.SETTINGS_ADDED with the value that reproduces older runs")
    assert set(run_dir.SETTINGS_ADDED) <= settings


# Each command with the arguments it needs besides the config.
COMMANDS = [(make_synthetic, []), (score, ["--pred", "p"]), (show_frame, ["--out", "f.png"]),
            (synthetic_report, []), (convert_waymo, ["--root", "r", "--out", "o"])]


@pytest.mark.parametrize("command, argv", COMMANDS)
def test_every_command_takes_the_config_and_its_overrides(tmp_path, monkeypatch, capsys,
                                                          demo_json, command, argv):
    monkeypatch.chdir(tmp_path)
    for config in ([], [f"--config={DEMO}"], [f"--config={demo_json}"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.run(command.main, [*config, *argv, "--config.input.train_frame=1"])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.count("\n") == 1, err
        assert "did you mean config.input.train_frames?" in err and "Traceback" not in err
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # nothing written


def test_show_frame_reads_a_split_of_the_config(tmp_path):
    write_dataset(tmp_path / "data" / "train", [make_scene(0)])
    config = [f"--config.input.data_dir={tmp_path / 'data'}", "--out", str(tmp_path / "f.png")]
    with pytest.raises(ValueError, match="the dataset has 1 frames"):
        show_frame.main([*config, "--split", "train", "--index", "5"])
    with pytest.raises(FrameFileError, match="data/val"):
        show_frame.main(config)  # the validation split by default
