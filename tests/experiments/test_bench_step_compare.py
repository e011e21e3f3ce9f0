"""`experiments.bench.step_compare`: the variants it builds from the command line."""

import pytest

from experiments import run_config
from experiments.bench.step_compare import variant_configs


def test_each_variant_is_the_config_with_its_settings():
    config = run_config.load_config(run_config.CONFIGS / "synthetic_demo.py",
                                    ["--config.train.seed=4"])
    base, dilated, downs = variant_configs(config, [
        "model.ssk_large_kernel=3 model.ssk_large_dilation=2",
        "config.model.stage_down_kernels='(3, 3, 3, 3)'"])     # quoted: a value with spaces
    assert base is config
    assert (dilated.model.ssk_large_kernel, dilated.model.ssk_large_dilation) == (3, 2)
    assert tuple(downs.model.stage_down_kernels) == (3, 3, 3, 3)
    assert downs.model.ssk_large_kernel == 5
    for variant in (dilated, downs):   # everything else is the config's, overrides included
        assert variant.train.seed == 4
        assert variant.data.to_dict() == config.data.to_dict()
    assert config.model.ssk_large_kernel == 5 and tuple(config.model.stage_down_kernels) == (
        5, 3, 3, 3)


@pytest.mark.parametrize("variant, expected", [
    ("", "space-separated KEY=VALUE"),
    ("model.ssk_large_kernel 3", "space-separated KEY=VALUE"),
    ("model.no_such_key=1", "unknown setting config.model.no_such_key"),
    ("model.ssk_large_dilation=0", "model.ssk_large_dilation must be an integer >= 1"),
    ("train.batch_size=4", "train.batch_size would change the frames or the frames a step"),
    ("input.synthetic.num_humans=(1,2)", "input.synthetic.num_humans would change the frames"),
    ("model.box_size='(4, 4, 4", "No closing quotation"),
])
def test_a_bad_variant_is_refused_naming_it(variant, expected):
    config = run_config.load_config(run_config.CONFIGS / "synthetic_demo.py")
    with pytest.raises(ValueError, match=expected):
        variant_configs(config, [variant])
