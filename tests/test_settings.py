"""settings.section: defaults, overrides into nested sections, unknown keys named, locked."""

import ml_collections
import pytest

from voxelkp_jax import settings


def test_overrides_reach_nested_sections_and_the_rest_keep_their_defaults():
    inner = settings.section(dict(beams=64, position=(1.0, 2.0)), {}, "lidar")
    config = settings.section(dict(humans=(1, 15), lidar=inner),
                              dict(humans=(2, 3), lidar=dict(beams=32)), "synthetic")
    assert config.humans == (2, 3) and config.lidar.beams == 32
    assert config.lidar.position == (1.0, 2.0) and inner.beams == 64  # the defaults are copied


def test_an_unknown_key_is_named_with_the_known_ones_and_none_can_be_added_later():
    inner = settings.section(dict(beams=64), {}, "lidar")
    with pytest.raises(ValueError, match=r"unknown setting synthetic\.lidar\.beam; the settings "
                                         r"are beams$"):
        settings.section(dict(lidar=inner), dict(lidar=dict(beam=1)), "synthetic")
    config = settings.section(dict(humans=1), {}, "synthetic")
    assert isinstance(config, ml_collections.ConfigDict) and config.is_locked
    with pytest.raises(AttributeError):
        config.human = 2
