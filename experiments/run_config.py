"""How every command takes the run config: `--config=FILE` and `--config.SECTION.KEY=VALUE`.

FILE is a config module, `experiments/configs/NAME.py` (its `get_config()`, optionally
`NAME.py:ARG` for `get_config(ARG)`), or a run's `WORKDIR/config.json`: its values over the base
config's (`experiments/configs/default.py`), so each setting keeps its type and overrides parse as
for a config module. The config is locked either way: an unknown key is an error, not a new
setting. The absl commands define the flag with `define_config_flag`; the argparse ones take it
through `cli.ArgumentParser(config=...)`, which calls `load_config`.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path

import ml_collections
from absl import flags
from ml_collections import config_flags

from experiments.configs import default

CONFIGS = Path(__file__).resolve().parent / "configs"
DEFAULT_CONFIG = CONFIGS / "default.py"
HELP = ("the run config: experiments/configs/NAME.py (its get_config()) or a run's "
        "WORKDIR/config.json; change one setting with --config.SECTION.KEY=VALUE")
OVERRIDE = re.compile(r"^--?(no)?config\.")


def _unknown_keys(config: ml_collections.ConfigDict, values: dict, prefix: str = "") -> list[str]:
    unknown = []
    for key, value in values.items():
        if key not in config:
            unknown.append(f"{prefix}{key}")
        elif isinstance(value, dict) and isinstance(config[key], ml_collections.ConfigDict):
            unknown += _unknown_keys(config[key], value, f"{prefix}{key}.")
    return unknown


def from_json(path: str | os.PathLike) -> ml_collections.ConfigDict:
    """The locked config whose resolved values `path` (a run's config.json) holds."""
    try:
        values = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e}); give a run's config.json") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path} holds a JSON {type(values).__name__}, not a run's config "
                         "object")
    config = default.get_config()
    unknown = _unknown_keys(config, values)
    if unknown:
        raise ValueError(f"{path}: {', '.join(unknown[:5])} are not settings of this version's "
                         "config; remove them from the file")
    try:
        config.update(values)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: a value has the wrong type ({e})") from None
    return config


def from_module(path: str) -> ml_collections.ConfigDict:
    """The locked `get_config()` (or `get_config(ARG)` for `FILE.py:ARG`) of a config module."""
    file, _, argument = path.partition(":")
    spec = importlib.util.spec_from_file_location(f"run_config_{Path(file).stem}", file)
    if spec is None:
        raise ValueError(f"{file} is not a Python module; give experiments/configs/NAME.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{file} has no get_config(); give experiments/configs/NAME.py")
    config = module.get_config(*([argument] if argument else []))
    if not isinstance(config, ml_collections.ConfigDict):
        raise ValueError(f"{file}: get_config() returned a {type(config).__name__}, not a "
                         "ConfigDict")
    config.lock()
    return config


class RunConfigParser(flags.ArgumentParser):
    """The `--config` flag's parser: a config module or a run's config.json."""

    def flag_type(self) -> str:
        return "config object"

    def parse(self, argument):
        if isinstance(argument, ml_collections.ConfigDict):
            return argument
        file = str(argument).partition(":")[0]
        if not Path(file).is_file():
            raise ValueError("no such file; give experiments/configs/NAME.py or a run's "
                             "WORKDIR/config.json")
        return from_json(file) if file.endswith(".json") else from_module(str(argument))


def define_config_flag(default_path: str | os.PathLike | None = None,
                       flag_values: flags.FlagValues = flags.FLAGS,
                       sys_argv: Sequence[str] | None = None) -> flags.FlagHolder:
    """Defines `--config` (and its `--config.KEY=VALUE` overrides) on `flag_values`, taking a
    config module or a run's config.json, locked."""
    holder = config_flags.DEFINE_config_file(
        "config", None, HELP, flag_values=flag_values, lock_config=True,
        sys_argv=None if sys_argv is None else list(sys_argv))
    flag_values["config"].parser = RunConfigParser()
    if default_path is not None:
        flag_values.set_default("config", str(default_path))
    return holder


def flag_error_text(error: Exception) -> str:
    """The message of an absl or ml_collections flag error, without the wrappers around it."""
    # ml_collections reports an unknown --config.KEY as an AttributeError around a KeyError whose
    # text is the message.
    while error.args and isinstance(error.args[0], BaseException):
        error = error.args[0]
    text = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    return " ".join(text.split())


FLAG_ERRORS = (flags.Error, AttributeError, KeyError, TypeError, ValueError)


def load_config(path: str | os.PathLike, overrides: Sequence[str] = (),
                prog: str = "command") -> ml_collections.ConfigDict:
    """The locked config of `--config=path` with `overrides` (`--config.KEY=VALUE` arguments)
    applied as the absl commands apply them."""
    argv = [prog, f"--config={path}", *overrides]
    flag_values = flags.FlagValues()
    holder = define_config_flag(flag_values=flag_values, sys_argv=argv)
    try:
        flag_values(argv)
    except FLAG_ERRORS as e:
        raise ValueError(flag_error_text(e)) from None
    return holder.value


def split_overrides(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(the `--config.KEY=VALUE` arguments, the others) of a command line."""
    overrides = [a for a in argv if OVERRIDE.match(a)]
    return overrides, [a for a in argv if not OVERRIDE.match(a)]
