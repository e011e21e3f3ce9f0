"""Configs: one locked base, ablation switches, layouts, and errors for unknown keys or choices."""

import pytest
from absl import flags
from ml_collections import config_flags

from experiments.configs import default, synthetic_demo, voxelkp_waymo, voxelnext_baseline
from voxelkp_jax.model.voxelkp import build_model, stage_blocks


def test_unknown_keys_raise_in_code_on_the_command_line_and_in_the_builder():
    config = default.get_config()
    with pytest.raises(AttributeError):
        config.model.atention = "box"
    with pytest.raises(AttributeError):
        config.model.capacities.conv7 = 10

    path = "experiments/configs/voxelkp_waymo.py"

    def parse(override):
        argv = ["prog", f"--config={path}", override]
        values = flags.FlagValues()
        config_flags.DEFINE_config_file("config", flag_values=values, sys_argv=argv)
        values(argv)
        return values.config

    assert parse("--config.model.attention=stratified").model.attention == "stratified"
    with pytest.raises(AttributeError, match="atention"):
        parse("--config.model.atention=box")

    with config.unlocked():
        config.model.extra_switch = True
    with pytest.raises(ValueError, match="extra_switch"):
        build_model(config.model, batch_size=1)


@pytest.mark.parametrize("key, value, message", [
    ("attention", "global", "attention must be one of"),
    ("bev", "dense", "model.bev must be one of"),
    ("block_layout", "ssk;ssk", "must name 4 stages"),
    ("block_layout", "ssk;ssk;ssk,conv;ssk", "use ssk, res or attn"),
])
def test_invalid_choices_raise(key, value, message):
    config = default.get_config()
    setattr(config.model, key, value)
    with pytest.raises(ValueError, match=message):
        build_model(config.model, batch_size=1)


def test_layouts_and_switches():
    assert stage_blocks("released", ssk=True, attention="box") == (
        ("ssk", "ssk"), ("ssk", "ssk"), ("ssk", "box", "ssk", "box"), ("ssk", "box", "ssk", "box"))
    assert stage_blocks("paper", ssk=True, attention="stratified")[2:] == (
        ("res", "stratified", "res", "stratified"),) * 2
    assert stage_blocks("released", ssk=False, attention="none") == (("res", "res"),) * 2 + (
        ("res", "res"),) * 2
    assert stage_blocks("ssk;res;ssk,attn;attn", ssk=True, attention="box") == (
        ("ssk",), ("res",), ("ssk", "box"), ("box",))


def test_configs_build_what_they_name():
    paper = build_model(voxelkp_waymo.get_config().model, batch_size=1)
    assert (paper.bev, paper.hybrid, paper.squeeze_ratio) == ("spatial", True, 0.25)
    assert paper.height_weights == (1.0, 2.0, 3.0)
    baseline = build_model(voxelnext_baseline.get_config().model, batch_size=1)
    assert baseline.bev == "voxelnext" and not baseline.hybrid
    assert all(set(blocks) == {"res"} for blocks in baseline.stage_blocks)
    demo = synthetic_demo.get_config()
    assert demo.data.point_range == (-12.8, -12.8, 0.05, 12.8, 12.8, 3.25)
    assert build_model(demo.model, batch_size=1).stage_channels == (32, 64, 64, 64)


def test_capacities_are_per_frame():
    config = default.get_config()
    per_frame = dict(config.model.capacities)
    assert build_model(config.model, batch_size=1).capacities == per_frame
    assert build_model(config.model, batch_size=3).capacities == {
        name: 3 * rows for name, rows in per_frame.items()}
    with pytest.raises(ValueError, match="batch_size"):
        build_model(config.model, batch_size=0)
