"""Settings sections as the library takes them: locked `ml_collections.ConfigDict`s, as the run
config holds them (`config.input.synthetic`, `config.input.augment`, `config.model`, ...).

A section's defaults are a function of the module that reads them (`synthetic_config`,
`lidar_config`, `augment_config`); its checks are that module's `check_*` function, which the
readers call, so a section loaded from a run's config.json is checked like a fresh one.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import ml_collections


def section(defaults: Mapping[str, Any], overrides: Mapping[str, Any], name: str
            ) -> ml_collections.ConfigDict:
    """A locked ConfigDict of (a copy of) `defaults` with `overrides` applied (a nested section
    takes a dict).

    Raises:
      ValueError: naming an override key that `defaults` does not have.
    """
    config = ml_collections.ConfigDict(copy.deepcopy(dict(defaults)))
    config.lock()
    _update(config, overrides, name)
    return config


def _update(config: ml_collections.ConfigDict, overrides: Mapping[str, Any], name: str) -> None:
    for key, value in overrides.items():
        if key not in config:
            raise ValueError(f"unknown setting {name}.{key}; the settings are "
                             f"{', '.join(sorted(config.keys()))}")
        if isinstance(config[key], ml_collections.ConfigDict) and isinstance(value, Mapping):
            _update(config[key], value, f"{name}.{key}")
        else:
            config[key] = value
